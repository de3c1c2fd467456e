"""Where a hand closes, in the frame of the object it is meant to hold, from evaluation traces.

    python -m experiments.grasp_closes TRACE.npz --hand right --object 0 [--hold_steps 8]
        [--json OUT]

``TRACE.npz`` is the file of ``python -m experiments.evaluate --trace K``
(``OUT/eval/<task>-trace.npz``). For each traced episode the report finds the first step
from which the hand stays commanded closed for ``hold_steps`` steps (a close that lasts, not
a flicker of the gripper command), and gives the hand's measured grasp point there in the
object's frame (its body frame: position and orientation from the trace's object poses), and
whether the hand held the object at any step of the episode (the env's grasp weld). The
medians of the episodes that held and of those that did not say whether a failed grasp is a
close in the wrong place (and which axis) or in the right place at the wrong time.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from envs_mjx.quaternions import quat_to_mat_xyzw_np
from experiments.bridge.traces import OPEN_THRESHOLD
from experiments.report_cli import run_report
from ppi_jax import errors

HANDS = ("left", "right")


def lasting_close(commanded_open: np.ndarray, hold_steps: int) -> int | None:
    """The first step t of (T,) commanded openness from which steps t..t+hold_steps-1 are
    all closed; None when no close lasts that long."""
    closed = np.asarray(commanded_open) < OPEN_THRESHOLD
    for t in range(len(closed) - hold_steps + 1):
        if closed[t : t + hold_steps].all():
            return t
    return None


def grasp_closes(trace: dict, hand: int, obj: int, hold_steps: int = 8) -> dict:
    """Per episode: the lasting close of ``hand`` and its grasp point in object ``obj``'s frame.

    Args:
      trace: arrays of a trace file: ``proprio (E, T, 2, 8)``, ``action (E, T, 2, 8)``,
        ``object_pose (E, T, n, 7)`` ([xyz, qxyzw]), ``grasp (E, T, 2, n)``.
      hand: 0 (left) or 1 (right); obj: the object's index.

    Returns:
      ``episodes``: per episode ``held`` (the hand held the object at some step),
      ``close_step`` (None when no close lasts) and, where it closed, ``local_mm`` (3,) and
      ``horizontal_mm`` (the distance from the object's z axis); ``held`` and ``missed``:
      counts and the medians of ``local_mm`` (per axis) and ``horizontal_mm`` of the
      episodes that closed and held, and of those that closed and did not.
    """
    for name in ("proprio", "action", "object_pose", "grasp"):
        if name not in trace:
            raise errors.ConfigError(f"the trace has no {name!r} array (an --trace file of "
                                     "experiments.evaluate has it)")  # fmt: skip
    proprio, action = np.asarray(trace["proprio"]), np.asarray(trace["action"])
    pose, grasp = np.asarray(trace["object_pose"]), np.asarray(trace["grasp"])
    if hand not in (0, 1):
        raise errors.ConfigError(f"hand={hand} must be 0 (left) or 1 (right)")
    if not 0 <= obj < pose.shape[2]:
        raise errors.ConfigError(f"object={obj} must be in [0, {pose.shape[2]}): the "
                                 f"trace has {pose.shape[2]} objects")  # fmt: skip
    if hold_steps < 1:
        raise errors.ConfigError(f"hold_steps={hold_steps} must be >= 1")
    episodes = []
    for e in range(proprio.shape[0]):
        out = {"held": bool(grasp[e, :, hand, obj].any()), "close_step": None}
        t = lasting_close(action[e, :, hand, 7], hold_steps)
        if t is not None:
            offset = proprio[e, t, hand, :3] - pose[e, t, obj, :3]
            local = quat_to_mat_xyzw_np(pose[e, t, obj, 3:7]).T @ offset
            horizontal = float(1000 * np.hypot(local[0], local[1]))
            out.update(close_step=int(t), local_mm=(1000 * local).round(1).tolist(),
                       horizontal_mm=round(horizontal, 1))  # fmt: skip
        episodes.append(out)

    def group(held: bool) -> dict:
        rows = [ep for ep in episodes if ep["close_step"] is not None and ep["held"] == held]
        if not rows:
            return {"episodes": 0}
        local = np.array([ep["local_mm"] for ep in rows])
        horizontal = np.median([ep["horizontal_mm"] for ep in rows])
        return {
            "episodes": len(rows),
            "median_local_mm": np.median(local, axis=0).round(1).tolist(),
            "median_horizontal_mm": round(float(horizontal), 1),
        }

    return {
        "hand": HANDS[hand], "object": int(obj), "hold_steps": int(hold_steps),
        "never_closed": sum(ep["close_step"] is None for ep in episodes),
        "episodes": episodes, "held": group(True), "missed": group(False),
    }  # fmt: skip


def format_table(result: dict) -> str:
    lines = [
        f"{result['hand']} hand, object {result['object']}: its grasp point in the object's "
        f"frame at the first close that lasts {result['hold_steps']} steps",
        "",
        "| episode | held | close step | x mm | y mm | z mm | horizontal mm |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, ep in enumerate(result["episodes"]):
        if ep["close_step"] is None:
            lines.append(f"| {i} | {ep['held']} | never | | | | |")
            continue
        x, y, z = ep["local_mm"]
        lines.append(f"| {i} | {ep['held']} | {ep['close_step']} | {x} | {y} | {z} | "
                     f"{ep['horizontal_mm']} |")  # fmt: skip
    for name in ("held", "missed"):
        g = result[name]
        if g["episodes"]:
            lines.append(f"{name}: {g['episodes']} episodes, median x / y / z "
                         f"{' / '.join(str(v) for v in g['median_local_mm'])} mm, horizontal "
                         f"{g['median_horizontal_mm']} mm")  # fmt: skip
    if result["never_closed"]:
        lines.append(f"never closed for {result['hold_steps']} steps: {result['never_closed']} "
                     f"of {len(result['episodes'])} episodes")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("trace", help="a trace file (experiments.evaluate --trace)")
    p.add_argument("--hand", default="right", choices=HANDS)
    p.add_argument("--object", type=int, default=0, help="the object's index (default 0)")
    p.add_argument("--hold_steps", type=int, default=8, help="steps a close must last")
    p.add_argument("--json", default="", help="also write the result to this file")
    args = p.parse_args(argv)

    def compute() -> dict:
        try:
            with np.load(args.trace) as f:
                trace = {k: f[k] for k in f.files}
        except ValueError as error:  # not an .npz
            raise errors.ConfigError(f"{args.trace}: not a trace file ({error})") from None
        return grasp_closes(trace, HANDS.index(args.hand), args.object, args.hold_steps)

    return run_report(compute, format_table, args.json or None)


if __name__ == "__main__":
    sys.exit(main())
