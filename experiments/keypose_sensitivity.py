"""Which input a trained run's keyposes follow: the hands' own pose or the point cloud.

    python -m experiments.keypose_sensitivity --workdir RUN [--frames 64] [--shift_mm 20]
        [--split val] [--json OUT]

On frames of the run's demonstrations (no simulator) the policy is sampled with the same
noise on the frame as it is and with one input moved by ``shift`` along x (then y): the
observed hand positions (``proprio[..., :3]``), the whole point cloud (the policy's points
and the query points), the tracked object alone (its points among the policy's, and the
query points, which lie on it), or hands and cloud together. The printed
sensitivity is the predicted keyposes' move along that axis divided by ``shift``, per arm,
for the next keypose and the farthest (K-th), on the frames where that hand is open (it
has yet to grasp) and where it is closed:

- object ~1, proprio ~0: the keyposes go where the object is, whatever the hand's pose
  (a grasp keypose of a policy that reads the object's place follows it; one that held
  the object already moves with it too).
- cloud ~0, proprio ~1: they are placed relative to the hand (copying its pose); a
  closed-loop error of the hand then carries into the next keypose instead of being
  corrected from the scene.

Moving the cloud alone also moves the arms' own points away from the proprio, so the two
numbers need not add up to 1; moving both (the third column) is a shift of the whole
world, which a policy that generalises over the workspace follows with ~1. The shifts stay
within what training saw when ``shift`` is about ``train.proprio_noise`` (2 cm at ``cpu``).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from experiments.open_loop import ARMS, pick_frames
from experiments.report_cli import run_report
from ppi_jax import errors

AXES = ("x", "y")
INPUTS = ("proprio", "cloud", "object", "both")
PHASES = ("open", "closed")  # the hand's observed gripper state at the frame
OPEN_THRESHOLD = 0.5  # proprio[..., 7] at or above: the hand is open


def shifted(obs: dict, which: str, shift: np.ndarray, object_mask=None) -> dict:
    """``obs`` with the hands' positions (``proprio``), the points and query points
    (``cloud``), the points where ``object_mask`` (B, N) is True and the query points
    (``object``) or hands and cloud (``both``) moved by ``shift`` (3,), in world units."""
    out = dict(obs)
    if which == "object":
        if object_mask is None:
            raise ValueError("shifting the object needs its points' mask")
        mask = np.asarray(object_mask, bool)[..., None]
        out["points"] = np.where(mask, np.asarray(obs["points"]) + shift, obs["points"])
        out["query_points"] = np.asarray(obs["query_points"]) + shift
        return out
    if which in ("proprio", "both"):
        proprio = np.array(obs["proprio"], copy=True)
        proprio[..., :3] += shift
        out["proprio"] = proprio
    if which in ("cloud", "both"):
        out["points"] = np.asarray(obs["points"]) + shift
        out["query_points"] = np.asarray(obs["query_points"]) + shift
    return out


def sensitivities(base: np.ndarray, moved: np.ndarray, shift: float, axis: int) -> np.ndarray:
    """(B, 2, K) the keyposes' move along ``axis`` per unit of ``shift``.

    ``base``, ``moved``: (B, 2, K, 8) keyposes sampled with the same noise before and after
    the shift."""
    return (np.asarray(moved)[..., axis] - np.asarray(base)[..., axis]) / shift


def summarise(sens: dict, is_open: np.ndarray) -> dict:
    """Medians of :func:`sensitivities` per input, axis, arm, phase and keypose.

    Args:
      sens: ``{(input, axis): (B, 2, K)}``.
      is_open: (B, 2) bool, the hand is open at the frame.
    Returns:
      ``{arm: {phase: {"frames", input: {axis: {"next", "farthest"}}}}}`` (None where a
      phase has no frames).
    """
    out = {}
    for a, arm in enumerate(ARMS):
        out[arm] = {}
        for phase in PHASES:
            rows = is_open[:, a] if phase == "open" else ~is_open[:, a]
            entry = {"frames": int(rows.sum())}
            for name in INPUTS:
                entry[name] = {}
                for axis in AXES:
                    s = sens[(name, axis)][rows, a]  # (F, K)
                    entry[name][axis] = (
                        {"next": float(np.median(s[:, 0])), "farthest": float(np.median(s[:, -1]))}
                        if rows.any() else None
                    )  # fmt: skip
            out[arm][phase] = entry
    return out


def keypose_sensitivity(workdir: str, *, frames: int = 64, shift_mm: float = 20.0,
                        split: str = "val", seed: int = 0, batch_size: int = 32,
                        which: str = "best") -> dict:  # fmt: skip
    """:func:`summarise` of the run in ``workdir`` on ``frames`` frames of ``split``."""
    import jax

    from experiments import bridge
    from ppi_jax import data, presets, train
    from ppi_jax import policy as policy_lib

    if split not in ("train", "val"):
        raise errors.ConfigError(f"split must be train or val, got {split!r}")
    run_config = bridge.require_run_config(workdir)
    policy, params = policy_lib.load_policy(workdir, which=which, ema=True)
    if not presets.stages(policy.config)[1]:
        raise errors.ConfigError(f"{workdir}: the variant predicts no keyposes")
    ds = data.load_dataset(run_config.data.path, policy.config, run_config.data,
                           train.split_seed(run_config))  # fmt: skip
    pool = ds.train_frames if split == "train" else ds.val_frames
    if len(pool) == 0:
        raise errors.ConfigError(f"{run_config.data.path}: no {split} frames")
    if ds.object_points is None:
        raise errors.ConfigError(f"{run_config.data.path}: the store marks no points of the "
                                 "tracked object, which the 'object' shift moves")  # fmt: skip
    picked = pick_frames(pool, frames, seed)
    sample = jax.jit(policy.sample)
    shift = 1e-3 * float(shift_mm)
    rng = np.random.default_rng([seed, 1])
    sens = {(name, axis): [] for name in INPUTS for axis in AXES}
    is_open, on_object = [], []
    for start in range(0, len(picked), batch_size):
        chunk = picked[start : start + batch_size]
        batch = data.make_batch(ds, np.pad(chunk, (0, batch_size - len(chunk)), "edge"), rng)
        obs = {k: batch[k] for k in policy_lib.OBS_KEYS}
        key = jax.random.PRNGKey(seed + start)  # the same noise for every shift
        base = jax.device_get(sample(params, obs, key))["keyposes"][: len(chunk)]
        for name in INPUTS:
            for i, axis in enumerate(AXES):
                vec = np.zeros(3, np.float32)
                vec[i] = shift
                moved_obs = shifted(obs, name, vec, batch["object_mask"])
                moved = jax.device_get(sample(params, moved_obs, key))
                sens[(name, axis)].append(
                    sensitivities(base, moved["keyposes"][: len(chunk)], shift, i)
                )
        is_open.append(np.asarray(batch["proprio"])[: len(chunk), :, 7] >= OPEN_THRESHOLD)
        on_object.append(np.asarray(batch["object_mask"])[: len(chunk)].sum(-1))
    joined = {k: np.concatenate(v) for k, v in sens.items()}
    return {
        "workdir": os.path.abspath(workdir),
        "split": split,
        "frames": int(len(picked)),
        "shift_mm": float(shift_mm),
        # median count of the policy's points on the tracked object, per frame
        "object_points": float(np.median(np.concatenate(on_object))),
        "arms": summarise(joined, np.concatenate(is_open)),
    }


def format_table(result: dict) -> str:
    """Markdown, one row per arm and phase: next / farthest keypose per input and axis."""

    def cell(value):
        return "n/a" if value is None else f"{value['next']:.2f} / {value['farthest']:.2f}"

    head = " | ".join(f"{name} {axis}" for name in INPUTS for axis in AXES)
    lines = [
        f"Keyposes' move per unit shift of the input ({result['shift_mm']:.0f} mm, "
        f"{result['frames']} {result['split']} frames, a median "
        f"{result.get('object_points', 0):.0f} of the policy's points on the tracked object): "
        "next / farthest keypose",
        "",
        f"| arm | hand | frames | {head} |",
        "|---|---|---|" + "---|" * (len(INPUTS) * len(AXES)),
    ]
    for arm in ARMS:
        for phase in PHASES:
            e = result["arms"][arm][phase]
            cells = " | ".join(cell(e[name][axis]) for name in INPUTS for axis in AXES)
            lines.append(f"| {arm} | {phase} | {e['frames']} | {cells} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--workdir", required=True, help="a training run directory")
    p.add_argument("--frames", type=int, default=64, help="frames of the split (default 64)")
    p.add_argument("--shift_mm", type=float, default=20.0, help="input shift (default 20 mm)")
    p.add_argument("--split", default="val", choices=("train", "val"))
    p.add_argument("--seed", type=int, default=0, help="frame choice and sampling seed")
    p.add_argument("--batch_size", type=int, default=32)
    p.add_argument("--which", default="best", help="checkpoint: best | latest")
    p.add_argument("--json", default="", help="also write the result to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.frames < 1 or args.batch_size < 1 or args.shift_mm <= 0:
        print("error: --frames and --batch_size must be >= 1, --shift_mm > 0", file=sys.stderr)
        return 2
    return run_report(
        lambda: keypose_sensitivity(args.workdir, frames=args.frames, shift_mm=args.shift_mm,
                                    split=args.split, seed=args.seed,
                                    batch_size=args.batch_size, which=args.which),
        format_table, args.json)  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
