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

The first frame of every episode gets a second measure, how far the next keypose follows
the scene: at that frame the hands are at their start pose in every episode, so only the
point cloud tells where the object lies. Per split, arm and axis it fits the predicted next
keypose position to its label across the episodes' first frames (least squares) and prints
the slope (1: the prediction moves with the object; 0: it stays at one place whatever the
scene), the residual spread around that fit and the labels' own spread (a policy that
predicts the labels' mean is off by the latter).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from experiments.report_cli import run_report
from ppi_jax import errors

ARMS = ("left", "right")


def pick_frames(frames: np.ndarray, num: int, seed: int) -> np.ndarray:
    """(num,) distinct frames drawn from ``frames`` with a seeded generator, sorted (all
    of them when there are fewer)."""
    rng = np.random.default_rng(seed)
    if len(frames) <= num:
        return np.sort(frames)
    return np.sort(rng.choice(frames, size=num, replace=False))


def first_frames(episode: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """(E',) the first frame of each episode that has frames in ``pool``; ``episode`` (T,)
    is the episode of every frame, in store order."""
    starts = np.flatnonzero(np.diff(episode, prepend=-1) != 0)
    return starts[np.isin(starts, pool)]


AXES = ("x", "y", "z")


def following(predicted: np.ndarray, label: np.ndarray) -> dict:
    """How far predicted positions follow their labels across frames, per arm and axis.

    Args:
      predicted, label: (F, 2, 3) positions (m) of the arms' next keyposes, F >= 2 frames.
    Returns:
      ``{arm: {axis: {"slope", "residual_mm", "label_spread_mm"}}}``: the least-squares
      slope of ``predicted`` on ``label`` (None where the labels do not vary), the standard
      deviation of ``predicted`` around that line and the standard deviation of ``label``.
    """
    predicted, label = np.asarray(predicted, np.float64), np.asarray(label, np.float64)
    if predicted.shape != label.shape or predicted.ndim != 3 or predicted.shape[1:] != (2, 3):
        raise ValueError(f"following: expected two (F, 2, 3) arrays, got {predicted.shape} "
                         f"and {label.shape}")  # fmt: skip
    if predicted.shape[0] < 2:
        raise ValueError("following: needs at least 2 frames")
    out = {}
    for a, arm in enumerate(ARMS):
        out[arm] = {}
        for i, axis in enumerate(AXES):
            x, y = label[:, a, i], predicted[:, a, i]
            dx, dy = x - x.mean(), y - y.mean()
            var = float(np.mean(dx * dx))
            slope = float(np.mean(dx * dy) / var) if var > 1e-12 else None
            resid = dy - (slope or 0.0) * dx
            out[arm][axis] = {"slope": slope, "residual_mm": float(1e3 * resid.std()),
                              "label_spread_mm": float(1e3 * np.sqrt(var))}  # fmt: skip
    return out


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

    def predict(picked: np.ndarray) -> tuple[dict, dict]:
        """The policy's predictions and the labels of the frames ``picked``; a last,
        partial batch is padded with its last frame (one compiled shape) and cut back."""
        rng = np.random.default_rng([seed, 1])
        preds, batches = [], []
        for start in range(0, len(picked), batch_size):
            chunk = picked[start : start + batch_size]
            batch = data.make_batch(ds, np.pad(chunk, (0, batch_size - len(chunk)), "edge"), rng)
            obs = {k: batch[k] for k in policy_lib.OBS_KEYS}
            key = jax.random.PRNGKey(seed + start)
            pred = jax.device_get(sample(params, obs, key))
            preds.append({k: v[: len(chunk)] for k, v in pred.items()})
            batches.append({k: v[: len(chunk)] for k, v in batch.items()})
        names = [k for k in INTERFACES if k in preds[0]]  # the variant's interfaces
        joined = {k: np.concatenate([p[k] for p in preds]) for k in names}
        labels = {k: np.concatenate([b[k] for b in batches]) for k in (*INTERFACES, "proprio")}
        return joined, labels

    out = {"workdir": os.path.abspath(workdir), "store": run_config.data.path}
    for split, pool in (("train", ds.train_frames), ("val", ds.val_frames)):
        if len(pool) == 0:
            raise errors.ConfigError(f"{run_config.data.path}: no {split} frames")
        out[split] = split_errors(*predict(pick_frames(pool, frames, seed)))
        starts = first_frames(ds.episode, pool)
        out[split]["first_frames"] = {"frames": int(len(starts)), "following": None}
        if len(starts) >= 2:
            joined, labels = predict(starts)
            if "keyposes" in joined:
                out[split]["first_frames"]["following"] = following(
                    joined["keyposes"][:, :, 0, :3], labels["keyposes"][:, :, 0, :3]
                )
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
    lines += ["", "First frames, next keypose against its label: slope (residual / labels' "
              "spread, mm) per axis", "", "| split | episodes | arm | x | y | z |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for split in ("train", "val"):
        first = result[split].get("first_frames") or {}
        for arm in ARMS:
            axes = (first.get("following") or {}).get(arm)
            cells = ["n/a"] * 3 if axes is None else [
                f"{'n/a' if f['slope'] is None else format(f['slope'], '.2f')} "
                f"({f['residual_mm']:.0f} / {f['label_spread_mm']:.0f})"
                for f in (axes[axis] for axis in AXES)
            ]  # fmt: skip
            lines.append(f"| {split} | {first.get('frames', 0)} | {arm} | {' | '.join(cells)} |")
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
    return run_report(
        lambda: open_loop_errors(args.workdir, frames=args.frames, seed=args.seed,
                                 batch_size=args.batch_size, which=args.which),
        format_table, args.json)  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
