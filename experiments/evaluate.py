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
(``experiments.train.eval_batch_size``: the fewest batches of <= 64 episodes,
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
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from envs_mjx import metrics as env_metrics
from envs_mjx import variants as env_variants
from envs_mjx import video
from envs_mjx.rollout import episode_keys, expert_policy, rollout_episodes
from experiments.overrides import parse_override
from ppi_jax import evaluation

DEFAULT_VARIANT = "default"
DEFAULT_BATCH_SIZE = 32  # the CPU batch of experiments.bench.eval (CPU rollouts stay <= 64)
DEFAULT_REPLAN_EVERY = 10
DEFAULT_SETTLE_STEPS = 10
DEFAULT_VIDEO_SIZE = (video.DEFAULT_WIDTH, video.DEFAULT_HEIGHT)


# ---------------------------------------------------------------- envs and policies
def load_run_config(workdir: str):
    """``workdir/config.json`` as a ConfigDict, or None when there is none."""
    import ml_collections

    from ppi_jax import errors

    path = os.path.join(workdir, "config.json")
    if not os.path.isfile(path):
        return None
    return ml_collections.ConfigDict(errors.read_json(path, "the run's config"))


def default_batch_size(num_episodes: int) -> int:
    """Episodes per batch when none is given: the trainer's ``eval_batch_size`` (the
    fewest batches of <= 64 episodes, evenly filled); results depend on it."""
    from experiments.train import eval_batch_size

    return eval_batch_size(num_episodes)


def make_env(task: str, variant: str = DEFAULT_VARIANT, run_config=None, overrides=None):
    """The env of ``task``; with a run config, the one its demonstrations used.

    For the run's own task the env config stored with its demonstrations
    (``config.data.path``) is used when the store exists; otherwise, and for
    other tasks, the task default with the run's cloud size. A variant other
    than ``default`` is passed as the env config override ``variant=<name>``;
    ``overrides`` (a dict of env config keys, ``--env_set``) come last.
    """
    from envs_mjx import demos, registry

    env_config = None
    if run_config is not None:
        data_path = run_config.get("data", {}).get("path", "")
        if task == run_config.get("task") and data_path and demos.is_zarr_group(data_path):
            from ppi_jax import data

            env_config = data.open_store(data_path)[1].get("env_config")
        if env_config is None and "demos" in run_config:
            env_config = {"num_points": int(run_config.demos.num_points)}
    extra = {} if variant == DEFAULT_VARIANT else {"variant": variant}
    return registry.load(task, config=env_config, **extra, **dict(overrides or {}))


# Policy functions are pure functions of the policy spec (model_config.json +
# normalizer.json), so loads of the same spec share them, and rollout policies are
# shared per (policy, env, settings): repeated evaluations in one process (a
# notebook, a trainer evaluating every N steps) reuse the compiled rollout.
_POLICIES: dict[str, Any] = {}
_ROLLOUT_POLICIES: dict[tuple, tuple] = {}
_MAX_CACHED = 8


def _spec_text(workdir: str) -> str:
    parts = []
    for name in ("model_config.json", "normalizer.json"):
        with open(os.path.join(workdir, name)) as f:
            parts.append(f.read())
    return "\n".join(parts)


def load_ppi_policy(workdir: str, which="best", ema: bool = True):
    """``ppi_jax.policy.load_policy`` whose policy functions are shared between loads
    of the same spec (the weights are always read afresh); returns (policy, params)."""
    from ppi_jax.policy import load_policy

    policy, params = load_policy(workdir, which=which, ema=ema)
    spec = _spec_text(workdir)
    if spec not in _POLICIES and len(_POLICIES) >= _MAX_CACHED:
        _POLICIES.pop(next(iter(_POLICIES)))
    return _POLICIES.setdefault(spec, policy), params


def ppi_policy(
    workdir: str,
    env,
    run_config=None,
    *,
    which="best",
    ema: bool = True,
    sampler: str | None = None,
    steps: int | None = None,
    loaded=None,
):
    """The policy of ``workdir`` as a rollout policy for ``env``; returns (policy, params).

    The input crop is the run's ``data`` crop box. ``loaded``: an already loaded
    ``(ppi_jax policy, params)`` (several tasks, one load).
    """
    from experiments import policy_adapter
    from ppi_jax.data import input_crop

    policy, params = loaded or load_ppi_policy(workdir, which=which, ema=ema)
    crop = input_crop(run_config.data) if run_config is not None and "data" in run_config else None
    crop_key = None if crop is None else tuple(np.concatenate(crop).tolist())
    key = (id(policy), id(env), int(env.tracked_object), crop_key, sampler or None, steps or None)
    if key not in _ROLLOUT_POLICIES:
        if len(_ROLLOUT_POLICIES) >= _MAX_CACHED:
            _ROLLOUT_POLICIES.pop(next(iter(_ROLLOUT_POLICIES)))
        rollout_policy = policy_adapter.make_rollout_policy(
            policy, env.tracked_object, crop=crop, sampler=sampler or None, steps=steps or None
        )
        # The entry holds policy and env, so their ids stay unambiguous while it lives.
        _ROLLOUT_POLICIES[key] = (policy, env, rollout_policy)
    return _ROLLOUT_POLICIES[key][2], params


# ------------------------------------------------------------------------ harness
def interface_predictions(carry) -> dict | None:
    """Query points and predicted interfaces from a logged policy carry, None if absent.

    ``carry``: the ``carry_log["carry"]`` of a rollout, (E, P, ...) leaves; the PPI
    adapter's carry is a dict with ``query_points`` and the predicted ``keyposes`` /
    ``pointflow`` (experiments/policy_adapter.py); the expert's is its plan.
    """
    if not isinstance(carry, dict) or "query_points" not in carry:
        return None
    return {
        "query_points": np.asarray(carry["query_points"][:, 0]),  # fixed at reset
        "keyposes": None if "keyposes" not in carry else np.asarray(carry["keyposes"]),
        "pointflow": None if "pointflow" not in carry else np.asarray(carry["pointflow"]),
    }


def recording_step_log(state, action, next_state) -> dict:
    """``ground_truth_step`` plus, under ``"video"``, the geom poses a frame is rendered from
    (``envs_mjx.video.recording_step``): the step log of evaluations that write videos."""
    return {
        **env_metrics.ground_truth_step(state, action, next_state),
        "video": video.recording_step(state, action, next_state),
    }


def episode_recordings(result: dict, count: int) -> list[dict]:
    """What a video needs of the first ``count`` episodes of a rollout batch (host arrays).

    ``result``: ``rollout_episodes(..., step_log=recording_step_log, carry_log=True)``.
    Each recording has ``geom_xpos (T, G, 3)``, ``geom_xmat (T, G, 3, 3)``, the env steps
    of the policy calls ``call_steps (P,)`` and their predictions ``pointflow (P, K, Nq, 3)``
    and ``keyposes (P, 2, K, 8)`` (None when the policy predicts none, as the expert).
    """
    poses, calls = result["step_log"]["video"], result["carry_log"]
    preds = interface_predictions(calls["carry"]) or {}
    recordings = []
    for i in range(count):
        recordings.append({
            "geom_xpos": np.asarray(poses["geom_xpos"][i]),
            "geom_xmat": np.asarray(poses["geom_xmat"][i]),
            "call_steps": np.asarray(calls["step"][i]),
            **{name: None if preds.get(name) is None else preds[name][i]
               for name in ("pointflow", "keyposes")},
        })  # fmt: skip
    return recordings


def write_videos(
    env,
    recordings: list[dict],
    paths: list[str],
    *,
    camera_name: str = "front",
    size: tuple[int, int] = DEFAULT_VIDEO_SIZE,
    log=print,
) -> list[str]:
    """Renders recordings (:func:`episode_recordings`) with their overlays to ``paths``.

    ``size``: (width, height) of the frames; one frame per env step, played in real time
    (``1 / env.control_dt`` frames per second).
    """
    spec = video.video_camera(env.cameras, camera_name, *size)
    render = video.make_renderer(env.mjx_model, spec)
    for i, (recording, path) in enumerate(zip(recordings, paths, strict=True)):
        frames = render(recording["geom_xpos"], recording["geom_xmat"])
        frames = video.overlay_episode(
            frames, spec, recording["call_steps"], pointflow=recording["pointflow"],
            keyposes=recording["keyposes"],
        )  # fmt: skip
        video.write_video(path, frames, fps=1.0 / env.control_dt)
        log(f"  video {i + 1}/{len(paths)}: {len(frames)} frames -> {path}")
    return paths


def score_episodes(
    result: dict,
    *,
    max_steps: int,
    tracked_object: int,
    settle_steps: int = DEFAULT_SETTLE_STEPS,
    rule: evaluation.KeyframeRule = evaluation.DEFAULT_RULE,
    milestone_names: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """Per-episode results of one rollout batch (host arrays, leading axis E).

    ``result``: ``rollout_episodes(..., step_log=envs_mjx.metrics.ground_truth_step,
    carry_log=True)`` fetched to the host. ``milestone_names``: the env's
    (``env.milestone_names``); each gives ``milestone_<name>`` (E,) bool, whether the
    episode reached it at any step (``result["metrics"]["milestones_max"]``).
    """
    steps = np.asarray(result["steps_to_success"], np.int64)
    log = result["step_log"]
    episodes = {
        "success": np.asarray(result["success"], bool),
        "final_success": np.asarray(result["final_success"], bool),
        "steps_to_success": steps,
        **env_metrics.table_contact_counts(log["table_contacts"]),
    }
    if milestone_names:
        reached = np.asarray(result["metrics"]["milestones_max"]).reshape(steps.shape[0], -1)
        if reached.shape[1] != len(milestone_names):
            raise ValueError(
                f"{reached.shape[1]} milestones in the rollout, names {milestone_names}"
            )
        for i, name in enumerate(milestone_names):
            episodes[f"{evaluation.MILESTONE_PREFIX}{name}"] = reached[:, i] > 0.5
    preds = interface_predictions(result["carry_log"]["carry"])
    carry = result["carry_log"]["carry"]
    if isinstance(carry, dict) and "inputs_finite" in carry:
        flags = np.asarray(carry["inputs_finite"], bool).reshape(steps.shape[0], -1)
        episodes["nonfinite_input_calls"] = np.sum(~flags, axis=1).astype(np.int64)
    else:  # a policy that reads no observation arrays (the expert)
        episodes["nonfinite_input_calls"] = np.zeros(steps.shape, np.int64)
    if preds is None:
        nan = np.full(steps.shape, np.nan)
        episodes.update({name: nan for name in evaluation.INTERFACE_METRICS})
        episodes["scored_calls"] = np.zeros(steps.shape, np.int64)
        return episodes
    errors = evaluation.interface_errors(
        call_steps=np.asarray(result["carry_log"]["step"]),
        lengths=evaluation.scored_lengths(steps, settle_steps, max_steps),
        joint_vel=np.asarray(log["joint_vel"]),
        openness=np.asarray(log["action"])[..., 7],
        proprio=np.asarray(log["proprio"]),
        object_pose=np.asarray(log["object_pose"])[:, :, tracked_object],
        query_points=preds["query_points"],
        keyposes=preds["keyposes"],
        pointflow=preds["pointflow"],
        rule=rule,
    )
    return {**episodes, **errors}


def evaluate_policy(
    env,
    policy,
    params: Any,
    *,
    num_episodes: int,
    max_steps: int,
    replan_every: int,
    seed: int = 0,
    batch_size: int | None = None,
    settle_steps: int = DEFAULT_SETTLE_STEPS,
    rule: evaluation.KeyframeRule = evaluation.DEFAULT_RULE,
    progress: bool = False,
    desc: str | None = None,
    record: int = 0,
    cloud: str = "replan",
) -> dict:
    """Rolls out ``num_episodes`` episodes in batches and scores them.

    Args:
      env: an envs_mjx env; policy: an ``envs_mjx.rollout`` policy; params: its params.
      num_episodes: episodes; episode ``i`` uses ``fold_in(key(seed), i)``.
      max_steps, replan_every: as in ``rollout_episodes``.
      batch_size: episodes per jitted call (default :func:`default_batch_size`); the
        last batch is padded to it, so one program serves every batch. Episode ``i``'s
        randomness does not depend on it, its float rounding does: results are
        reproducible for a given seed and batch size (module docstring).
      settle_steps, rule: the scored segment and the keyframe rule of the
        interface metrics (``ppi_jax.evaluation``).
      progress: show a tqdm bar over batches.
      record: keep :func:`episode_recordings` of the first ``record`` episodes (every
        batch then logs geom poses too, :func:`recording_step_log`: one program).
      cloud: when the rollout renders the point cloud (``envs_mjx.rollout.CLOUD_MODES``):
        before each policy call by default; ``"none"`` for a policy that never reads
        it (the expert).
    Returns:
      ``episodes``: (num_episodes,) arrays of :func:`score_episodes`;
      ``summary``: ``evaluation.summarize_episodes`` of them;
      ``wall_s``, ``first_batch_s`` (includes the compilation) and ``batch_size``;
      ``nonfinite_input_calls``: policy calls whose inputs held a NaN or inf (warned
      about when > 0); ``recordings``: a list of min(record, num_episodes) recordings
      (when record > 0).
    """
    for name, value in (("num_episodes", num_episodes), ("max_steps", max_steps),
                        ("replan_every", replan_every)):  # fmt: skip
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    batch_size = min(int(batch_size or default_batch_size(num_episodes)), num_episodes)
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if isinstance(record, bool) or not isinstance(record, int) or record < 0:
        raise ValueError(f"record must be an int >= 0, got {record!r}")
    step_log = recording_step_log if record else env_metrics.ground_truth_step
    key = jax.random.PRNGKey(seed)
    parts, successes, recordings = [], 0, []
    start = time.perf_counter()
    first_batch_s = None
    num_batches = math.ceil(num_episodes / batch_size)
    bar = tqdm(range(num_batches), desc=desc, unit="batch", disable=not progress, leave=False)
    for b in bar:
        first = b * batch_size
        keys = episode_keys(key, batch_size, first)
        result = rollout_episodes(
            env, policy, params, keys, max_steps, replan_every,
            step_log=step_log, carry_log=True, cloud=cloud,
        )  # fmt: skip
        keep = min(batch_size, num_episodes - first)
        result = jax.tree.map(lambda x, keep=keep: np.asarray(x)[:keep], jax.device_get(result))
        if len(recordings) < record:
            recordings += episode_recordings(result, min(keep, record - len(recordings)))
        part = score_episodes(
            result, max_steps=max_steps, tracked_object=int(env.tracked_object),
            settle_steps=settle_steps, rule=rule,
            milestone_names=tuple(getattr(env, "milestone_names", ())),
        )  # fmt: skip
        parts.append(part)
        successes += int(part["success"].sum())
        if first_batch_s is None:
            first_batch_s = time.perf_counter() - start
        bar.set_postfix(success=f"{successes}/{first + keep}")
    bar.close()
    episodes = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    nonfinite = int(episodes["nonfinite_input_calls"].sum())
    if nonfinite:
        bad = int(np.count_nonzero(episodes["nonfinite_input_calls"]))
        warnings.warn(
            f"{desc or 'evaluation'}: {nonfinite} policy call(s) in {bad} of {num_episodes} "
            "episode(s) had NaN or inf inputs (their actions are NaN); see "
            "episodes['nonfinite_input_calls']",
            stacklevel=2,
        )
    out = {
        "episodes": episodes,
        "summary": evaluation.summarize_episodes(episodes),
        "wall_s": time.perf_counter() - start,
        "first_batch_s": first_batch_s,
        "batch_size": batch_size,
        "nonfinite_input_calls": nonfinite,
    }
    if record:
        out["recordings"] = recordings
    return out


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
            desc=f"{task}/{variant}", record=args.videos,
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
