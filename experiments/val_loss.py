"""Validation losses of trained runs on one estimator: the same held-out frames and the
same diffusion noise for every run.

    python -m experiments.val_loss --workdir RUN [RUN ...] [--split_seed 0]
        [--noise_seeds 0 1 2] [--batches N] [--which best] [--json OUT]

The trainer logs a run's validation loss on the frames and noise of its split seed
(``data.split_seed``, by default its training seed), so the logged losses of two training
seeds are two estimators and do not compare. This scores each run's checkpoint (EMA
weights) on the validation batches of one split seed (``data.val_batches``, the run's
batch size) with the noise keys the trainer draws for each of ``--noise_seeds``
(``train.validation_key``): with ``--split_seed`` and ``--noise_seeds`` equal to a run's
seed, ``--batches`` to its ``train.val_batches`` and ``--which latest``, it reproduces that
run's last logged validation loss. The runs must read the same demonstrations with the
same data settings; the split is the one ``--split_seed`` draws, so a run trained on
another split is scored partly on its own training episodes (the table says so).
"""

from __future__ import annotations

import argparse
import sys

from experiments.report_cli import run_report
from ppi_jax import errors

# Data settings that decide which frames a validation batch holds.
DATA_KEYS = (
    "path", "extra_paths", "episodes_per_store", "val_fraction", "cooldown", "pad_to",
    "keyframe_padding", "vel_threshold", "arm_joints", "crop_lo", "crop_hi",
)  # fmt: skip


def data_settings(run_config) -> dict:
    """The data settings of a run's config that decide its validation frames."""
    d = run_config.data
    return {k: (list(d[k]) if isinstance(d.get(k), tuple | list) else d.get(k)) for k in DATA_KEYS}


def val_losses(workdirs: list[str], *, split_seed: int = 0, noise_seeds=(0,),
               batches: int | None = None, which: str = "best") -> dict:  # fmt: skip
    """``{"split_seed", "batches", "batch_size", "runs": [{workdir, seed, split_seed,
    step, losses: {noise seed: metrics}, mean_loss}]}``; metrics as the trainer logs them
    (``val_loss``, ``val_pointflow``, ...)."""
    import jax

    from experiments import bridge
    from ppi_jax import data, train
    from ppi_jax import policy as policy_lib

    configs = [bridge.require_run_config(w) for w in workdirs]
    first = data_settings(configs[0])
    for workdir, config in zip(workdirs[1:], configs[1:], strict=True):
        if data_settings(config) != first:
            diff = sorted(k for k in DATA_KEYS if data_settings(config)[k] != first[k])
            raise errors.ConfigError(
                f"{workdir} reads other demonstrations or data settings than {workdirs[0]} "
                f"({', '.join(diff)}): their validation losses do not compare"
            )
    batch_size = int(configs[0].train.batch_size)
    count = int(configs[0].train.val_batches if batches is None else batches)
    model_config, _ = policy_lib.load_policy_spec(workdirs[0])
    ds = data.load_dataset(configs[0].data.path, model_config, configs[0].data, split_seed)
    val_set = data.val_batches(ds, batch_size, count, split_seed)
    if not val_set:
        raise errors.ConfigError(f"{configs[0].data.path}: no validation frames to score")
    out = {"split_seed": split_seed, "batches": len(val_set), "batch_size": batch_size,
           "runs": []}  # fmt: skip
    for workdir, config in zip(workdirs, configs, strict=True):
        policy, params, step = policy_lib.load_policy_at(workdir, which=which, ema=True)
        eval_fn = jax.jit(lambda p, b, k, policy=policy: policy.loss(p, b, k)[1])
        losses = {
            int(s): train.validation_loss(
                eval_fn, params, val_set, lambda b: b, train.validation_key(s)
            )
            for s in noise_seeds
        }  # fmt: skip
        out["runs"].append({
            "workdir": workdir,
            "seed": int(config.seed),
            "split_seed": train.split_seed(config),
            "step": int(step),
            "losses": losses,
            "mean_loss": sum(m["val_loss"] for m in losses.values()) / len(losses),
        })  # fmt: skip
    return out


def format_table(result: dict) -> str:
    seeds = list(result["runs"][0]["losses"])
    lines = [
        f"validation loss on split seed {result['split_seed']}: {result['batches']} batches "
        f"of {result['batch_size']}, noise of seed(s) {', '.join(map(str, seeds))}",
        "| run | seed | trained on split | step | "
        + " | ".join(f"noise {s}" for s in seeds) + " | mean |",
        "|---|---|---|---|" + "---|" * (len(seeds) + 1),
    ]  # fmt: skip
    for r in result["runs"]:
        own = "this one" if r["split_seed"] == result["split_seed"] else f"{r['split_seed']}"
        cells = " | ".join(f"{r['losses'][s]['val_loss']:.3f}" for s in seeds)
        lines.append(f"| {r['workdir']} | {r['seed']} | {own} | {r['step']} | {cells} | "
                     f"{r['mean_loss']:.3f} |")  # fmt: skip
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--workdir", nargs="+", required=True, help="training run directories")
    p.add_argument("--split_seed", type=int, default=0, help="the split and its frames")
    p.add_argument("--noise_seeds", type=int, nargs="+", default=[0],
                   help="noise keys, one estimate each (default 0)")  # fmt: skip
    p.add_argument("--batches", type=int, default=None,
                   help="validation batches (default: the first run's val_batches)")  # fmt: skip
    p.add_argument("--which", default="best",
                   help="checkpoint: best | best_success | latest | a step")  # fmt: skip
    p.add_argument("--json", default="", help="also write the result to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.split_seed < 0 or min(args.noise_seeds) < 0 or (args.batches or 1) < 1:
        print("error: --split_seed and --noise_seeds must be >= 0, --batches >= 1",
              file=sys.stderr)  # fmt: skip
        return 2
    which = int(args.which) if args.which.isdigit() else args.which
    return run_report(
        lambda: val_losses(args.workdir, split_seed=args.split_seed, which=which,
                           noise_seeds=args.noise_seeds, batches=args.batches),
        format_table, args.json)  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
