"""Closed-loop evaluation statistics: success intervals and interface quality.

Host-side numpy like ``labels.py``: these functions score one rollout after it
ran, from the simulator's ground truth logged at every step (hand poses, joint
velocities, commanded openness, object poses) and the policy's predictions
logged at every re-planning call. They know nothing about the simulator.

Definitions (all distances in world units, metres; angles in radians):

* **Scored segment.** An episode is scored on its first ``L`` steps, the cut the
  demonstrations use (``envs_mjx.demos``): ``L = min(s + settle_steps, T)`` for an
  episode first successful after ``s`` steps, else the whole rollout ``T``.
  What the policy does after the task is done is not part of its interface.
* **True keyframes.** The training-label rule (``labels.keyframe_indices``, the
  settings of the run's ``data`` config) applied to the executed segment: arm
  joint velocities and the executed commanded openness of steps ``0..L-1``.
  A prediction made at step ``c`` is compared with the first ``K`` keyframes
  strictly after ``c`` (``labels.next_keyframes``: the last one repeats when fewer
  remain), exactly the targets a demonstration with this trajectory would have
  given the sample at step ``c``. A call is scored when ``c < L - 1`` (a keyframe
  remains after it; ``L - 1`` is always one), so calls after the segment are not.
* **Pointflow error** of a call: the mean over the ``K`` predicted keyframes and
  the ``Nq`` query points of ``|predicted - true|``, where the true position of
  a query point at step ``j`` is its frame-0 position carried rigidly with the
  tracked object's true pose: ``p_j = R_j R_0^T (q - t_0) + t_j``
  (``labels.carry_points``).
* **Keypose errors** of a call, at the first predicted keyframe only: the
  position error ``|x_pred - x_true|`` and the rotation error, the angle of the
  rotation between the predicted and the true hand orientation
  (``geometry.quat_angle_between``, sign-invariant), each averaged over the two
  arms. The true pose is the MEASURED hand pose (``proprio``) at that keyframe.
* An episode's error is the mean over its scored calls (NaN when none, or when
  the policy does not predict that interface); a summary averages the episodes
  that have a value.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from ppi_jax import geometry, labels

__all__ = [
    "KeyframeRule",
    "episode_interface_errors",
    "interface_errors",
    "keyframe_rule",
    "keypose_errors",
    "pointflow_error",
    "query_tracks",
    "scored_lengths",
    "summarize_episodes",
    "true_keyframe_targets",
    "wilson_interval",
]

INTERFACE_METRICS = ("pointflow_error", "keypose_pos_error", "keypose_rot_error")


class KeyframeRule(NamedTuple):
    """Settings of ``labels.keyframe_indices`` (the trainer's ``data`` section)."""

    vel_threshold: float = 0.1
    cooldown: int = 10
    pad_to: int = 10
    arm_joints: int = 7
    padding: str = "linspace"


DEFAULT_RULE = KeyframeRule()


def keyframe_rule(data_cfg=None) -> KeyframeRule:
    """The keyframe rule of a trainer ``data`` config (the defaults when None)."""
    d = DEFAULT_RULE
    if data_cfg is None:
        return d
    return KeyframeRule(
        vel_threshold=float(data_cfg.get("vel_threshold", d.vel_threshold)),
        cooldown=int(data_cfg.get("cooldown", d.cooldown)),
        pad_to=int(data_cfg.get("pad_to", d.pad_to)),
        arm_joints=int(data_cfg.get("arm_joints", d.arm_joints)),
        padding=str(data_cfg.get("keyframe_padding", d.padding)),
    )


# ----------------------------------------------------------------------- success
def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % for ``z = 1.96``); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, center - half), min(1.0, center + half)


def scored_lengths(steps_to_success: np.ndarray, settle_steps: int, max_steps: int) -> np.ndarray:
    """(E,) steps to success (-1: never) -> (E,) int64 scored-segment lengths ``L``."""
    steps = np.asarray(steps_to_success, np.int64)
    return np.where(steps >= 0, np.minimum(steps + settle_steps, max_steps), max_steps)


# -------------------------------------------------------------- elementary errors
def pointflow_error(predicted: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Mean point distance: (..., K, Nq, 3) x (..., K, Nq, 3) -> (...)."""
    predicted, true = np.asarray(predicted, np.float64), np.asarray(true, np.float64)
    if predicted.shape != true.shape or predicted.shape[-1] != 3:
        raise ValueError(f"pointflow shapes differ or are not (..., 3): {predicted.shape}, "
                         f"{true.shape}")  # fmt: skip
    return np.linalg.norm(predicted - true, axis=-1).mean(axis=(-1, -2))


def keypose_arm_errors(predicted: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation error of hand poses, per pose.

    Args:
      predicted, true: (..., D) poses ``[x, y, z, qx, qy, qz, qw, ...]``, D >= 7, with the
        same leading shape.
    Returns:
      (pos (...), rot (...)): the Euclidean distance and the rotation angle in [0, pi]
      between the orientations.
    """
    predicted, true = np.asarray(predicted, np.float64), np.asarray(true, np.float64)
    if predicted.shape[:-1] != true.shape[:-1] or min(predicted.shape[-1], true.shape[-1]) < 7:
        raise ValueError(f"keypose shapes must be (..., >=7) alike: {predicted.shape}, "
                         f"{true.shape}")  # fmt: skip
    pos = np.linalg.norm(predicted[..., :3] - true[..., :3], axis=-1)
    qa = geometry.quat_normalize(predicted[..., 3:7].astype(np.float32))
    qb = geometry.quat_normalize(true[..., 3:7].astype(np.float32))
    rot = np.asarray(geometry.quat_angle_between(qa, qb), np.float64)
    return pos, rot


def keypose_errors(predicted: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation error of hand poses, averaged over the arm axis.

    Args:
      predicted, true: (..., 2, D) poses ``[x, y, z, qx, qy, qz, qw, ...]``, D >= 7.
    Returns:
      (pos (...), rot (...)): mean over the 2 arms of :func:`keypose_arm_errors`.
    """
    pos, rot = keypose_arm_errors(predicted, true)
    return pos.mean(axis=-1), rot.mean(axis=-1)


def query_tracks(query_points: np.ndarray, object_pose: np.ndarray) -> np.ndarray:
    """Frame-0 query points carried with the object's pose.

    Args:
      query_points: (Nq, 3) world points on the object in frame 0.
      object_pose: (T, 7) [xyz, qxyzw] of the object; frame 0 is ``object_pose[0]``.
    Returns:
      (T, Nq, 3) world positions; row 0 equals ``query_points``.
    """
    pose = np.asarray(object_pose, np.float64)
    rot0 = np.asarray(geometry.quat_to_matrix(pose[0, 3:7].astype(np.float32)), np.float64)
    local = (np.asarray(query_points, np.float64) - pose[0, :3]) @ rot0  # R0^T (q - t0)
    return labels.carry_points(local, pose)


def true_keyframe_targets(
    joint_vel: np.ndarray,
    openness: np.ndarray,
    call_steps: np.ndarray,
    num_keyposes: int,
    rule: KeyframeRule = DEFAULT_RULE,
) -> tuple[np.ndarray, np.ndarray]:
    """The true next keyframes of every policy call of one scored segment.

    Args:
      joint_vel: (L, 2 * J) or (L, 2, J) joint velocities of the segment.
      openness: (L, 2) executed commanded openness.
      call_steps: (P,) env steps at which the policy was called.
      num_keyposes: K.
      rule: the keyframe rule.
    Returns:
      (targets (P, K) int64 steps in [1, L-1], scored (P,) bool); rows of
      unscored calls hold the last keyframe.
    """
    vel = _arm_velocities(joint_vel, rule.arm_joints)
    length = vel.shape[0]
    kf = labels.keyframe_indices(
        vel, openness, vel_threshold=rule.vel_threshold, cooldown=rule.cooldown,
        pad_to=rule.pad_to, padding=rule.padding,
    )  # fmt: skip
    calls = np.asarray(call_steps, np.int64)
    scored = calls < kf.max()
    nk = labels.next_keyframes(kf, length, num_keyposes)
    targets = nk[np.clip(calls, 0, length - 1)]
    targets = np.where(scored[:, None], targets, kf.max())
    return targets, scored


def _arm_velocities(joint_vel: np.ndarray, arm_joints: int) -> np.ndarray:
    """(T, 2J) or (T, 2, J) -> (T, 2, arm_joints), as ``data.arm_joint_velocities``."""
    v = np.asarray(joint_vel)
    if v.ndim == 2:
        v = v.reshape(v.shape[0], 2, -1)
    if v.ndim != 3 or v.shape[1] != 2 or v.shape[2] < arm_joints:
        raise ValueError(f"joint_vel must be (T, 2*J) or (T, 2, J) with J >= {arm_joints}, "
                         f"got {np.shape(joint_vel)}")  # fmt: skip
    return v[:, :, :arm_joints]


# ------------------------------------------------------------------- one episode
def episode_interface_errors(
    *,
    call_steps: np.ndarray,
    length: int,
    joint_vel: np.ndarray,
    openness: np.ndarray,
    proprio: np.ndarray,
    object_pose: np.ndarray,
    query_points: np.ndarray,
    keyposes: np.ndarray | None = None,
    pointflow: np.ndarray | None = None,
    rule: KeyframeRule = DEFAULT_RULE,
) -> dict[str, float]:
    """Interface errors of one episode (see the module docstring for the definitions).

    Args:
      call_steps: (P,) env step of each policy call.
      length: L, the scored segment (the first L logged steps).
      joint_vel: (T, 2*J); openness: (T, 2) commanded; proprio: (T, 2, 8) measured
        hand poses; object_pose: (T, 7) the tracked object (T >= L).
      query_points: (Nq, 3) the frame-0 query points the policy was given.
      keyposes: (P, 2, K, 8) predicted keyposes, or None (not predicted).
      pointflow: (P, K, Nq, 3) predicted pointflow, or None.
      rule: keyframe rule of the run's training labels.
    Returns:
      ``pointflow_error``, ``keypose_pos_error``, ``keypose_rot_error`` (floats, NaN
      when there is nothing to score) and ``scored_calls`` (int).
    """
    out = {name: math.nan for name in INTERFACE_METRICS}
    out["scored_calls"] = 0
    if (keyposes is None and pointflow is None) or length < 2:
        return out
    k = keyposes.shape[-2] if keyposes is not None else pointflow.shape[-3]
    targets, scored = true_keyframe_targets(
        joint_vel[:length], openness[:length], call_steps, k, rule
    )
    out["scored_calls"] = int(scored.sum())
    if not scored.any():
        return out
    if pointflow is not None:
        tracks = query_tracks(query_points, object_pose[:length])  # (L, Nq, 3)
        errors = pointflow_error(pointflow[scored], tracks[targets[scored]])
        out["pointflow_error"] = float(errors.mean())
    if keyposes is not None:
        first = targets[scored, 0]  # (S,)
        pos, rot = keypose_errors(keyposes[scored][:, :, 0], np.asarray(proprio)[first])
        out["keypose_pos_error"] = float(pos.mean())
        out["keypose_rot_error"] = float(rot.mean())
    return out


def interface_errors(
    *,
    call_steps: np.ndarray,
    lengths: np.ndarray,
    joint_vel: np.ndarray,
    openness: np.ndarray,
    proprio: np.ndarray,
    object_pose: np.ndarray,
    query_points: np.ndarray,
    keyposes: np.ndarray | None = None,
    pointflow: np.ndarray | None = None,
    rule: KeyframeRule = DEFAULT_RULE,
) -> dict[str, np.ndarray]:
    """:func:`episode_interface_errors` of a batch: every argument gains a leading E axis.

    Returns (E,) arrays ``pointflow_error``, ``keypose_pos_error``,
    ``keypose_rot_error`` (float64, NaN where undefined) and ``scored_calls`` (int64).
    """
    num = len(lengths)
    rows = [
        episode_interface_errors(
            call_steps=call_steps[e],
            length=int(lengths[e]),
            joint_vel=joint_vel[e],
            openness=openness[e],
            proprio=proprio[e],
            object_pose=object_pose[e],
            query_points=query_points[e],
            keyposes=None if keyposes is None else keyposes[e],
            pointflow=None if pointflow is None else pointflow[e],
            rule=rule,
        )  # fmt: skip
        for e in range(num)
    ]
    out = {name: np.array([r[name] for r in rows], np.float64) for name in INTERFACE_METRICS}
    out["scored_calls"] = np.array([r["scored_calls"] for r in rows], np.int64)
    return out


# ---------------------------------------------------------------------- summaries
def _finite_stat(x: np.ndarray, stat) -> float | None:
    """``stat`` (np.mean, np.median) of the finite entries of ``x``; None if there are none."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(stat(x)) if x.size else None


# Per-episode key of a task milestone (``milestone_<name>``, bool: reached at some step).
MILESTONE_PREFIX = "milestone_"


def summarize_episodes(episodes: dict[str, np.ndarray]) -> dict[str, Any]:
    """Summary of per-episode results (JSON-ready: floats, ints, None).

    Args:
      episodes: (E,) arrays ``success``, ``final_success`` (bool), ``steps_to_success``
        (int, -1 = never) and optionally the interface errors and the
        ``table_contacts`` / ``table_contact_steps`` counts.
    Returns:
      ``num_episodes``, ``successes``, ``success_rate``, ``success_ci95`` (Wilson),
      ``final_success_rate``, ``mean_steps_to_success`` / ``median_steps_to_success``
      (over successful episodes; None if none), the mean of each interface error over
      the episodes that have one (None if none) and its median as ``<name>_median``
      (an episode that knocks the object off the table scores errors of metres, and the
      mean follows such episodes; the median does not), ``table_contacts_per_episode``,
      ``table_contact_steps_per_episode`` and ``episodes_with_table_contact`` (fraction),
      and ``milestone_rates`` {name: fraction of episodes} from the (E,) bool arrays
      ``milestone_<name>`` of a task with milestones.
    """
    success = np.asarray(episodes["success"], bool)
    n, k = int(success.size), int(success.sum())
    lo, hi = wilson_interval(k, n)
    steps = np.asarray(episodes["steps_to_success"])[success]
    out: dict[str, Any] = {
        "num_episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "success_ci95": [lo, hi],
        "final_success_rate": float(np.mean(episodes["final_success"])) if n else 0.0,
        "mean_steps_to_success": float(steps.mean()) if steps.size else None,
        "median_steps_to_success": float(np.median(steps)) if steps.size else None,
    }
    for name in INTERFACE_METRICS:
        if name in episodes:
            out[name] = _finite_stat(episodes[name], np.mean)
            out[f"{name}_median"] = _finite_stat(episodes[name], np.median)
    if "table_contacts" in episodes:
        contacts = np.asarray(episodes["table_contacts"], np.float64)
        out["table_contacts_per_episode"] = float(contacts.mean()) if n else 0.0
        out["table_contact_steps_per_episode"] = float(
            np.mean(episodes["table_contact_steps"]) if n else 0.0
        )
        out["episodes_with_table_contact"] = float(np.mean(contacts > 0)) if n else 0.0
    milestones = [name for name in episodes if name.startswith(MILESTONE_PREFIX)]
    if milestones:
        out["milestone_rates"] = {
            name[len(MILESTONE_PREFIX) :]: float(np.mean(episodes[name])) if n else 0.0
            for name in milestones
        }
    return out
