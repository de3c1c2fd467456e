"""Inference benchmark of the PPI policy: parameters, compile time, latency.

Cases (name: preset, sampler, steps):
  paper_ddim20   paper-size model, DDIM 20 steps (real-robot setting)
  paper_ddpm1000 paper-size model, DDPM 1000 steps (the authors' simulation setting; batch 1)
  simple_ddim5   Simple PPI, DDIM 5 steps
  cpu_ddim10     the cpu preset (the CPU default run's model), DDIM 10 steps

Latency is the wall time of one jitted ``sample`` call (scene encoding and the
whole denoising loop), after compilation, median over repeats, with
``block_until_ready``. Random weights and random inputs of the real shapes.
``overhead_ms`` is the same for a compiled function that takes the same
arguments and does almost nothing: the fixed cost of one call (argument
handling, launch, synchronisation) inside ``latency_ms``.

Usage:
  python -m experiments.bench.inference                      # CPU defaults
  python -m experiments.bench.inference --cases all --out bench_inference_gpu.json
Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import statistics

import jax
import numpy as np

from experiments.bench import common
from ppi_jax import policy as policy_lib
from ppi_jax import presets

CASES = {
    "paper_ddim20": ("paper", "ddim", 20, (1, 64)),
    "paper_ddpm1000": ("paper", "ddpm", 1000, (1,)),
    "simple_ddim5": ("simple", "ddim", 5, (1, 64)),
    "cpu_ddim10": ("cpu", "ddim", 10, (1, 64)),
}
# On a CPU the default run stays in minutes: the small presets only, the
# paper-size model at batch 1 when asked for with --cases.
CPU_DEFAULT = {"cpu_ddim10": (1, 64), "simple_ddim5": (1,)}


def _noop(params, obs, key):
    """Takes every argument of ``sample`` (kept: ``keep_unused``) and does almost nothing."""
    del params, key
    return obs["proprio"][0, 0, 0] + 1.0


def time_per_key(compiled, params, obs, keys) -> list[float]:
    """Seconds of ``compiled(params, obs, key)``, one call per key (at most 60 s of calls)."""
    key_of_call = iter(keys)
    return common.time_calls(
        lambda: compiled(params, obs, next(key_of_call)), repeats=len(keys), budget_s=60.0
    )


def bench_case(name, batches, repeats, dtype, fps="auto", overrides=()):
    preset, sampler, steps, default_batches = CASES[name]
    cfg = presets.model_config(preset)
    common.apply_overrides(cfg, overrides)
    cfg.dtype = dtype
    if dtype == "bfloat16" and jax.default_backend() == "gpu":
        cfg.attention_implementation = "cudnn"
    cfg.fps_implementation = fps
    nrm = policy_lib.default_normalizer(cfg)
    pol = policy_lib.make_policy(cfg, nrm)
    rows = []
    params = None
    for b in batches or default_batches:
        obs = policy_lib.example_batch(cfg, b, jax.random.PRNGKey(1), with_targets=False)
        if params is None:
            params = jax.jit(pol.init)(jax.random.PRNGKey(0), obs)
            n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))
        fn = jax.jit(lambda p, o, k: pol.sample(p, o, k, sampler=sampler, steps=steps))  # noqa: B023
        compiled, compile_s = common.aot_compile(fn, params, obs, jax.random.PRNGKey(2))
        jax.block_until_ready(compiled(params, obs, jax.random.PRNGKey(3)))  # warm-up
        # Keys made before timing: an eager PRNGKey is a dispatch of its own.
        keys = jax.block_until_ready([jax.random.PRNGKey(10 + r) for r in range(repeats)])
        times = time_per_key(compiled, params, obs, keys)
        noop, _ = common.aot_compile(jax.jit(_noop, keep_unused=True), params, obs, keys[0])
        jax.block_until_ready(noop(params, obs, keys[0]))
        overhead = statistics.median(time_per_key(noop, params, obs, keys))
        med = statistics.median(times)
        rows.append(
            dict(
                case=name,
                preset=preset,
                sampler=sampler,
                steps=steps,
                batch=b,
                params=n_params,
                compile_s=round(compile_s, 2),
                latency_ms=round(med * 1e3, 2),
                overhead_ms=round(overhead * 1e3, 3),
                per_step_ms=round(med * 1e3 / (1000 if sampler == "ddpm" else steps), 3),
                samples_per_s=round(b / med, 1),
                repeats=len(times),
            )
        )
        print(common.markdown_row(rows[-1][h] for h in HEADER), flush=True)
    return rows


HEADER = (
    "case", "batch", "params", "compile_s", "latency_ms", "overhead_ms", "per_step_ms",
    "samples_per_s",
)  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.bench.inference", description=__doc__.splitlines()[0]
    )
    ap.add_argument(
        "--cases", default=None, help="comma list, or 'all' (default: CPU-sized set on CPU)"
    )
    ap.add_argument("--batches", default=None, help="comma list overriding each case's batches")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument(
        "--fps",
        default="auto",
        choices=["xla", "pallas", "auto"],
        help="farthest point sampling implementation (model.fps_implementation)",
    )
    common.add_override_flag(ap)
    ap.add_argument("--out", default="bench_inference.json")
    args = ap.parse_args(argv)
    backend = jax.default_backend()
    per_case = {}
    if args.cases == "all":
        cases = list(CASES)
    elif args.cases:
        cases = args.cases.split(",")
    else:
        cases = list(CASES) if backend == "gpu" else list(CPU_DEFAULT)
        if backend != "gpu" and not args.batches:
            per_case = CPU_DEFAULT
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise SystemExit(f"unknown cases {unknown}; valid: {list(CASES)}")
    batches = tuple(int(b) for b in args.batches.split(",")) if args.batches else None
    env = common.environment()
    machine = f"{env['device']} ({env['backend']}), {env['processor']}"
    print(f"{common.environment_line(env)}; dtype {args.dtype}; fps {args.fps}; "
          f"overrides {args.set}")  # fmt: skip
    print(common.markdown_table(HEADER))
    rows = []
    for c in cases:
        rows += bench_case(
            c, batches or per_case.get(c), args.repeats, args.dtype, args.fps, args.set
        )
    result = dict(machine=machine, jax=env["jax"], dtype=args.dtype, overrides=args.set,
                  xla_flags=env["xla_flags"], environment=env, rows=rows)  # fmt: skip
    common.write_json(args.out, result)
    print(f"# wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
