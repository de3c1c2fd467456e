"""Helpers shared by the task files: layout randomisation, poses and expert trajectories.

Expert plans are built from per-arm keyposes ``(W, 2, 8)`` joined by segments of static
length. Within a segment the position follows a quadratic Bezier curve (a straight line unless
the segment is given an arc height, which bows it upwards), timed by the smoothstep
``3 t^2 - 2 t^3`` so hands start and stop at rest; orientation is interpolated by normalised
lerp and openness linearly on the same timing.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import ml_collections
import mujoco

from envs_mjx import scene


def layout_frame(key: jax.Array, config: ml_collections.ConfigDict) -> tuple[jax.Array, jax.Array]:
    """Random workspace frame: origin (2,) near ``scene.WORKSPACE_CENTER`` and yaw ().

    The yaw is uniform in +-config.workspace_yaw and the offset uniform in
    +-config.workspace_offset per axis.
    """
    k_off, k_yaw = jax.random.split(key)
    offset = jax.random.uniform(
        k_off, (2,), minval=-config.workspace_offset, maxval=config.workspace_offset
    )
    yaw = jax.random.uniform(k_yaw, (), minval=-config.workspace_yaw, maxval=config.workspace_yaw)
    return jnp.asarray(scene.WORKSPACE_CENTER) + offset, yaw


def rotate_xy(xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotates (..., 2) vectors by ``yaw`` about z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def yaw_quat_wxyz(yaw: jax.Array) -> jax.Array:
    """(4,) wxyz rotation about world z (MuJoCo qpos convention)."""
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def quat_xyzw_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of xyzw quaternions (..., 4)."""
    ax, ay, az, aw = jnp.moveaxis(a, -1, 0)
    bx, by, bz, bw = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def down_quat(yaw: jax.Array) -> jax.Array:
    """(4,) xyzw grasp-point orientation pointing down, turned by ``yaw`` about world z.

    At yaw 0 the fingers slide along world y (the arms' home orientation); the hand's x axis
    (the narrow side of the palm) points along world (cos yaw, sin yaw).
    """
    z_turn = jnp.stack([0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2), jnp.cos(yaw / 2)])
    return quat_xyzw_mul(z_turn, jnp.asarray(scene.DOWN_QUAT, jnp.float32))


def arm_pose(pos: jax.Array, quat: jax.Array, openness) -> jax.Array:
    """(8,) [xyz, quat xyzw, open] from parts."""
    return jnp.concatenate(
        [jnp.asarray(pos, jnp.float32), quat, jnp.reshape(jnp.asarray(openness, jnp.float32), (1,))]
    )


def quat_xyzw_to_matrix(quat_xyzw: jax.Array) -> jax.Array:
    """(3, 3) rotation matrix of a unit xyzw quaternion (4,)."""
    x, y, z, w = quat_xyzw
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def add_box(body, name, pos, half, rgba, contype, conaffinity, **kw) -> None:
    """Adds a box geom (half sizes ``half``) to an ``MjSpec`` body; ``kw`` go to ``add_geom``."""
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=list(pos),
        size=list(half),
        rgba=list(rgba),
        contype=contype,
        conaffinity=conaffinity,
        **kw,
    )


def smoothstep(t: jax.Array) -> jax.Array:
    """3 t^2 - 2 t^3: zero velocity at both ends."""
    return t * t * (3.0 - 2.0 * t)


def _nlerp_xyzw(q0: jax.Array, q1: jax.Array, t: jax.Array) -> jax.Array:
    q1 = jnp.where(jnp.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    q = (1.0 - t) * q0 + t * q1
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def segment(start: jax.Array, end: jax.Array, steps: int, arc_height: float = 0.0) -> jax.Array:
    """Interpolated actions from ``start`` (exclusive) to ``end`` (inclusive).

    Args:
      start, end: (2, 8) keyposes.
      steps: static number of control steps.
      arc_height: lift of the Bezier control point above the chord midpoint (m); 0 = straight.

    Returns:
      (steps, 2, 8).
    """
    t = (jnp.arange(1, steps + 1, dtype=jnp.float32) / steps)[:, None, None]  # (S, 1, 1)
    s = smoothstep(t)
    p0, p1 = start[None, :, :3], end[None, :, :3]
    ctrl = 0.5 * (p0 + p1) + jnp.array([0.0, 0.0, arc_height])
    pos = (1 - s) ** 2 * p0 + 2 * (1 - s) * s * ctrl + s**2 * p1
    quat = _nlerp_xyzw(start[None, :, 3:7], end[None, :, 3:7], s)
    grip = start[None, :, 7:8] + s * (end[None, :, 7:8] - start[None, :, 7:8])
    return jnp.concatenate([pos, quat, grip], axis=-1)


def waypoint_plan(
    waypoints: Sequence[jax.Array], steps: Sequence[int], arcs: Sequence[float] | None = None
) -> jax.Array:
    """Joins keyposes into one action trajectory.

    Args:
      waypoints: W keyposes, each (2, 8); the first is the current pose (not emitted).
      steps: W - 1 static segment lengths.
      arcs: W - 1 arc heights (see `segment`), default straight.

    Returns:
      (sum(steps), 2, 8).
    """
    if len(steps) != len(waypoints) - 1:
        raise ValueError(f"need {len(waypoints) - 1} segment lengths, got {len(steps)}")
    arcs = [0.0] * len(steps) if arcs is None else list(arcs)
    if len(arcs) != len(steps):
        raise ValueError(f"need {len(steps)} arc heights, got {len(arcs)}")
    parts = [
        segment(waypoints[k], waypoints[k + 1], int(steps[k]), arcs[k]) for k in range(len(steps))
    ]
    return jnp.concatenate(parts, axis=0)


def free_joint_qpos(pos: jax.Array, quat_wxyz: jax.Array) -> jax.Array:
    """(7,) free-joint qpos [xyz, wxyz]."""
    return jnp.concatenate([pos, quat_wxyz]).astype(jnp.float32)
