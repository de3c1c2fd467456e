"""Closed-loop evaluation of a trained PPI policy, or of the scripted expert, on envs_mjx tasks.

    python -m experiments.evaluate --workdir runs/lift_ball_cpu_ppi --num_episodes 1000
    python -m experiments.evaluate --workdir runs/push_box --sampler ddim --steps 20 \\
        --replan_every 10 --batch_size 64
    python -m experiments.evaluate --policy expert --tasks lift_ball push_box --out runs/experts

Per task and variant, ``--num_episodes`` episodes run as jitted batched rollouts
(``envs_mjx.rollout``: reset, every policy call and every env step inside one
compiled function), ``--batch_size`` episodes at a time, looping over batches on
the host with a progress bar. Episode ``i`` uses ``fold_in(key(--seed), i)``
whatever the batch size (a short last batch is padded with the next keys and
the extra episodes dropped, so it reuses the compiled program), so its scene,
instruction and policy noise do not depend on the batch size. Its outcome can:
XLA compiles the vmapped physics and policy differently for each batch width,
the float rounding differs (by ~1e-7), and closed-loop contact dynamics grow
such differences into different episodes. Results are therefore reproducible
for a given seed AND batch size. The default batch size is the trainer's
(``experiments.bridge.default_batch_size``: the fewest batches of <= 64 episodes,
evenly filled), so ``--num_episodes`` equal to the run's ``eval.num_episodes``
and its ``eval.seed`` reproduce ``workdir/eval.json``.

A NaN or inf in a policy input (the cloud, the hand poses or the query points)
does not stop a rollout: the policy flags the call (``inputs_finite`` of
``ppi_jax.policy``), and the report counts such calls per episode
(``nonfinite_input_calls``) and in all, with a warning when there are any.

Reported (``ppi_jax.evaluation`` has the exact definitions): success rate with a
95 % Wilson interval, steps to success, the interface quality of the policy's
predictions against the simulator's ground truth (pointflow error over the
predicted keyframes, keypose position / rotation error at the first predicted
keyframe) and hand-table contacts per episode (``envs_mjx.metrics``). Printed as
a table (errors in mm and degrees) and written to ``OUT/eval/<task>.json``
(``<task>-<variant>.json`` for a non-default variant; SI units, per-episode
arrays and the summary), OUT being ``--out`` or the workdir.

``--policy ppi`` (default) loads the policy of ``--workdir`` (``load_policy``)
and evaluates it in the env its demonstrations were made in (the store's env
config when the store is there). ``--policy expert`` runs the task's scripted
expert through the same harness and needs no checkpoint: it must reproduce the
expert's measured success (README), a check that harness and experts agree.
A variant other than ``default`` is the env config override ``variant=<name>``.
``experiments/train.py`` evaluates through :func:`evaluate_policy` as well.

``--videos K`` also writes the first K episodes of every task and variant to
``OUT/videos/<task>[-<variant>]_<i>.gif`` (``--video_format mp4`` needs
``imageio-ffmpeg``), seen from ``--video_camera`` at ``--video_size``, with the
policy's predicted pointflow and keyposes drawn on the frames they acted on (none
for the expert). The rollout then also logs every state's geom poses
(:func:`recording_step_log`), and the frames are ray-cast after it
(``envs_mjx.video``); logging is output only, so the scores are unchanged.

``--trace K`` keeps the per-step record of the first K episodes of every task and variant
(``experiments.bridge.traces``): ``OUT/eval/<task>[-<variant>]-trace.npz`` (hand poses, the
executed actions, object poses, which hand holds which object, at every env step),
``...-trace.png`` (the tracked object's lift, each gripper's command and hold) and one
printed line per episode: how high the object went and when, when both hands held it,
whether a gripper was commanded open while holding. It tells failures apart that success
and milestones lump together (an object lifted too little against one dropped).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from envs_mjx import variants as env_variants
from envs_mjx import video
from envs_mjx.rollout import expert_policy
from experiments.bridge import (
    DEFAULT_REPLAN_EVERY,
    DEFAULT_SETTLE_STEPS,
    DEFAULT_VARIANT,
    DEFAULT_VIDEO_SIZE,
    evaluate_policy,
    load_ppi_policy,
    load_run_config,
    make_env,
    ppi_policy,
    write_videos,
)
from experiments.bridge import traces as bridge_traces
from experiments.overrides import parse_override
from ppi_jax import evaluation


# ------------------------------------------------------------------------ reports
def _jsonable(value):
    """Numpy -> JSON-ready Python (lists, ints, floats; NaN -> None)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def report_name(task: str, variant: str) -> str:
    return task if variant == DEFAULT_VARIANT else f"{task}-{variant}"


def video_paths(out_dir: str, task: str, variant: str, count: int, video_format: str) -> list:
    """``out_dir/videos/<task>[-<variant>]_<i>.<video_format>`` for ``i < count``."""
    name = report_name(task, variant)
    return [os.path.join(out_dir, "videos", f"{name}_{i}.{video_format}") for i in range(count)]


def write_report(out_dir: str, task: str, variant: str, report: dict) -> str:
    """Writes ``out_dir/eval/<task>[-<variant>].json`` atomically; returns its path."""
    directory = os.path.join(out_dir, "eval")
    os.makedirs(directory, exist_ok=True)
    path = os.path.join(directory, report_name(task, variant) + ".json")
    with open(path + ".tmp", "w") as f:
        json.dump(_jsonable(report), f, indent=1)
    os.replace(path + ".tmp", path)
    return path


def write_trace_files(out_dir: str, task: str, variant: str, traces: list[dict],
                      tracked_object: int) -> str:  # fmt: skip
    """``OUT/eval/<name>-trace.npz`` and ``.png`` of an evaluation's traces; returns the
    per-episode summary lines and the paths."""
    stem = os.path.join(out_dir, "eval", report_name(task, variant) + "-trace")
    bridge_traces.write_traces(stem + ".npz", traces)
    bridge_traces.plot_traces(stem + ".png", traces, tracked_object,
                              title=report_name(task, variant))  # fmt: skip
    summaries = [bridge_traces.trace_summary(t, tracked_object) for t in traces]
    text = bridge_traces.format_trace_summaries(summaries, report_name(task, variant))
    return f"{text}\n  -> {stem}.npz, {stem}.png"


def _scaled(value, scale: float, digits: int) -> str:
    return "n/a" if value is None else f"{value * scale:.{digits}f}"


def _mean_median(summary: dict, name: str, scale: float) -> str:
    mean = _scaled(summary.get(name), scale, 1)
    median = summary.get(f"{name}_median")
    return mean if median is None else f"{mean} ({_scaled(median, scale, 1)})"


def format_table(reports: list[dict]) -> str:
    """One row per (task, variant); interface errors as mean (median) in mm / degrees."""
    header = ("task", "variant", "policy", "episodes", "success % [95% CI]", "steps",
              "pointflow mm (median)", "keypose mm (median)", "keypose deg (median)",
              "table contacts/ep")  # fmt: skip
    rows = [header]
    for r in reports:
        s = r["summary"]
        lo, hi = s["success_ci95"]
        rows.append((
            r["task"], r["variant"], r["policy"], str(s["num_episodes"]),
            f"{100 * s['success_rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]",
            _scaled(s["mean_steps_to_success"], 1, 1),
            _mean_median(s, "pointflow_error", 1e3),
            _mean_median(s, "keypose_pos_error", 1e3),
            _mean_median(s, "keypose_rot_error", 180 / math.pi),
            _scaled(s.get("table_contacts_per_episode"), 1, 2),
        ))  # fmt: skip
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for r in reports:
        rates = r["summary"].get("milestone_rates")
        if rates:
            reached = ", ".join(f"{name} {100 * rate:.1f} %" for name, rate in rates.items())
            lines.append(f"{r['task']} {r['variant']} milestones reached: {reached}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", default="", help="training run directory (the policy)")
    parser.add_argument(
        "--policy",
        choices=("ppi", "expert"),
        default="ppi",
        help="the workdir's PPI policy, or the task's scripted expert",
    )
    parser.add_argument(
        "--tasks", nargs="+", default=None, help="tasks to evaluate (default: the run's task)"
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        default=[DEFAULT_VARIANT],
        help="env variants (envs_mjx.variants): names, group names (unseen_object, lighting, "
        "distractors) or 'all'; not 'default' = env config override variant=<name>",
    )
    parser.add_argument("--num_episodes", type=int, default=100)
    parser.add_argument(
        "--batch_size",
        type=int,
        default=None,
        help="episodes per jitted rollout (default: as experiments.train evaluates, the "
        "fewest batches of <= 64, evenly filled); results depend on it",
    )
    parser.add_argument(
        "--seed", type=int, default=0,
        help="episode i uses fold_in(key(seed), i); results are reproducible for a given "
        "seed and batch size",
    )  # fmt: skip
    parser.add_argument(
        "--sampler",
        choices=("ddpm", "ddim"),
        default=None,
        help="diffusion sampler (default: the run's eval / model setting)",
    )
    parser.add_argument("--steps", type=int, default=None, help="denoising steps")
    parser.add_argument(
        "--replan_every",
        type=int,
        default=None,
        help="env steps per predicted chunk (default: the run's eval setting)",
    )
    parser.add_argument(
        "--max_steps",
        type=int,
        default=None,
        help="env steps per episode (default: the env's episode limit)",
    )
    parser.add_argument("--which", default=None, help="checkpoint: best | latest | a step")
    parser.add_argument("--env_set", action="append", default=[], type=parse_override,
                        metavar="KEY=VALUE",
                        help="env config override for every task, e.g. --env_set "
                        "max_contact_points=48 (repeatable)")  # fmt: skip
    parser.add_argument("--out", default="", help="results go to OUT/eval (default: workdir)")
    parser.add_argument("--no_progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--videos",
        type=int,
        default=0,
        help="write videos of the first K episodes per task/variant to OUT/videos",
    )
    parser.add_argument(
        "--trace",
        type=int,
        default=0,
        help="write per-step traces of the first K episodes per task/variant to "
        "OUT/eval/<task>-trace.npz and .png, and print their summaries",
    )
    parser.add_argument(
        "--video_format",
        choices=video.VIDEO_FORMATS,
        default="gif",
        help="gif, or mp4 (needs imageio-ffmpeg)",
    )
    parser.add_argument("--video_camera", default="front", help="the env camera to film from")
    parser.add_argument(
        "--video_size",
        default="{}x{}".format(*DEFAULT_VIDEO_SIZE),
        help="video frame size WIDTHxHEIGHT in pixels",
    )
    return parser


def parse_size(text: str) -> tuple[int, int]:
    """``"160x120"`` -> (160, 120); ValueError unless two positive ints."""
    parts = str(text).lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise ValueError(f"--video_size must be WIDTHxHEIGHT, e.g. 160x120; got {text!r}")
    return int(parts[0]), int(parts[1])


def _settings(args, run_config) -> dict:
    """Resolved evaluation settings: flags first, then the run's eval config, then defaults."""
    e = run_config.get("eval", {}) if run_config is not None else {}
    d = run_config.get("demos", {}) if run_config is not None else {}
    which = args.which or e.get("which", "best")
    return {
        "replan_every": args.replan_every or e.get("replan_every") or DEFAULT_REPLAN_EVERY,
        "max_steps": args.max_steps or e.get("max_steps") or None,
        "sampler": args.sampler or e.get("sampler") or None,
        "steps": args.steps or e.get("num_inference_steps") or None,
        "which": int(which) if str(which).isdigit() else which,
        "ema": bool(e.get("ema", True)),
        "settle_steps": int(d.get("settle_steps", DEFAULT_SETTLE_STEPS)),
        "rule": evaluation.keyframe_rule(run_config.get("data") if run_config else None),
    }


def prepare(args) -> dict:
    """Checks the flags and builds the envs before any rollout (ValueError names the problem).

    Returns the run config (or None), the settings, the output directory and the
    ``(task, variant, env)`` list.
    """
    if args.policy == "ppi" and not args.workdir:
        raise ValueError("--policy ppi needs --workdir (a training run directory)")
    run_config = load_run_config(args.workdir) if args.workdir else None
    if args.policy == "ppi" and run_config is None:
        raise ValueError(f"{args.workdir} has no config.json: not a training run directory")
    tasks = args.tasks or ([run_config.task] if run_config is not None and "task" in run_config
                           else None)  # fmt: skip
    if not tasks:
        raise ValueError("no task: pass --tasks (the workdir's config names none)")
    out_dir = args.out or args.workdir
    if not out_dir:
        raise ValueError("nowhere to write: pass --out or --workdir")
    if args.num_episodes < 1 or (args.batch_size is not None and args.batch_size < 1):
        raise ValueError("--num_episodes and --batch_size must be >= 1")
    for name in ("max_steps", "steps", "replan_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name} must be >= 1, got {value}")
    if args.videos < 0:
        raise ValueError(f"--videos must be >= 0, got {args.videos}")
    if args.trace < 0:
        raise ValueError(f"--trace must be >= 0, got {args.trace}")
    which = args.which
    if which is not None and not (which in ("best", "best_success", "latest")
                                  or str(which).isdigit()):  # fmt: skip
        raise ValueError(f"--which must be best, best_success, latest or a step; got {which!r}")
    video_size = parse_size(args.video_size)
    if args.videos:
        video.check_video_path(f"episode.{args.video_format}")
    env_set = dict(args.env_set)
    envs = [(task, variant, make_env(task, variant, run_config, env_set))
            for task in tasks for variant in env_variants.expand(args.variants)]  # fmt: skip
    if args.videos:
        for task, _, env in envs:
            try:
                video.video_camera(getattr(env, "cameras", ()), args.video_camera, *video_size)
            except ValueError as error:
                raise ValueError(f"--video_camera: {task}: {error}") from None
    return {"run_config": run_config, "settings": _settings(args, run_config),
            "out_dir": out_dir, "envs": envs, "video_size": video_size}  # fmt: skip


def run(args, prepared: dict | None = None, log=print) -> list[dict]:
    """Evaluates every (task, variant) of ``args``; returns the reports it wrote."""
    prepared = prepared or prepare(args)
    run_config, s = prepared["run_config"], prepared["settings"]
    loaded = None
    if args.policy == "ppi":
        loaded = load_ppi_policy(args.workdir, which=s["which"], ema=s["ema"])
    reports = []
    for task, variant, env in prepared["envs"]:
        if args.policy == "ppi":
            policy, params = ppi_policy(args.workdir, env, run_config, sampler=s["sampler"],
                                        steps=s["steps"], loaded=loaded)  # fmt: skip
        else:
            policy, params = expert_policy(env), None
        max_steps = s["max_steps"] or env.max_episode_steps
        result = evaluate_policy(
            env, policy, params, num_episodes=args.num_episodes, max_steps=max_steps,
            replan_every=s["replan_every"], seed=args.seed, batch_size=args.batch_size,
            settle_steps=s["settle_steps"], rule=s["rule"], progress=not args.no_progress,
            desc=f"{task}/{variant}", record=args.videos, trace=args.trace,
            cloud="replan" if args.policy == "ppi" else "none",
        )  # fmt: skip
        ppi = args.policy == "ppi"
        report = {
            "task": task,
            "variant": variant,
            "policy": args.policy,
            "workdir": os.path.abspath(args.workdir) if args.workdir else None,
            "checkpoint": s["which"] if ppi else None,
            "sampler": s["sampler"] if ppi else None,
            "steps": s["steps"] if ppi else None,
            "seed": args.seed,
            "num_episodes": args.num_episodes,
            "batch_size": result["batch_size"],
            "max_steps": max_steps,
            "replan_every": s["replan_every"],
            "settle_steps": s["settle_steps"],
            "keyframe_rule": s["rule"]._asdict(),
            "summary": result["summary"],
            "wall_s": result["wall_s"],
            "first_batch_s": result["first_batch_s"],
            "nonfinite_input_calls": result["nonfinite_input_calls"],
            "episodes": result["episodes"],
        }
        path = write_report(prepared["out_dir"], task, variant, report)
        log(f"{report_name(task, variant)}: {result['summary']['successes']}/"
            f"{args.num_episodes} successes in {result['wall_s']:.0f} s -> {path}")  # fmt: skip
        if args.videos:
            recordings = result["recordings"]
            paths = video_paths(prepared["out_dir"], task, variant, len(recordings),
                                args.video_format)  # fmt: skip
            width, height = prepared["video_size"]
            log(f"{report_name(task, variant)}: rendering {len(paths)} video(s), camera "
                f"{args.video_camera}, {width}x{height}")  # fmt: skip
            write_videos(env, recordings, paths, camera_name=args.video_camera,
                         size=prepared["video_size"], log=log)  # fmt: skip
        if args.trace:
            log(write_trace_files(prepared["out_dir"], task, variant, result["traces"],
                                  int(env.tracked_object)))  # fmt: skip
        reports.append(report)
    log(format_table(reports))
    return reports


def main(argv: list[str] | None = None) -> int:
    from ppi_jax import errors

    args = build_parser().parse_args(argv)
    try:
        prepared = prepare(args)
    except (ValueError, FileNotFoundError) as error:  # bad flags or directories: no traceback
        print(f"error: {errors.one_line(error)}", file=sys.stderr)
        return 2
    try:
        run(args, prepared)
    except errors.UserError as error:  # a damaged run directory, a missing step: no traceback
        print(f"error: {errors.one_line(error)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
