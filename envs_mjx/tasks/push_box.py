"""push_box: push a large box with both hands into a target area.

Scene: one box resting on the table and a thin red target plate (visual only: it neither
collides nor counts as an object) ``push_distance`` ahead of the box along the randomly yawed
workspace x axis. Success: the box's whole footprint (its four bottom corners) lies inside the
target rectangle. Grasp welds stay in the default "pinch" mode, so closed hands pushing with the
outside of their fingers never attach to the box.

Expert: both hands close, come down behind the box with the palms' narrow side facing it, at
a quarter of the box width either side of its centre line, push it straight along the push
direction until its centre reaches the target centre, then back off.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import mujoco

from envs_mjx import base, quaternions, robot, scene
from envs_mjx.tasks import common

NAME = "push_box"
INSTRUCTIONS = (
    "push the box to the red target",
    "push the box into the red area with both arms",
    "slide the large box onto the red square",
    "move the box to the target by pushing it",
)
BOX = "box"
TARGET = "target_area"


def default_config() -> ml_collections.ConfigDict:
    c = base.common_config()
    c.max_episode_steps = 80
    c.box_half = (0.07, 0.10, 0.05)  # (depth along the push, width, height) half sizes (m)
    c.box_mass = 0.6
    c.box_friction = 0.5
    c.target_half = (0.13, 0.15)  # target rectangle half sizes (m)
    c.push_distance = (0.15, 0.25)  # uniform range of the box-to-target distance (m)
    c.box_xy_range = (0.04, 0.06)  # half ranges of the box start around its nominal spot
    c.box_yaw_range = 0.08  # extra box yaw relative to the push direction (rad)
    # Expert settings (m).
    c.expert_gap = 0.04  # palm-to-box clearance before the push
    c.expert_height = 0.03  # grasp-point height above the table while pushing
    return c


def add_objects(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> list[str]:
    hx, hy, hz = config.box_half
    body = spec.worldbody.add_body(name=BOX, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z + hz])
    body.add_freejoint(name=f"{BOX}_joint")
    body.add_geom(
        name=f"{BOX}_geom",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, hz],
        mass=config.box_mass,
        rgba=[0.2, 0.45, 0.85, 1.0],
        contype=robot.BITS.obj,
        conaffinity=robot.BITS.object_affinity,
        friction=[config.box_friction, 0.005, 0.0001],
    )
    # The target is a mocap body so each env can place it without recompiling; its plate
    # is a visual geom (no collisions) a hair above the table so the cameras see it.
    target = spec.worldbody.add_body(name=TARGET, mocap=True, pos=[*scene.WORKSPACE_CENTER, 0])
    tx, ty = config.target_half
    target.add_geom(
        name=f"{TARGET}_geom",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[0, 0, scene.TABLE_TOP_Z + 0.001],
        size=[tx, ty, 0.001],
        rgba=[0.9, 0.1, 0.1, 1.0],
        contype=0,
        conaffinity=0,
    )
    return [BOX]


def init(key: jax.Array, config: ml_collections.ConfigDict):
    k_frame, k_box, k_yaw, k_dist = jax.random.split(key, 4)
    origin, yaw = common.layout_frame(k_frame, config)
    rx, ry = config.box_xy_range
    local = jnp.array([-0.08, 0.0]) + jax.random.uniform(
        k_box, (2,), minval=jnp.array([-rx, -ry]), maxval=jnp.array([rx, ry])
    )
    lo, hi = config.push_distance
    distance = jax.random.uniform(k_dist, (), minval=lo, maxval=hi)
    box_yaw = yaw + jax.random.uniform(
        k_yaw, (), minval=-config.box_yaw_range, maxval=config.box_yaw_range
    )
    box_xy = origin + common.rotate_xy(local, yaw)
    target_xy = origin + common.rotate_xy(local + jnp.array([distance, 0.0]), yaw)
    pos = jnp.concatenate([box_xy, jnp.array([scene.TABLE_TOP_Z + config.box_half[2]])])
    qpos = common.free_joint_qpos(pos, quaternions.yaw_quat_wxyz(box_yaw))
    extra = {
        "target_pos": jnp.concatenate([target_xy, jnp.array([scene.TABLE_TOP_Z])]),
        "target_yaw": yaw,
    }
    return qpos[None], extra


def mocap(config, info) -> tuple[jax.Array, jax.Array]:
    """Pose of the target plate's mocap body: (1, 3) position and (1, 4) wxyz quaternion."""
    del config
    pos = info["target_pos"] * jnp.array([1.0, 1.0, 0.0])  # the plate geom carries the height
    return pos[None], quaternions.yaw_quat_wxyz(info["target_yaw"])[None]


def footprint_inside(box_pose, half, target_xy, target_yaw, target_half) -> jax.Array:
    """True when the four bottom corners of the box lie inside the target rectangle.

    Args:
      box_pose: (7,) [xyz, quat xyzw]; half: (3,) box half sizes.
      target_xy: (2,); target_yaw: (); target_half: (2,).
    """
    q = box_pose[3:7]
    x, y, z, w = q[0], q[1], q[2], q[3]
    rot = jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    signs = jnp.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], jnp.float32)
    hx, hy, hz = half
    local = jnp.concatenate([signs * jnp.array([hx, hy]), jnp.full((4, 1), -hz)], axis=-1)
    corners = box_pose[:3] + local @ rot.T  # (4, 3)
    rel = common.rotate_xy(corners[:, :2] - target_xy, -target_yaw)
    return jnp.all(jnp.abs(rel) <= jnp.asarray(target_half))


def success(config, si, data, info, touch) -> jax.Array:
    del si, data, touch
    return footprint_inside(
        info["object_pose"][0],
        jnp.asarray(config.box_half),
        info["target_pos"][:2],
        info["target_yaw"],
        config.target_half,
    )


def expert(config, si, state) -> jax.Array:
    info = state.info
    box = info["object_pose"][0, :3]
    yaw = info["target_yaw"]
    push_dir = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    lateral = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)])
    hx, hy, _ = config.box_half
    # Distance still to go for the box centre, measured along the push direction.
    to_go = jnp.dot(info["target_pos"][:2] - box[:2], push_dir)
    # The palm's face is PALM_HALF[0] in front of the grasp point.
    contact_back = jnp.dot(box[:2], push_dir) - hx - robot.PALM_HALF[0]
    z_push = scene.TABLE_TOP_Z + config.expert_height
    quat = common.down_quat(yaw)
    box_lat = jnp.dot(box[:2], lateral)

    def both(along, z, openness):
        poses = []
        for side in (1.0, -1.0):  # left hand on the +lateral side
            xy = along * push_dir + (box_lat + side * 0.5 * hy) * lateral
            poses.append(common.arm_pose(jnp.concatenate([xy, z[None]]), quat, openness))
        return jnp.stack(poses)

    start_along = contact_back - config.expert_gap
    end_along = contact_back + to_go
    z = jnp.asarray(z_push, jnp.float32)
    above = both(start_along, z + 0.15, 0.0)
    behind = both(start_along, z, 0.0)
    pushed = both(end_along, z, 0.0)
    back = both(end_along - 0.06, z + 0.1, 0.0)
    return common.waypoint_plan(
        [state.obs["proprio"], above, behind, pushed, pushed, back],
        steps=[20, 10, 30, 3, 10],
        arcs=[0.0, 0.0, 0.0, 0.0, 0.03],
    )


TASK = base.TaskDef(
    name=NAME,
    instructions=INSTRUCTIONS,
    default_config=default_config,
    add_objects=add_objects,
    init=init,
    success=success,
    expert=expert,
    tracked_object=0,
    size_keys=("box_half",),
    mocap=mocap,
)
