"""Training labels from demonstrations: keyframes, action/keypose targets, pointflow.

Host-side numpy (labels are computed once per dataset and cached), one episode
at a time. Conventions: poses are ``[x, y, z, qx, qy, qz, qw, open]`` per arm,
``T`` is the episode length.

Keyframes (the PerAct2 / 3D Diffuser Actor rule, REFERENCE.md section 3):
an arm is *stopped* at step i when all its joint velocities are within
``vel_threshold`` of zero, its gripper state is unchanged over i-2 .. i+1, i is
not the second-to-last step, and the stop cooldown has expired. Step i (i > 0)
is a keyframe when either gripper's open/closed state changes, both arms are
stopped, or i is the last step. After a stop the cooldown restarts
(``cooldown`` steps; 10 in PPI, 4 in the peers). If the last two keyframes are
adjacent the earlier is dropped. PPI pads each episode to ``pad_to`` keyframes
by adding extra frames (``padding``):

- ``"linspace"`` (the authors' rule): the extra frames are
  ``rest[linspace(0, len(rest) - 1, pad_to - Kf)]`` (indices truncated to int)
  over ``rest``, every step that is not a keyframe, step 0 and T-2 included.
  So step 0 is always one of them when any frame is added; it is never a
  "next" keyframe of any step, so in effect one fewer frame is added.
- ``"bisect"``: repeatedly split the largest gap between consecutive
  keyframes (step 0 counts as the start) at its midpoint; every added frame
  lies in [1, T-1].
"""

from __future__ import annotations

import numpy as np

from ppi_jax import observation


def gripper_closed(open_: np.ndarray) -> np.ndarray:
    """Binary gripper state from openness in [0, 1]: (...,) -> (...,) bool."""
    return np.asarray(open_) < 0.5


def keyframe_indices(
    joint_vel: np.ndarray,
    openness: np.ndarray,
    *,
    vel_threshold: float = 0.1,
    cooldown: int = 10,
    pad_to: int = 10,
    padding: str = "linspace",
) -> np.ndarray:
    """Keyframe steps of one bimanual episode.

    Args:
      joint_vel: (T, 2, J) per-arm joint velocities (J arm joints; finger
        joints excluded).
      openness: (T, 2) commanded gripper openness per arm.
      vel_threshold: a joint counts as still when |velocity| <= this.
      cooldown: steps after a detected stop before the next stop can count.
      pad_to: pad to at least this many keyframes (0 disables padding).
      padding: ``"linspace"`` or ``"bisect"`` (module docstring).
    Returns:
      (Kf,) int64 sorted unique keyframe steps, in [1, T-1] except the step 0 that
      ``"linspace"`` padding adds.
    """
    joint_vel = np.asarray(joint_vel)
    closed = gripper_closed(openness)
    if joint_vel.ndim != 3 or joint_vel.shape[1] != 2:
        raise ValueError(f"joint_vel must be (T, 2, J), got {joint_vel.shape}")
    if closed.shape != joint_vel.shape[:2]:
        raise ValueError(f"openness must be (T, 2) = {joint_vel.shape[:2]}, got {closed.shape}")
    n = joint_vel.shape[0]
    if n < 2:
        raise ValueError(f"an episode needs at least 2 steps, got {n}")
    still = np.all(np.abs(joint_vel) <= vel_threshold, axis=-1)  # (T, 2)
    keyframes = []
    buffer = 0
    for i in range(n):
        lo, hi = max(i - 2, 0), min(i + 1, n - 1)
        unchanged = np.all(closed[lo : hi + 1] == closed[i], axis=0)  # (2,)
        both_stopped = bool(buffer <= 0 and i != n - 2 and np.all(still[i]) and np.all(unchanged))
        buffer = cooldown if both_stopped else buffer - 1
        changed = i > 0 and bool(np.any(closed[i] != closed[i - 1]))
        if i > 0 and (changed or both_stopped or i == n - 1):
            keyframes.append(i)
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return pad_keyframes(np.asarray(keyframes, np.int64), n, pad_to, padding)


PADDINGS = ("linspace", "bisect")


def pad_keyframes(
    keyframes: np.ndarray, num_steps: int, pad_to: int, padding: str = "linspace"
) -> np.ndarray:
    """Adds frames until ``pad_to`` are present (module docstring: ``padding``).

    keyframes: (Kf,) sorted steps in [1, num_steps-1]. ``"linspace"`` can repeat a
    step when fewer non-keyframe steps than missing frames exist (the result is
    unique, so shorter); ``"bisect"`` cannot split gaps of one step. Either way
    episodes shorter than ``pad_to`` steps get fewer frames.
    Returns (Kf',) int64 sorted unique steps.
    """
    if padding not in PADDINGS:
        raise ValueError(f"keyframe padding={padding!r}; valid: {PADDINGS}")
    if padding == "linspace":
        kf = np.asarray(keyframes, np.int64)
        if pad_to <= kf.size:
            return np.unique(kf)
        rest = np.setdiff1d(np.arange(num_steps), kf)
        if rest.size == 0:
            return np.unique(kf)
        picks = np.linspace(0, rest.size - 1, num=pad_to - kf.size).astype(np.int64)
        return np.unique(np.concatenate([kf, rest[picks]]))
    kf = sorted(int(k) for k in keyframes)
    while len(kf) < pad_to:
        edges = [0] + kf
        gaps = [(edges[j + 1] - edges[j], j) for j in range(len(kf))]
        size, j = max(gaps, key=lambda g: (g[0], -g[1]))
        if size < 2:
            break
        kf.insert(j, edges[j] + size // 2)
    return np.asarray(kf, np.int64)


def next_keyframes(keyframes: np.ndarray, num_steps: int, k: int = 4) -> np.ndarray:
    """For every step t, the first ``k`` keyframes strictly after t.

    Padded by repeating the last one; where none remain, t itself.
    Returns (T, k) int64.
    """
    kf = np.asarray(keyframes, np.int64)
    out = np.empty((num_steps, k), np.int64)
    for t in range(num_steps):
        after = kf[kf > t][:k]
        if after.size == 0:
            after = np.array([t])
        out[t] = np.concatenate([after, np.repeat(after[-1:], k - after.size)])
    return out


def action_chunks(proprio: np.ndarray, action: np.ndarray, horizon: int = 50) -> np.ndarray:
    """Continuous targets: for every t, [current pose, action_t, action_t+1, ...].

    Index 0 is the current pose (``proprio[t]``); index j >= 1 is the command
    executed j-1 steps after t, so execution starts at index 1. Past the
    episode end the last command repeats.

    Args:
      proprio: (T, 2, 8) measured hand poses; action: (T, 2, 8) commands.
    Returns:
      (T, 2, horizon, 8).
    """
    proprio, action = np.asarray(proprio), np.asarray(action)
    n = action.shape[0]
    idx = np.arange(n)[:, None] + np.arange(horizon - 1)[None, :]  # (T, H-1)
    future = action[np.minimum(idx, n - 1)]  # (T, H-1, 2, 8)
    chunk = np.concatenate([proprio[:, None], future], axis=1)  # (T, H, 2, 8)
    return np.ascontiguousarray(np.swapaxes(chunk, 1, 2))


def keypose_targets(action: np.ndarray, next_kf: np.ndarray) -> np.ndarray:
    """Keypose targets: the commands at the next keyframes.

    action: (T, 2, 8); next_kf: (T, K). Returns (T, 2, K, 8).
    """
    return np.ascontiguousarray(np.swapaxes(np.asarray(action)[next_kf], 1, 2))


# --------------------------------------------------------------------- pointflow
def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """q: (..., 4) xyzw (normalised here) -> (..., 3, 3)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def object_points_in_object_frame(
    points0: np.ndarray,
    segment0: np.ndarray,
    object_pose0: np.ndarray,
    segment_id: int,
    num_query: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """The tracked object's frame-0 points, expressed in its own frame.

    Args:
      points0: (N, 3) world points at frame 0; segment0: (N,) entity ids.
      object_pose0: (7,) [xyz, qxyzw] object pose at frame 0.
      segment_id: entity id of the tracked object.
      num_query: how many points to keep (``observation.sample_queries_host``: drawn
        with replacement when fewer are visible).
      rng: the dataset-seeded generator choosing the points.
    Returns:
      (num_query, 3) points in the object frame.
    """
    mask = np.asarray(segment0) == segment_id
    if not mask.any():
        raise ValueError(
            f"no point of segment {segment_id} at frame 0: the tracked object is not visible"
        )
    chosen = observation.sample_queries_host(rng, mask, num_query)
    return world_to_object(points0[chosen], object_pose0)


def world_to_object(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) world points -> (..., 3) in the frame of ``pose`` (7,) [xyz, qxyzw], float64."""
    pose = np.asarray(pose, np.float64)
    return (np.asarray(points, np.float64) - pose[:3]) @ _quat_to_matrix(pose[3:7])


def carry_points(local: np.ndarray, object_pose: np.ndarray) -> np.ndarray:
    """Object-frame points to world at every frame.

    local: (Nq, 3); object_pose: (T, 7). Returns (T, Nq, 3).
    """
    r = _quat_to_matrix(np.asarray(object_pose[:, 3:7], np.float64))  # (T, 3, 3)
    return np.einsum("tij,nj->tni", r, local) + object_pose[:, None, :3]


def pointflow_targets(tracks: np.ndarray, next_kf: np.ndarray) -> np.ndarray:
    """tracks: (T, Nq, 3) world query points per frame; next_kf: (T, K) -> (T, K, Nq, 3)."""
    return np.asarray(tracks)[next_kf]


# ------------------------------------------------------------------ object following
def follow_weights(
    proprio: np.ndarray, action: np.ndarray, reach: np.ndarray, next_kf: np.ndarray, horizon: int
) -> dict[str, np.ndarray]:
    """How much of a move of the objects each hand pose of one episode would follow.

    The demonstrations' experts move each hand in a straight line from its start pose
    to a first stop placed relative to the objects (``reach``), then only between such
    stops. Had the objects been ``d`` further, the same expert from the same start would
    have moved every pose by ``w * d``: ``w`` is the fraction of the way from the start
    to the first stop (the projection on that line, clipped to [0, 1]) up to it, 1 from
    it on, and 0 throughout for an arm that never closes its gripper (it reaches for no
    object). ``augment.shift_objects`` applies these weights.

    Args:
      proprio: (T, 2, 8) measured poses; action: (T, 2, 8) commands.
      reach: (2,) per arm the step of its first stop (its first keyframe before
        padding), or -1 for an arm that reaches for no object.
      next_kf: (T, K) the keyframes of the keyposes (``next_keyframes``).
      horizon: H of the action chunks (``action_chunks``).
    Returns:
      ``proprio (T, 2)``, ``actions (T, 2, H)`` (index 0 the current pose, j >= 1 the
      command j-1 steps on, as ``action_chunks``) and ``keyposes (T, 2, K)`` float32.
    """
    proprio, action = np.asarray(proprio, np.float64), np.asarray(action, np.float64)
    n = action.shape[0]
    reach = np.asarray(reach, np.int64)
    start = proprio[0, :, :3]  # (2, 3)
    # Where the hand stood at its first stop (the command there already leaves it).
    stop = proprio[np.clip(reach, 0, n - 1), np.arange(2), :3]  # (2, 3)
    line = stop - start
    length2 = np.sum(line**2, axis=-1)  # (2,)

    def fraction(pos: np.ndarray, step: np.ndarray) -> np.ndarray:
        """(T, 2, 3) positions at (T,) steps -> (T, 2) weights."""
        along = np.einsum("tad,ad->ta", pos - start, line) / np.maximum(length2, 1e-12)
        w = np.where(length2 > 1e-6, np.clip(along, 0.0, 1.0), 1.0)
        w = np.where(step[:, None] >= reach[None, :], 1.0, w)
        return np.where(reach[None, :] >= 0, w, 0.0)

    steps = np.arange(n)
    w_cmd = fraction(action[..., :3], steps)  # (T, 2)
    # The pose measured at t is where the commands up to t - 1 took the hand.
    w_prop = fraction(proprio[..., :3], steps - 1)
    idx = np.minimum(steps[:, None] + np.arange(horizon - 1)[None, :], n - 1)  # (T, H-1)
    chunk = np.concatenate([w_prop[:, None], w_cmd[idx]], axis=1)  # (T, H, 2)
    return {
        "proprio": w_prop.astype(np.float32),
        "actions": np.ascontiguousarray(np.swapaxes(chunk, 1, 2)).astype(np.float32),
        "keyposes": np.ascontiguousarray(np.swapaxes(w_cmd[next_kf], 1, 2)).astype(np.float32),
    }


def first_stops(keyframes: np.ndarray, openness: np.ndarray) -> np.ndarray:
    """(2,) per arm the first of an episode's unpadded ``keyframes`` (both arms share
    them), or -1 for an arm whose commanded ``openness`` (T, 2) never closes."""
    closes = np.any(gripper_closed(openness), axis=0)  # (2,)
    first = int(np.asarray(keyframes)[0]) if len(keyframes) else -1
    return np.where(closes, first, -1).astype(np.int64)
