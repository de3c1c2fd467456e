"""Farthest point sampling on its own: latency of the XLA loop (per unroll) and the Pallas kernel.

FPS is the one sequential piece of the scene encoder (3072 then 1024 picks
for the paper preset), so at batch 1 on a GPU its loop overhead can dominate
the encoder. This times ``ppi_jax.pointcloud.farthest_point_sample`` for the
paper's two levels (or those ``--levels`` names) at several ``unroll`` values of
the XLA loop and, with ``--pallas`` (GPU), the one-kernel Pallas version (`ppi_jax.fps_pallas`),
checks that every variant gives the same indices, prints a table and writes JSON.

    python -m experiments.bench.fps                       # CPU
    python -m experiments.bench.fps --unrolls 1,8,32 --batches 1,64 --pallas --out gpu.json
    python -m experiments.bench.fps --unrolls 8 --pallas \
        --pallas_configs 4:select,8:select,16:select,8:scalar,16:scalar,32:scalar   # GPU

``--pallas_configs`` lists kernel settings ``WARPS:STORE`` (Triton warps per
program; how each picked index is written, `ppi_jax.fps_pallas`); a setting that
fails to compile is reported as such and the others still run.
"""

from __future__ import annotations

import argparse
import statistics

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import common
from ppi_jax import pointcloud, presets


def preset_levels(preset: str) -> list[tuple[int, int]]:
    """(points in, centroids out) of each PointNet++ level of a model preset."""
    cfg = presets.model_config(preset)
    sizes = [cfg.num_points] + [level["num_centroids"] for level in cfg.sa_levels]
    return list(zip(sizes[:-1], sizes[1:], strict=True))


def parse_levels(text: str) -> list[tuple[int, int]]:
    """'6144:3072,simple' -> [(6144, 3072), (512, 256), (256, 64)]: POINTS:CENTROIDS pairs
    or preset names (their levels); bad entries raise SystemExit."""
    levels = []
    for item in filter(None, text.split(",")):
        if item in presets.PRESETS:
            levels += preset_levels(item)
            continue
        n, _, m = item.partition(":")
        if not (n.isdigit() and m.isdigit()) or not 1 <= int(m) <= int(n):
            raise SystemExit(
                f"--levels entry {item!r}: expected POINTS:CENTROIDS, 1 <= C <= P, or one of "
                f"{presets.PRESETS}"
            )
        levels.append((int(n), int(m)))
    return levels


def parse_pallas_configs(text: str) -> list[tuple[int, str]]:
    """'8:select,16:scalar' -> [(8, 'select'), (16, 'scalar')]; bad entries raise SystemExit."""
    from ppi_jax.fps_pallas import STORES

    configs = []
    for item in filter(None, text.split(",")):
        warps, _, store = item.partition(":")
        if not warps.isdigit() or int(warps) < 1 or store not in STORES:
            raise SystemExit(
                f"--pallas_configs entry {item!r}: expected WARPS:STORE, WARPS a positive int, "
                f"STORE one of {STORES}"
            )
        configs.append((int(warps), store))
    return configs


def fps_fn(impl: str, m: int, **kw):
    """xyz (B, N, 3) -> (B, m) FPS indices of one variant (all start at index 0)."""
    if impl == "xla":
        return lambda x: pointcloud.farthest_point_sample(x, m, unroll=kw["unroll"])
    from ppi_jax.fps_pallas import farthest_point_sample_pallas

    def run(x):
        start = jnp.zeros((x.shape[0],), jnp.int32)
        valid = jnp.ones(x.shape[:2], bool)
        return farthest_point_sample_pallas(
            x, m, start, valid, interpret=jax.default_backend() != "gpu", **kw
        )

    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.bench.fps", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--unrolls", default="1,8,32")
    ap.add_argument("--batches", default="1")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--pallas", action="store_true", help="also time the Pallas kernel")
    ap.add_argument(
        "--pallas_configs",
        default="8:select",
        help="comma list of WARPS:STORE settings of the Pallas kernel (with --pallas)",
    )
    ap.add_argument(
        "--levels",
        default="paper",
        help="comma list of POINTS:CENTROIDS pairs or preset names (a preset's PointNet++ "
        "levels; default: paper, i.e. 6144:3072,3072:1024)",
    )
    ap.add_argument("--out", default="bench_fps.json")
    args = ap.parse_args(argv)
    unrolls = [int(u) for u in args.unrolls.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    pallas_configs = parse_pallas_configs(args.pallas_configs) if args.pallas else []
    levels = parse_levels(args.levels)
    env = common.environment()
    machine = f"{env['device']} ({env['backend']}), jax {env['jax']}"
    rows = []
    print(common.environment_line(env))
    print(common.markdown_table(("batch", "points -> centroids", "variant", "compile_s",
                                 "latency_ms")))  # fmt: skip
    for b in batches:
        for n, m in levels:
            xyz = jax.random.uniform(jax.random.PRNGKey(0), (b, n, 3))
            reference = None  # the first variant's indices (an XLA loop's)
            variants = [("xla", dict(unroll=u)) for u in unrolls]
            variants += [("pallas", dict(num_warps=w, store=st)) for w, st in pallas_configs]
            for impl, kw in variants:
                fn = jax.jit(fps_fn(impl, m, **kw))
                label = (
                    f"xla unroll {kw['unroll']}"
                    if impl == "xla"
                    else f"pallas kernel, {kw['num_warps']} warps, {kw['store']} store"
                )
                try:  # the first call compiles
                    (compile_s,) = common.time_calls(fn, xyz, repeats=1)
                except Exception as e:  # a kernel setting Triton rejects: report, go on
                    failed = f"failed: {str(e).splitlines()[0][:200]}"
                    print(common.markdown_row((b, f"{n} -> {m}", label, failed)))
                    rows.append(dict(batch=b, points=n, centroids=m, implementation=impl, **kw,
                                     error=str(e)[:2000]))  # fmt: skip
                    continue
                seconds = statistics.median(common.time_calls(fn, xyz, repeats=args.repeats))
                out = np.asarray(fn(xyz))
                if reference is None:
                    reference = out
                elif not np.array_equal(out, reference):
                    raise AssertionError(f"{label} changed the FPS indices")
                row = dict(batch=b, points=n, centroids=m, implementation=impl, **kw,
                           compile_s=compile_s, latency_ms=1e3 * seconds)  # fmt: skip
                rows.append(row)
                cells = (b, f"{n} -> {m}", label, f"{compile_s:.2f}", f"{1e3 * seconds:.3f}")
                print(common.markdown_row(cells), flush=True)
    common.write_json(args.out, {"machine": machine, "environment": env, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
