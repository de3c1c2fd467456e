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

from envs_mjx import quaternions, scene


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


def holds(info: dict, touch: dict, arm: int, obj) -> jax.Array:
    """() bool: hand ``arm`` holds object ``obj`` (a grasp weld, or a pinch this step)."""
    return info["grasp"][arm, obj] | touch["pinch"][arm, obj]


def rotate_xy(xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotates (..., 2) vectors by ``yaw`` about z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def down_quat(yaw: jax.Array) -> jax.Array:
    """(4,) xyzw grasp-point orientation pointing down, turned by ``yaw`` about world z.

    At yaw 0 the fingers slide along world y (the arms' home orientation); the hand's x axis
    (the narrow side of the palm) points along world (cos yaw, sin yaw).
    """
    z_turn = quaternions.yaw_quat_xyzw(yaw)
    return quaternions.quat_mul_xyzw(z_turn, jnp.asarray(scene.DOWN_QUAT, jnp.float32))


def arm_pose(pos: jax.Array, quat: jax.Array, openness) -> jax.Array:
    """(8,) [xyz, quat xyzw, open] from parts."""
    return jnp.concatenate(
        [jnp.asarray(pos, jnp.float32), quat, jnp.reshape(jnp.asarray(openness, jnp.float32), (1,))]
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
    quat = quaternions.nlerp_xyzw(start[None, :, 3:7], end[None, :, 3:7], s)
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


def place_on_table(
    k_xy: jax.Array,
    k_yaw: jax.Array,
    origin: jax.Array,
    yaw: jax.Array,
    nominal_xy,
    xy_range,
    yaw_range: float,
    half_height: float,
) -> jax.Array:
    """(7,) free-joint qpos [xyz, wxyz] of an object resting on the table at a random spot.

    The object's xy is ``nominal_xy`` (2,) plus a uniform offset in +-``xy_range`` (2,), both
    in the layout frame ``(origin (2,), yaw ())`` of `layout_frame`; its yaw is the layout's
    plus a uniform draw in +-``yaw_range``; its frame sits ``half_height`` above the table top
    (a cube resting on a face). ``k_xy`` draws the offset, ``k_yaw`` the yaw.
    """
    rx, ry = xy_range
    local = jnp.asarray(nominal_xy) + jax.random.uniform(
        k_xy, (2,), minval=jnp.array([-rx, -ry]), maxval=jnp.array([rx, ry])
    )
    object_yaw = yaw + jax.random.uniform(k_yaw, (), minval=-yaw_range, maxval=yaw_range)
    xy = origin + rotate_xy(local, yaw)
    pos = jnp.concatenate([xy, jnp.array([scene.TABLE_TOP_Z + half_height])])
    return free_joint_qpos(pos, quaternions.yaw_quat_wxyz(object_yaw))
