"""Training throughput (samples/s) of the PPI train step, with and without the input pipeline.

    python -m experiments.bench.train --out bench_train.json            # cpu + paper on CPU
    python -m experiments.bench.train --presets paper --batch paper=64 \\
        --dtype bfloat16 --attention cudnn --steps 50                   # on an H100

For each preset it trains the model of ``experiments/configs/ppi.py`` (the
configs the trainer runs) on a synthetic demonstration store with as many
points per frame as the model reads, through ``ppi_jax.train``'s jitted,
donated, data-parallel step:

* ``excluded``: one batch already on the device, stepped ``--steps`` times:
  the accelerator's speed alone;
* ``included``: every step gets a fresh batch from ``ppi_jax.data`` (gather,
  point subsampling, one-hot language) assembled and transferred by the
  prefetch thread, as in training; ``data_wait_fraction`` is the share of the
  time the step loop waited for input (about 0 means the pipeline keeps up).

Times are medians over ``--repeats`` blocks of ``--steps`` steps after one
compile-and-warm-up step; compile time is reported separately. A benchmark,
not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

import jax

from experiments.bench import common
from experiments.configs import ppi as ppi_configs
from ppi_jax import data, train
from ppi_jax import policy as policy_lib

DEFAULT_BATCH = {"cpu": 32, "simple": 64, "paper": 64}
CPU_BATCH = {"paper": 8}  # the paper-size model is far too slow on CPU at batch 64


def parse_batches(text: str) -> dict[str, int]:
    """``"cpu=32,paper=64"`` -> {"cpu": 32, "paper": 64}."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = part.partition("=")
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"--batch entry {part!r} is not PRESET=POSITIVE_INT")
        out[name] = int(value)
    return out


def bench_config(
    preset: str, batch_size: int, dtype: str, attention: str, num_steps: int, remat: bool = False
):
    """The training config of ``lift_ball,<preset>`` with benchmark settings."""
    config = ppi_configs.get_config(f"lift_ball,{preset}")
    config.model.dtype = dtype
    config.model.remat = remat
    config.model.attention_implementation = attention
    config.train.batch_size = batch_size
    config.train.num_steps = max(num_steps, 2)
    config.train.warmup_steps = 1
    config.data.crop_lo, config.data.crop_hi = (), ()
    return config


def bench_preset(preset: str, batch_size: int, args, workdir: str) -> list[dict]:
    """Both pipeline settings for one preset; returns two table rows."""
    config = bench_config(
        preset, batch_size, args.dtype, args.attention, args.steps, remat=args.remat
    )
    common.apply_overrides(config.model, args.set)
    m = config.model
    store = os.path.join(workdir, f"{preset}.zarr")
    data.write_synthetic_store(
        store, num_episodes=args.episodes, episode_len=args.episode_len,
        num_points=int(m.num_points) * 2, seed=0,
    )  # fmt: skip
    config.data.path = store
    config.data.val_fraction = 0.0
    ds = data.load_dataset(store, m, config.data, 0)
    mesh = train.make_mesh()
    train.validate_config(config, mesh.devices.size)
    fns = train.compiled_functions(config, ds.normalizer, mesh)
    example = data.train_batch(ds, 0, batch_size, 0)
    state = fns.init({k: example[k][:1] for k in policy_lib.OBS_KEYS})
    put = lambda b: jax.device_put(b, fns.batch_sharding)  # noqa: E731
    batch = put(example)

    start = time.perf_counter()
    state, metrics = fns.train_step(state, batch)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start
    host_start = time.perf_counter()
    for s in range(4):
        data.train_batch(ds, s, batch_size, 0)
    host_batch_ms = 1e3 * (time.perf_counter() - host_start) / 4

    holder = {"state": state, "step": 1}

    def excluded():
        st = holder["state"]
        for _ in range(args.steps):
            st, out = fns.train_step(st, batch)
        jax.block_until_ready(out)
        holder["state"] = st

    def included():
        st = holder["state"]
        items = data.Prefetcher(
            lambda s: data.train_batch(ds, s, batch_size, 0),
            start=holder["step"], stop=holder["step"] + args.steps, size=2, put=put,
        )  # fmt: skip
        t0 = time.perf_counter()
        for b in items:
            st, out = fns.train_step(st, b)
        jax.block_until_ready(out)
        holder["wait"].append(items.wait_s / (time.perf_counter() - t0))
        holder["state"], holder["step"] = st, holder["step"] + args.steps

    holder["wait"] = []
    rows = []
    for name, block in (("excluded", excluded), ("included", included)):
        seconds = statistics.median(common.time_calls(block, repeats=args.repeats))
        rows.append(
            {
                "preset": preset,
                "pipeline": name,
                "batch_size": batch_size,
                "samples_per_s": args.steps * batch_size / seconds,
                "step_ms": 1e3 * seconds / args.steps,
                "compile_s": compile_s,
                "host_batch_ms": host_batch_ms,
                "data_wait_fraction": statistics.median(holder["wait"]) if holder["wait"] else 0.0,
                "num_points": int(m.num_points),
                "dtype": m.dtype,
                "attention": m.attention_implementation or "xla",
                "remat": bool(m.remat),
                "overrides": list(args.set),
            }
        )
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows of :func:`bench_preset` as an aligned text table."""
    header = ("preset", "pipeline", "batch", "samples/s", "step ms", "wait", "host ms",
              "compile s")  # fmt: skip
    cells = [
        (r["preset"], r["pipeline"], str(r["batch_size"]), f"{r['samples_per_s']:.1f}",
         f"{r['step_ms']:.1f}", f"{r['data_wait_fraction']:.2f}", f"{r['host_batch_ms']:.1f}",
         f"{r['compile_s']:.1f}")
        for r in rows
    ]  # fmt: skip
    return common.text_table(header, cells)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench.train", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--presets", default="cpu,paper", help="comma-separated presets")
    parser.add_argument(
        "--batch", default="", help="per-preset batch sizes, e.g. cpu=32,paper=64 (defaults: "
        f"{DEFAULT_BATCH}, on CPU {CPU_BATCH})",
    )  # fmt: skip
    parser.add_argument("--steps", type=int, default=10, help="train steps per timed block")
    parser.add_argument("--repeats", type=int, default=3, help="timed blocks (median)")
    parser.add_argument("--episodes", type=int, default=6, help="synthetic episodes")
    parser.add_argument("--episode_len", type=int, default=40, help="frames per episode")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--attention", default="", choices=("", "xla", "cudnn"))
    parser.add_argument("--remat", action="store_true", help="rematerialise layer activations")
    parser.add_argument("--out", default="", help="write the rows and environment as JSON")
    common.add_override_flag(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    presets = [p for p in args.presets.split(",") if p]
    batches = dict(DEFAULT_BATCH)
    if jax.default_backend() == "cpu":
        batches.update(CPU_BATCH)
    batches.update(parse_batches(args.batch))
    for value, name in ((args.steps, "--steps"), (args.repeats, "--repeats")):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    env = common.environment()
    rows = []
    with tempfile.TemporaryDirectory() as workdir:
        for preset in presets:
            if preset not in batches:
                raise ValueError(f"unknown preset {preset!r}; valid: {sorted(batches)}")
            new = bench_preset(preset, batches[preset], args, workdir)
            rows += new
            summary = ", ".join(f"{r['pipeline']} {r['samples_per_s']:.1f}" for r in new)
            print(f"{preset}: samples/s {summary}", flush=True)
    print(f"\n{common.environment_line(env)}")
    print(format_table(rows))
    if args.out:
        common.write_json(args.out, {"environment": env, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
