"""The batched harness: the env a run was trained in, its policy as a rollout policy,
closed-loop episodes in jitted batches, and their scores.

Episode ``i`` of an evaluation uses ``fold_in(key(seed), i)`` whatever the batch size (a
short last batch is padded with the next keys and the extra episodes dropped, so it
reuses the compiled program), so its scene, instruction and policy noise do not depend
on the batch size. Its outcome can: XLA compiles the vmapped physics and policy
differently for each batch width, the float rounding differs (by ~1e-7), and
closed-loop contact dynamics grow such differences into different episodes. Results
are therefore reproducible for a given seed AND batch size. The default batch size
(:func:`default_batch_size`, the trainer's too) is the fewest batches of <= 64 episodes,
evenly filled.

Scores (``ppi_jax.evaluation`` has the exact definitions): success, steps to success,
task milestones, the interface quality of the policy's predictions against the
simulator's ground truth (pointflow error over the predicted keyframes, keypose
position / rotation error at the first predicted keyframe), hand-table contacts, and
the policy calls whose inputs held a NaN or inf (``inputs_finite`` of
``ppi_jax.policy``: such a call does not stop the rollout, it is counted and warned
about).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from envs_mjx import metrics as env_metrics
from envs_mjx.rollout import IdentityCache, episode_keys, rollout_episodes
from experiments.bridge import adapter
from experiments.bridge import traces as traces_lib
from experiments.bridge.videos import episode_recordings
from ppi_jax import evaluation

DEFAULT_VARIANT = "default"
DEFAULT_BATCH_SIZE = 32  # the CPU batch of experiments.bench.eval (CPU rollouts stay <= 64)
DEFAULT_REPLAN_EVERY = 10
DEFAULT_SETTLE_STEPS = 10
MAX_EVAL_BATCH = 64  # CPU rollouts stay <= 64 (docs/known_issues.md)


def load_run_config(workdir: str):
    """``workdir/config.json`` as a ConfigDict, or None when there is none."""
    import ml_collections

    from ppi_jax import errors

    path = os.path.join(workdir, "config.json")
    if not os.path.isfile(path):
        return None
    return ml_collections.ConfigDict(errors.read_json(path, "the run's config"))


def require_run_config(workdir: str):
    """:func:`load_run_config`, raising ``errors.RunDirError`` when there is none."""
    from ppi_jax import errors

    config = load_run_config(workdir)
    if config is None:
        raise errors.RunDirError(f"{workdir} has no config.json: not a training run")
    return config


def default_batch_size(num_episodes: int) -> int:
    """Episodes per batch when none is given: the fewest batches of <= MAX_EVAL_BATCH,
    evenly filled (64 -> one batch of 64, 200 -> four of 50), so no batch is mostly
    padding; results depend on it (module docstring)."""
    batches = math.ceil(num_episodes / MAX_EVAL_BATCH)
    return math.ceil(num_episodes / batches)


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
# notebook, a trainer evaluating every N steps) reuse the compiled rollout, whose
# own cache (envs_mjx.rollout) is keyed the same way.
_POLICIES = IdentityCache(max_entries=8)
_ROLLOUT_POLICIES = IdentityCache(max_entries=8)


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
    return _POLICIES.get_or_build((), (_spec_text(workdir),), lambda: policy), params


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
    from ppi_jax.data import input_crop

    policy, params = loaded or load_ppi_policy(workdir, which=which, ema=ema)
    crop = input_crop(run_config.data) if run_config is not None and "data" in run_config else None
    return rollout_policy(policy, env, crop=crop, sampler=sampler, steps=steps), params


def rollout_policy(policy, env, *, crop=None, sampler: str | None = None,
                   steps: int | None = None):  # fmt: skip
    """``adapter.make_rollout_policy`` of a ppi_jax policy for ``env``, one per (policy,
    env, settings): a later call with the same returns the same functions, so rollouts
    of it reuse their compiled programs. ``crop``: ``data.input_crop`` or None."""
    crop_key = None if crop is None else tuple(np.concatenate(crop).tolist())
    settings = (int(env.tracked_object), crop_key, sampler or None, steps or None)
    return _ROLLOUT_POLICIES.get_or_build(
        (policy, env), settings,
        lambda: adapter.make_rollout_policy(
            policy, env.tracked_object, crop=crop, sampler=sampler or None, steps=steps or None
        ),
    )  # fmt: skip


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
    preds = adapter.interface_predictions(result["carry_log"]["carry"])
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
    trace: int = 0,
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
    for name, value in (("record", record), ("trace", trace)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    step_log = traces_lib.step_log_for(bool(record), bool(trace))
    key = jax.random.PRNGKey(seed)
    parts, successes, recordings, traces = [], 0, [], []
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
        if len(traces) < trace:
            traces += traces_lib.episode_traces(result, min(keep, trace - len(traces)))
        part = score_episodes(
            result, max_steps=max_steps, tracked_object=int(env.tracked_object),
            settle_steps=settle_steps, rule=rule,
            milestone_names=tuple(env.milestone_names),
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
    if trace:
        out["traces"] = traces
    return out
