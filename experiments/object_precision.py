"""How precisely the policy's input points locate the tracked object: a store diagnostic.

    python -m experiments.object_precision --task lift_tray [--points 256 512 0] \\
        [--draws 4] [--set KEY=VALUE] [--json OUT]

On the first frame of every episode of the task's demonstration store (the reset state,
where the policy has to read where the object lies before it reaches for it), the policy's
points are drawn as training draws them (the config's crop box, then ``N`` random points
of it, ``observation.sample_points_host``; ``0``: every point in the box), ``--draws``
times per frame. The tracked object's points among them, in the object's own frame (its
stored pose), place it along each of its horizontal axes by the midpoint of their extent.
The table gives per point budget the mean count of object points and the error of that
estimate (rms over frames and draws, in mm) against the same estimate from every point of
the frame in the box, next to the spread of the object's place over the episodes (the std
of its world x and y): a policy whose points place the object no better than that spread
cannot follow the object by reading them, whatever it learns. The midpoint is one estimator
of many; a network may do better or worse, but not by much where few points fall on the
object.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from experiments.overrides import parse_override, training_config
from experiments.report_cli import run_report
from ppi_jax import errors

AXES = ("x", "y")


def midpoints(local: np.ndarray) -> np.ndarray:
    """(M, 3) object-frame points -> (2,) the midpoints of their x and y extents."""
    return 0.5 * (local[:, :2].min(0) + local[:, :2].max(0))


def object_precision(store: dict, crop, budgets, draws: int, seed: int = 0) -> dict:
    """The table's numbers (module docstring) of a store read by ``data.read_store``.

    Args:
      store: the store; its ``attrs["tracked_object"]`` names the object.
      crop: ``(lo, hi)`` (3,) each, or None: the policy's input box.
      budgets: point counts to draw (0: every point in the box).
      draws: random draws per frame and budget.
      seed: seed of the draws.
    Returns:
      ``{"frames", "draws", "spread_mm": {x, y}, "budgets": {str(n): {"object_points",
      "error_mm": {x, y}, "frames_without_object"}}}``.
    """
    from ppi_jax import labels, observation

    d = store["data"]
    tracked = int(store["attrs"].get("tracked_object", 0))
    segment_id = observation.object_segment_id(tracked)
    ends = np.asarray(store["episode_ends"])
    firsts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    rng = np.random.default_rng(seed)
    poses = np.asarray(d["object_pose"][firsts, tracked], np.float64)  # (E, 7)
    out = {"frames": len(firsts), "draws": int(draws),
           "spread_mm": {a: float(1000 * poses[:, i].std()) for i, a in enumerate(AXES)},
           "budgets": {}}  # fmt: skip
    for n in budgets:
        counts, errs, missing = [], [], 0
        for f, pose in zip(firsts, poses, strict=True):
            points = np.asarray(d["points"][f], np.float32)
            on_object = np.asarray(d["segment"][f]) == segment_id
            valid = observation.crop_mask(points[None], crop, xp=np)[0]
            if not (valid & on_object).any():
                raise errors.StoreError(
                    f"frame {f}: none of the tracked object's points lies in the crop box"
                )
            full = midpoints(labels.world_to_object(points[valid & on_object], pose))
            for _ in range(draws if n else 1):
                if n:
                    idx = observation.sample_points_host(rng, valid[None], int(n))[0]
                else:
                    idx = np.flatnonzero(valid)
                chosen = idx[on_object[idx]]
                counts.append(len(chosen))
                if len(chosen) == 0:
                    missing += 1
                    continue
                errs.append(midpoints(labels.world_to_object(points[chosen], pose)) - full)
        errs = np.asarray(errs).reshape(-1, 2)
        rms = np.sqrt(np.mean(errs**2, axis=0)) if len(errs) else np.full(2, np.nan)
        out["budgets"][str(int(n))] = {
            "object_points": float(np.mean(counts)),
            "error_mm": {a: float(1000 * rms[i]) for i, a in enumerate(AXES)},
            "frames_without_object": int(missing),
        }
    return out


def format_table(result: dict) -> str:
    spread = result["spread_mm"]
    lines = [
        f"Where the policy's points place the tracked object ({result['frames']} first frames, "
        f"{result['draws']} draws each): midpoint of the object's points along its own axes, "
        f"rms error against every point in the box; the object's place spreads by "
        f"{spread['x']:.1f} mm (x) and {spread['y']:.1f} mm (y) over the episodes",
        "",
        "| points | on the object | error x (mm) | error y (mm) | draws without the object |",
        "|---|---|---|---|---|",
    ]
    for n, row in result["budgets"].items():
        err = row["error_mm"]
        name = n if n != "0" else "all in the box"
        lines.append(f"| {name} | {row['object_points']:.1f} | {err['x']:.1f} | {err['y']:.1f} "
                     f"| {row['frames_without_object']} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.object_precision", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--task", default="lift_tray")
    p.add_argument("--preset", default="cpu", help="the config whose crop box and store it reads")
    p.add_argument("--store", default="", help="the store (default: the config's data.path)")
    p.add_argument("--points", nargs="+", type=int, default=[256, 512, 0],
                   help="point budgets (0: every point in the box)")  # fmt: skip
    p.add_argument("--draws", type=int, default=4, help="random draws per frame (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default="", help="also write the result to this file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   type=parse_override, help="config value (dotted key; repeatable)")  # fmt: skip
    args = p.parse_args(argv)

    def compute() -> dict:
        from ppi_jax import data

        if args.draws < 1 or any(n < 0 for n in args.points):
            raise errors.ConfigError(
                f"--draws must be >= 1 and --points >= 0, got {args.draws} and {args.points}"
            )
        try:
            config = training_config(args.task, args.preset, args.overrides)
        except (ValueError, KeyError) as error:
            raise errors.ConfigError(str(error)) from error
        path = args.store or config.data.path
        result = object_precision(data.read_store(path), data.input_crop(config.data),
                                  args.points, args.draws, args.seed)  # fmt: skip
        return {"task": args.task, "store": path, "overrides": dict(args.overrides), **result}

    return run_report(compute, format_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
