"""The attention products of one training step, each alone: how fast can they be?

    python -m experiments.bench.attention --preset paper --batch 64 --implementation cudnn
    python -m experiments.bench.attention --preset cpu --batch 2      # CPU smoke run

The attention product (``softmax(q k^T) v``, without the projections) is about
half of the ``paper`` preset's training FLOPs. This lists every distinct
attention call of one loss-gradient of the preset (query and key lengths,
layers, the pose heads' extra factor 2, all derived from the model config;
the language cross-attention, one key, is left out),
times ``jax.nn.dot_product_attention`` forward and forward + backward on
random bfloat16 inputs of exactly those shapes (median of ``--repeats`` after a
warm-up), and sums them over the layers. The sum is the time the attention
kernels alone would take in a train step, a floor under the step that no
change outside the attention kernel can lower; ``TFLOP/s`` uses the model's
FLOPs (4 B H Lq Lk Dh forward, twice that backward, no recomputation).
Prints a table, writes JSON. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import statistics

import jax
import jax.numpy as jnp

from experiments.bench import common
from ppi_jax import presets


def attention_calls(cfg) -> list[dict]:
    """Distinct attention calls of one ``PPIDenoiser`` forward pass of the ``ppi`` variant.

    Returns dicts with ``name``, ``lq``, ``lk`` and ``count`` (calls per forward pass,
    the pose heads' position/rotation pair counted as two).
    """
    nq, k2, h2 = cfg.num_query, 2 * cfg.num_keyposes, 2 * cfg.horizon
    scene = cfg.sa_levels[-1]["num_centroids"]
    n_stage, n_head = cfg.num_stage_layers, cfg.num_head_layers
    n_cross, n_pf_head = cfg.num_cross_layers, int(cfg.pointflow_head_layers)
    stacks = 4 if cfg.arm_modules == "separate" else 2  # pose-head stacks per stage
    pf, kp, ct = nq + scene, k2 + nq + scene, h2 + k2 + nq + scene
    if cfg.pointflow_cross == "separate":
        calls = [
            dict(name="cloud cross, actions", lq=k2 + h2, lk=cfg.num_points, count=n_cross),
            dict(name="cloud cross, pointflow", lq=nq, lk=cfg.num_points, count=n_cross),
        ]
    else:
        calls = [dict(name="cloud cross", lq=nq + k2 + h2, lk=cfg.num_points, count=n_cross)]
    calls += [
        dict(name="pointflow stage", lq=pf, lk=pf, count=n_stage),
        dict(name="keypose stage", lq=kp, lk=kp, count=n_stage),
        dict(name="continuous stage", lq=ct, lk=ct, count=n_stage),
    ]
    if n_pf_head > 1:
        calls.append(dict(name="pointflow head", lq=pf, lk=pf, count=n_pf_head - 1))
    if n_pf_head > 0:  # its last layer: queries for the pointflow tokens only
        calls.append(dict(name="pointflow head, last", lq=nq, lk=pf, count=1))
    if n_head > 1:  # every head layer but the last runs on the whole sequence
        calls += [
            dict(name="keypose heads", lq=kp, lk=kp, count=stacks * (n_head - 1)),
            dict(name="continuous heads", lq=ct, lk=ct, count=stacks * (n_head - 1)),
        ]
    calls += [  # the last head layer: queries for the arm tokens only
        dict(name="keypose heads, last", lq=k2, lk=kp, count=stacks),
        dict(name="continuous heads, last", lq=h2, lk=ct, count=stacks),
    ]
    return calls


def bench_call(call, batch, heads, head_dim, dtype, implementation, repeats) -> dict:
    """Forward and forward+backward milliseconds of one attention call at ``batch``."""
    keys = jax.random.split(jax.random.PRNGKey(call["lq"] * 7919 + call["lk"]), 3)
    q = jax.random.normal(keys[0], (batch, call["lq"], heads, head_dim), dtype)
    k = jax.random.normal(keys[1], (batch, call["lk"], heads, head_dim), dtype)
    v = jax.random.normal(keys[2], (batch, call["lk"], heads, head_dim), dtype)

    def attend(q, k, v):
        return jax.nn.dot_product_attention(q, k, v, implementation=implementation)

    fwd = jax.jit(attend)
    # A cotangent of the output's shape: the backward pass does its full work.
    grad = jax.jit(
        jax.grad(lambda q, k, v: jnp.sum(attend(q, k, v).astype(jnp.float32) ** 2), (0, 1, 2))
    )
    fwd_ms, step_ms = (
        1e3 * statistics.median(common.time_calls(fn, q, k, v, repeats=repeats, warmup=1))
        for fn in (fwd, grad)
    )
    flops_fwd = 4.0 * batch * heads * call["lq"] * call["lk"] * head_dim
    return dict(
        call,
        batch=batch,
        fwd_ms=round(fwd_ms, 3),
        fwd_bwd_ms=round(step_ms, 3),
        fwd_tflops=round(flops_fwd / fwd_ms / 1e9, 2),
        fwd_bwd_tflops=round(3 * flops_fwd / step_ms / 1e9, 2),
        step_fwd_bwd_ms=round(step_ms * call["count"], 3),
    )


HEADER = (
    "name", "lq", "lk", "count", "fwd_ms", "fwd_bwd_ms", "fwd_tflops", "fwd_bwd_tflops",
    "step_fwd_bwd_ms",
)  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.bench.attention", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--preset", default="paper", choices=presets.PRESETS)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"))
    ap.add_argument("--implementation", default=None, choices=(None, "xla", "cudnn"))
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default="bench_attention.json")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.repeats < 1:
        raise SystemExit("--batch and --repeats must be >= 1")
    cfg = presets.model_config(args.preset)
    heads, head_dim = cfg.num_heads, cfg.width // cfg.num_heads
    dtype = jnp.dtype(args.dtype)
    env = common.environment()
    print(f"{common.environment_line(env)}; {args.preset}: {heads} heads of {head_dim}, "
          f"batch {args.batch}, {args.dtype}, "
          f"implementation {args.implementation or 'default'}")  # fmt: skip
    rows = []
    print(common.markdown_table(HEADER))
    for call in attention_calls(cfg):
        row = bench_call(
            call, args.batch, heads, head_dim, dtype, args.implementation, args.repeats
        )
        rows.append(row)
        print(common.markdown_row(row[h] for h in HEADER), flush=True)
    total = sum(r["step_fwd_bwd_ms"] for r in rows)
    summary = dict(
        attention_ms_per_step=round(total, 2),
        samples_per_s_bound=round(args.batch / total * 1e3, 1),
    )
    print(f"# attention alone, forward + backward of one train step: {total:.1f} ms "
          f"-> at most {summary['samples_per_s_bound']} samples/s if nothing else ran")  # fmt: skip
    common.write_json(
        args.out,
        dict(device=env["device"], backend=env["backend"], jax=env["jax"], environment=env,
             args=vars(args), rows=rows, summary=summary),
    )  # fmt: skip
    print(f"# wrote {args.out}")
    return rows, summary


if __name__ == "__main__":
    main()
