"""Open-loop interface errors of a trained run on its own demonstrations, training
episodes against validation episodes.

    python -m experiments.open_loop --workdir RUN [--frames 64] [--json OUT]

Samples the run's policy (its own sampler, the best checkpoint's EMA weights) on frames
of the training and of the validation episodes of the run's store and prints, per split,
the median pointflow error and, per arm, the median keypose position and rotation error
at the next keyframe and over all K predicted keyframes, and the next keypose's signed
height error (predicted minus label; over all frames and over the frames whose next keypose
lies more than 2 cm above the current hand, where a policy that lifts too little shows a
negative bias). A policy that is precise on its
training episodes but not on held-out ones overfits its demonstrations; one that is
imprecise on both lacks capacity or input resolution. No simulator is involved: this is
the error before any closed-loop drift.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from ppi_jax import errors

ARMS = ("left", "right")


def pick_frames(frames: np.ndarray, num: int, seed: int) -> np.ndarray:
    """(num,) distinct frames drawn from ``frames`` with a seeded generator, sorted (all
    of them when there are fewer)."""
    rng = np.random.default_rng(seed)
    if len(frames) <= num:
        return np.sort(frames)
    return np.sort(rng.choice(frames, size=num, replace=False))


INTERFACES = ("keyposes", "pointflow")
RISE_M = 0.02  # a next keypose this far above the current hand counts as rising


def split_errors(predicted: dict, batch: dict) -> dict:
    """Medians of one split's predictions against its labels (mm and degrees); an
    interface the variant does not predict (absent from ``predicted``) is None."""
    from ppi_jax import evaluation

    frames = int(next(iter(batch.values())).shape[0])
    out = {"frames": frames, "pointflow_mm": None}
    if "pointflow" in predicted:
        flow = evaluation.pointflow_error(predicted["pointflow"], batch["pointflow"])  # (B,)
        out["pointflow_mm"] = float(1e3 * np.median(flow))
    if "keyposes" not in predicted:
        return {**out, **{arm: None for arm in ARMS}}
    # (B, 2, K) per arm and keyframe
    pos, rot = evaluation.keypose_arm_errors(predicted["keyposes"], batch["keyposes"])
    # signed height error of the next keypose, (B, 2); "rising": frames whose label lies
    # more than RISE_M above the current hand (a lift), where a low bias undoes the lift
    label_z = np.asarray(batch["keyposes"])[:, :, 0, 2]
    dz = np.asarray(predicted["keyposes"])[:, :, 0, 2] - label_z
    rising = label_z - np.asarray(batch["proprio"])[:, :, 2] > RISE_M
    for a, arm in enumerate(ARMS):
        out[arm] = {
            "next_keypose_mm": float(1e3 * np.median(pos[:, a, 0])),
            "next_keypose_deg": float(np.degrees(np.median(rot[:, a, 0]))),
            "all_keyposes_mm": float(1e3 * np.median(pos[:, a])),
            "all_keyposes_deg": float(np.degrees(np.median(rot[:, a]))),
            "next_keypose_dz_mm": float(1e3 * np.median(dz[:, a])),
            "rising_frames": int(rising[:, a].sum()),
            "rising_next_keypose_dz_mm": (
                float(1e3 * np.median(dz[rising[:, a], a])) if rising[:, a].any() else None
            ),  # fmt: skip
        }
    return out


def open_loop_errors(workdir: str, *, frames: int = 64, seed: int = 0, batch_size: int = 32,
                     which: str = "best") -> dict:  # fmt: skip
    """``{"train": ..., "val": ...}`` (:func:`split_errors`) of the run in ``workdir``."""
    import jax

    from experiments import bridge
    from ppi_jax import data, train
    from ppi_jax import policy as policy_lib

    run_config = bridge.require_run_config(workdir)
    policy, params = policy_lib.load_policy(workdir, which=which, ema=True)
    ds = data.load_dataset(run_config.data.path, policy.config, run_config.data,
                           train.split_seed(run_config))  # fmt: skip
    sample = jax.jit(policy.sample)
    out = {"workdir": os.path.abspath(workdir), "store": run_config.data.path}
    for split, pool in (("train", ds.train_frames), ("val", ds.val_frames)):
        if len(pool) == 0:
            raise errors.ConfigError(f"{run_config.data.path}: no {split} frames")
        picked = pick_frames(pool, frames, seed)
        rng = np.random.default_rng([seed, 1])
        preds, batches = [], []
        for start in range(0, len(picked), batch_size):
            batch = data.make_batch(ds, picked[start : start + batch_size], rng)
            obs = {k: batch[k] for k in policy_lib.OBS_KEYS}
            key = jax.random.PRNGKey(seed + start)
            preds.append(jax.device_get(sample(params, obs, key)))
            batches.append(batch)
        names = [k for k in INTERFACES if k in preds[0]]  # the variant's interfaces
        joined = {k: np.concatenate([p[k] for p in preds]) for k in names}
        labels = {k: np.concatenate([b[k] for b in batches]) for k in (*INTERFACES, "proprio")}
        out[split] = split_errors(joined, labels)
    return out


def format_table(result: dict) -> str:
    """Markdown, one row per split and arm; "n/a" for an interface the variant lacks."""

    def num(value):
        return "n/a" if value is None else f"{value:.0f}"

    lines = ["| split | frames | pointflow (mm) | arm | next keypose (mm / deg) | "
             "all keyposes (mm / deg) | next keypose height, signed (mm): all / rising |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for split in ("train", "val"):
        s = result[split]
        for arm in ARMS:
            a = s[arm] or {}
            lines.append(
                f"| {split} | {s['frames']} | {num(s['pointflow_mm'])} | {arm} | "
                f"{num(a.get('next_keypose_mm'))} / {num(a.get('next_keypose_deg'))} | "
                f"{num(a.get('all_keyposes_mm'))} / {num(a.get('all_keyposes_deg'))} | "
                f"{num(a.get('next_keypose_dz_mm'))} / {num(a.get('rising_next_keypose_dz_mm'))}"
                f" ({a.get('rising_frames', 0)} frames) |"
            )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--workdir", required=True, help="a training run directory")
    p.add_argument("--frames", type=int, default=64, help="frames per split (default 64)")
    p.add_argument("--seed", type=int, default=0, help="frame choice and sampling seed")
    p.add_argument("--batch_size", type=int, default=32)
    p.add_argument("--which", default="best", help="checkpoint: best | latest")
    p.add_argument("--json", default="", help="also write the result to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.frames < 1 or args.batch_size < 1:
        print("error: --frames and --batch_size must be >= 1", file=sys.stderr)
        return 2
    try:
        result = open_loop_errors(args.workdir, frames=args.frames, seed=args.seed,
                                  batch_size=args.batch_size, which=args.which)  # fmt: skip
    except (errors.UserError, OSError) as error:
        print(f"error: {errors.one_line(error)}", file=sys.stderr)
        return 2
    print(format_table(result))
    if args.json:
        errors.write_json_atomic(args.json, result, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
