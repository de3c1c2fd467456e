"""handover_item_easy: the right arm picks a small cube and hands it over to the left arm.

Scene: one cube (edge ``2 * cube_half``) resting on the table on the right arm's side of the
randomly offset and yawed workspace, at a random spot (``cube_xy_range`` around
``cube_local``) and a random yaw (``cube_yaw_range`` around the workspace yaw). The roles are
fixed, as in RLBench2's easy variant: the right arm (arm 1) gives, the left arm (arm 0)
receives; every instruction says so. Grasps use the default "pinch" mode.

Success (all at once): the receiving (left) gripper holds the cube (a grasp weld, or the cube
pinched between its fingers), the giving (right) gripper does not (no weld, no pinch, no touch
at all), and the cube's lowest point is at least ``lift_height`` above the table top.

Expert: the right hand comes down over the cube with its fingers across a pair of faces (the
pair closest to the world x axis), closes a little above the cube's centre, lifts it to a
meeting point between the arms (``meet_height`` above the table) while turning its fingers to
the workspace x axis. The left hand waits beside the meeting point, pointing sideways (along
-y of the workspace) with its fingers also along x, so it approaches from the side under the
right hand's fingers and closes on the lower part of the same two faces (the hands never
overlap). Then the right hand opens and retreats upwards and back; the left hand lifts a
little and holds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np

from envs_mjx import base, quaternions, robot, scene
from envs_mjx.tasks import common

NAME = "handover_item_easy"
INSTRUCTIONS = (
    "hand the cube over from the right gripper to the left gripper",
    "pick up the cube with the right arm and pass it to the left arm",
    "give the red cube to the left hand",
    "right arm: grasp the cube and hand it to the left arm",
)
CUBE = "cube"
GIVER = 1  # right arm
RECEIVER = 0  # left arm


def default_config() -> ml_collections.ConfigDict:
    c = base.common_config()
    c.max_episode_steps = 100
    c.cube_half = 0.025
    c.cube_mass = 0.1
    c.cube_local = (0.0, -0.13)  # nominal cube xy in the workspace frame (right-arm side)
    c.cube_xy_range = (0.05, 0.05)  # half ranges of the uniform placement (m)
    c.cube_yaw_range = float(np.pi / 4)  # cube yaw relative to the workspace (rad, uniform +-)
    c.lift_height = 0.05  # success: cube bottom this far above the table top
    # Expert settings (m).
    c.meet_height = 0.25  # cube centre above the table at the hand-over
    c.expert_giver_dz = 0.012  # giver's grasp point above the cube centre
    c.expert_receiver_dz = -0.013  # receiver's grasp point relative to the cube centre
    c.expert_approach = 0.12  # receiver's side distance before it moves in
    return c


def add_objects(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> list[str]:
    h = config.cube_half
    body = spec.worldbody.add_body(name=CUBE, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z + h])
    body.add_freejoint(name=f"{CUBE}_joint")
    common.add_box(
        body, f"{CUBE}_geom", (0.0, 0.0, 0.0), (h, h, h), (0.85, 0.12, 0.1, 1.0),
        robot.BITS.obj, robot.BITS.object_affinity,
        mass=config.cube_mass, friction=[1.0, 0.005, 0.0001],
    )  # fmt: skip
    return [CUBE]


def init(key: jax.Array, config: ml_collections.ConfigDict):
    k_frame, k_xy, k_yaw = jax.random.split(key, 3)
    origin, yaw = common.layout_frame(k_frame, config)
    qpos = common.place_on_table(
        k_xy, k_yaw, origin, yaw, config.cube_local, config.cube_xy_range,
        config.cube_yaw_range, config.cube_half,
    )  # fmt: skip
    # The workspace frame is kept for the expert (the meeting point lives in it).
    return qpos[None], {"workspace_origin": origin, "workspace_yaw": yaw}


def holds(touch: dict, info: dict, arm: int) -> jax.Array:
    """() bool: gripper ``arm`` holds the cube (grasp weld or pinch)."""
    return common.holds(info, touch, arm, 0)


def success(config, si, data, info, touch) -> jax.Array:
    del si, data
    bottom = info["object_pose"][0, 2] - config.cube_half
    lifted = bottom - scene.TABLE_TOP_Z >= config.lift_height
    giver_free = ~holds(touch, info, GIVER) & ~touch["hand"][GIVER, 0]
    return holds(touch, info, RECEIVER) & giver_free & lifted


MILESTONE_NAMES = ("giver_grasps", "lifted", "receiver_grasps")


def milestones(config, si, data, info, touch) -> jax.Array:
    """(3,) bool milestones (MILESTONE_NAMES): the giver holds the cube; the cube's lowest point
    is ``lift_height`` above the table; the receiver holds it (the success adds: alone)."""
    del si, data
    bottom = info["object_pose"][0, 2] - config.cube_half
    lifted = bottom - scene.TABLE_TOP_Z >= config.lift_height
    return jnp.stack([holds(touch, info, GIVER), lifted, holds(touch, info, RECEIVER)])


def wrap_quarter(angle: jax.Array) -> jax.Array:
    """Angle folded into [-pi/4, pi/4) (a cube looks the same every quarter turn)."""
    return jnp.mod(angle + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def side_quat(yaw: jax.Array, sign: float) -> jax.Array:
    """(4,) xyzw grasp-point orientation pointing horizontally along ``sign`` * workspace -y.

    The fingers slide along the workspace x axis, the palm's narrow side faces world down for
    sign = +1 (the left hand reaching towards -y) and world up for sign = -1.
    """
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    ex = jnp.stack([c, s, 0.0 * c])
    ey = jnp.stack([-s, c, 0.0 * c])
    hand_z = -sign * ey
    hand_y = ex
    hand_x = jnp.cross(hand_y, hand_z)
    mat = jnp.stack([hand_x, hand_y, hand_z], axis=-1)
    return quaternions.wxyz_to_xyzw(quaternions.mat_to_quat_wxyz(mat))


def expert(config, si, state) -> jax.Array:
    del si
    info = state.info
    cube = info["object_pose"][0]
    ws_yaw = info["workspace_yaw"]
    table = scene.TABLE_TOP_Z
    # Giver: fingers across the face pair closest to the workspace x axis (hand x along +y).
    meet_yaw = ws_yaw + jnp.pi / 2
    grasp_yaw = meet_yaw + wrap_quarter(quaternions.yaw_of_xyzw(cube[3:7]) - meet_yaw)
    meet = jnp.concatenate([info["workspace_origin"], jnp.array([table + config.meet_height])])
    lateral = jnp.stack([-jnp.sin(ws_yaw), jnp.cos(ws_yaw), 0.0])  # workspace +y

    def giver(pos, yaw, openness):
        return common.arm_pose(pos, common.down_quat(yaw), openness)

    up = jnp.array([0.0, 0.0, 1.0])
    g_over = giver(cube[:3] + (config.expert_giver_dz + 0.12) * up, grasp_yaw, 1.0)
    g_at = giver(cube[:3] + config.expert_giver_dz * up, grasp_yaw, 1.0)
    g_closed = giver(cube[:3] + config.expert_giver_dz * up, grasp_yaw, 0.0)
    g_meet = giver(meet + config.expert_giver_dz * up, meet_yaw, 0.0)
    g_open = giver(meet + config.expert_giver_dz * up, meet_yaw, 1.0)
    g_away = giver(meet + (config.expert_giver_dz + 0.12) * up - 0.10 * lateral, meet_yaw, 1.0)

    r_quat = side_quat(ws_yaw, 1.0)
    r_grip = meet + config.expert_receiver_dz * up
    r_wait = common.arm_pose(r_grip + config.expert_approach * lateral, r_quat, 1.0)
    r_at = common.arm_pose(r_grip, r_quat, 1.0)
    r_closed = common.arm_pose(r_grip, r_quat, 0.0)
    r_lifted = common.arm_pose(r_grip + 0.05 * up + 0.04 * lateral, r_quat, 0.0)

    def both(receiver, giver_pose):
        return jnp.stack([receiver, giver_pose])  # arm 0 = left = receiver

    start = state.obs["proprio"]
    waypoints = [
        start,
        both(r_wait, g_over),
        both(r_wait, g_at),
        both(r_wait, g_closed),
        both(r_wait, g_meet),
        both(r_at, g_meet),
        both(r_closed, g_meet),
        both(r_closed, g_open),
        both(r_lifted, g_away),
    ]
    return common.waypoint_plan(
        waypoints,
        steps=[20, 10, 5, 20, 10, 5, 4, 12],
        arcs=[0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0],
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
    size_keys=("cube_half",),
    milestone_names=MILESTONE_NAMES,
    milestones=milestones,
)
