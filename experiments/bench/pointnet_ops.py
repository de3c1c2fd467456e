"""FPS, ball query and grouping of the paper's PointNet++ levels, each alone, at training batch.

    python -m experiments.bench.pointnet_ops --batch 4          # CPU (small)
    python -m experiments.bench.pointnet_ops --batch 64         # an H100

Times (median of ``--repeats`` after a warm-up) of each jitted op alone on
random clouds of the paper preset's sizes (6144 points -> 3072 centroids,
r 0.04, 32 neighbours; 3072 -> 1024, r 0.08, 64), so that a profile's
"encoder" share can be split into its parts. The sort-based ball query that
``pointcloud.first_true_indices`` replaced runs beside it on the same clouds
(and must return the same neighbours). Also the gradient of the neighbour
gather wrt the per-point features (a scatter-add, the largest kernel of the
paper train step's profile), accumulated in bfloat16 (JAX's own) and in float32
(``pointcloud.gather_points_f32_grad``, the model's default).
Prints a table, writes JSON.
A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import statistics

import jax
import jax.numpy as jnp

from experiments.bench import common
from ppi_jax import pointcloud

# (points, centroids, radius, neighbours, channels gathered per neighbour: the level's mlp[0])
LEVELS = ((6144, 3072, 0.04, 32, 64), (3072, 1024, 0.08, 64, 128))


def ball_query_top_k(xyz, centers, center_idx, radius, nsample):
    """The sort-based ball query (before ``first_true_indices``), for comparison only:
    slot 0 the centroid, then the first other in-ball points by one ``lax.top_k`` over N."""
    n = xyz.shape[1]
    d2 = pointcloud.squared_distances(xyz, centers)
    point_idx = jnp.arange(n, dtype=jnp.int32)
    others = (d2 < radius**2) & (point_idx != center_idx[..., None])
    score = jnp.where(others, (n - point_idx).astype(jnp.float32), -jnp.inf)
    top = jax.lax.top_k(score, nsample - 1)[1].astype(jnp.int32)
    count = jnp.sum(others, axis=-1)
    center = center_idx[..., None].astype(jnp.int32)
    rest = jnp.where(jnp.arange(nsample - 1) < count[..., None], top, center)
    return jnp.concatenate([center, rest], axis=-1)


def gather_grad(gather):
    """Gradient wrt the per-point features of ``gather`` (``pointcloud.gather_points``: a
    bfloat16 scatter-add; ``gather_points_f32_grad``: the model's default, a float32 one):
    f (B, N, C) bfloat16, idx (B, M, S), cotangent (B, M, S, C)."""

    def loss(f, idx, ct):
        return jnp.sum(gather(f, idx).astype(jnp.float32) * ct)

    return jax.jit(jax.grad(loss))


def bench_level(batch, n, m, radius, k, channels, repeats, fps_impl, chunk, top_k=True):
    xyz = jax.random.uniform(jax.random.PRNGKey(n), (batch, n, 3)) * 0.6  # a 0.6 m cube
    fps = jax.jit(lambda p: pointcloud.farthest_point_sample(p, m, implementation=fps_impl))
    idx = fps(xyz)
    centers = pointcloud.gather_points(xyz, idx)
    bq = jax.jit(
        lambda p, c, ci: pointcloud.ball_query(p, c, radius, k, center_idx=ci, chunk_size=chunk)
    )
    nbr = bq(xyz, centers, idx)
    old = jax.jit(lambda p, c, ci: ball_query_top_k(p, c, ci, radius, k))
    if top_k and not bool(jnp.all(old(xyz, centers, idx) == nbr)):
        raise AssertionError("ball_query and the top_k version disagree")
    feats = jax.random.normal(jax.random.PRNGKey(1), (batch, n, 128), jnp.bfloat16)
    group = jax.jit(lambda f, i: pointcloud.gather_points(f, i.reshape(batch, -1)))
    f_c = jax.random.normal(jax.random.PRNGKey(2), (batch, n, channels), jnp.bfloat16)
    ct = jax.random.normal(jax.random.PRNGKey(3), (batch, m, k, channels), jnp.float32)
    grads = {
        "bf16": gather_grad(pointcloud.gather_points),
        "f32": gather_grad(pointcloud.gather_points_f32_grad),
    }
    g16, g32 = (grads[name](f_c, nbr, ct) for name in ("bf16", "f32"))
    # Same sums up to bfloat16 rounding of the accumulation.
    scale = float(jnp.max(jnp.abs(g32.astype(jnp.float32))))
    if float(jnp.max(jnp.abs(g16.astype(jnp.float32) - g32.astype(jnp.float32)))) > 0.05 * scale:
        raise AssertionError("bfloat16 and float32 scatter-adds disagree")
    calls = {
        "fps_ms": (fps, xyz),
        "ball_query_ms": (bq, xyz, centers, idx),
        "ball_query_top_k_ms": (old, xyz, centers, idx) if top_k else None,
        "gather_128_ms": (group, feats, nbr),
        "gather_grad_bf16_ms": (grads["bf16"], f_c, nbr, ct),
        "gather_grad_f32_ms": (grads["f32"], f_c, nbr, ct),
    }
    row = {"batch": batch, "points": n, "centroids": m, "nsample": k, "chunk": chunk,
           "channels": channels}  # fmt: skip
    for name, call in calls.items():  # median ms after one compile-and-warm-up call
        times = None if call is None else common.time_calls(*call, repeats=repeats, warmup=1)
        row[name] = None if times is None else 1e3 * statistics.median(times)
    return row


HEADER = (
    "points -> centroids", "k", "chunk", "fps ms", "ball query ms", "top_k version ms",
    "gather (128 ch) ms", "gather grad, C ch, bf16 ms", "f32 ms",
)  # fmt: skip


def table_cells(r: dict) -> tuple[str, ...]:
    """The `HEADER` cells of one :func:`bench_level` row."""
    top = "-" if r["ball_query_top_k_ms"] is None else f"{r['ball_query_top_k_ms']:.2f}"
    return (
        f"{r['points']} -> {r['centroids']}", str(r["nsample"]), str(r["chunk"] or "-"),
        f"{r['fps_ms']:.2f}", f"{r['ball_query_ms']:.2f}", top, f"{r['gather_128_ms']:.2f}",
        f"{r['channels']}: {r['gather_grad_bf16_ms']:.2f}", f"{r['gather_grad_f32_ms']:.2f}",
    )  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.bench.pointnet_ops", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--fps", default="auto", choices=["xla", "pallas", "auto"])
    ap.add_argument("--chunks", default="0", help="comma list of ball-query chunk sizes, 0 = none")
    ap.add_argument("--no_top_k", action="store_true", help="skip the slow sort-based version")
    ap.add_argument("--out", default="bench_pointnet_ops.json")
    args = ap.parse_args(argv)
    fps_impl = args.fps
    if fps_impl == "auto":
        fps_impl = "pallas" if jax.default_backend() == "gpu" else "xla"
    rows = []
    env = common.environment()
    print(f"{common.environment_line(env)}; fps {fps_impl}")
    print(common.markdown_table(HEADER))
    for n, m, radius, k, channels in LEVELS:
        for chunk in (int(c) for c in args.chunks.split(",")):
            r = bench_level(
                args.batch, n, m, radius, k, channels, args.repeats, fps_impl, chunk or None,
                top_k=not args.no_top_k,
            )  # fmt: skip
            rows.append(r)
            print(common.markdown_row(table_cells(r)), flush=True)
    common.write_json(args.out, {"device": env["device"], "environment": env, "rows": rows})
    return rows


if __name__ == "__main__":
    main()
