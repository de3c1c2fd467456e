"""Generates scripted-expert demonstrations of an envs_mjx task into a zarr store.

    python -m experiments.generate_demos --task lift_ball --episodes 100 --out data/lift_ball.zarr

Attempts run in vmapped batches; only successful episodes are stored (see
envs_mjx/demos.py for the layout and the truncation rule). The same command
gives bit-identical arrays. An existing store is never overwritten without
--overwrite; a store left by an interrupted run with the same settings is
resumed automatically (re-run the same command).

Bad arguments, an unknown task and an existing store that is damaged or made
with other settings stop with one ``error: ...`` line and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import sys

from envs_mjx import demos, registry
from ppi_jax import data, errors


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, help=f"one of {', '.join(registry.ALL_TASKS)}")
    parser.add_argument("--episodes", type=int, required=True, help="successful episodes wanted")
    parser.add_argument("--out", required=True, help="path of the zarr store (a directory)")
    parser.add_argument("--seed", type=int, default=0, help="attempt i uses fold_in(key(seed), i)")
    parser.add_argument("--batch", type=int, default=16, help="attempts rolled out together")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing store")
    parser.add_argument("--num_points", type=int, default=None, help="points per cloud (env)")
    parser.add_argument(
        "--settle_steps", type=int, default=10, help="frames kept after the first success"
    )
    parser.add_argument(
        "--max_attempts", type=int, default=None, help="give up after this many attempts"
    )
    parser.add_argument("--no_progress", action="store_true", help="hide the progress bar")
    return parser


def check_args(args) -> None:
    """Raises errors.ArgumentError naming the first bad argument."""
    if args.task not in registry.ALL_TASKS:
        raise errors.ArgumentError(
            f"--task {args.task!r}: unknown task; valid: {', '.join(registry.ALL_TASKS)}"
        )
    minimum = {"episodes": 1, "batch": 1, "num_points": 1, "settle_steps": 0,
               "max_attempts": 1, "seed": 0}  # fmt: skip
    for name, lo in minimum.items():
        value = getattr(args, name)
        if value is not None and value < lo:
            raise errors.ArgumentError(f"--{name} must be >= {lo}, got {value}")
    if os.path.exists(args.out) and not args.overwrite and demos.is_zarr_group(args.out):
        data.inspect_store(args.out)  # a damaged store to be extended: say so, by name


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        check_args(args)
        overrides = {} if args.num_points is None else {"num_points": args.num_points}
        try:
            env = registry.load(args.task, **overrides)
        except ValueError as error:  # the env refuses an override (e.g. --num_points)
            raise errors.ArgumentError(f"--task {args.task}: {errors.one_line(error)}") from error
    except errors.UserError as error:
        print(f"error: {errors.one_line(error)}", file=sys.stderr)
        return 2
    try:
        summary = demos.generate_demos(
            env,
            args.out,
            args.episodes,
            seed=args.seed,
            batch=args.batch,
            overwrite=args.overwrite,
            settle_steps=args.settle_steps,
            max_attempts=args.max_attempts,
            progress=not args.no_progress,
        )
    except FileExistsError as error:  # an existing store: say why, no traceback
        print(f"error: {errors.one_line(error)}", file=sys.stderr)
        return 2
    if not summary["complete"]:
        print(
            f"stopped after {summary['attempts']} attempts with {summary['num_episodes']} of "
            f"{args.episodes} episodes (raise --max_attempts to continue)",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
