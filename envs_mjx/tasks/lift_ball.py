"""lift_ball: squeeze a large ball between both hands and lift it.

Scene: one ball (radius ``ball_radius``) resting on the table at a random position around the
(randomly offset) workspace centre. Success: the ball's lowest point is at least
``lift_height`` above the table top while both hands hold it (a grasp weld or a touch per
hand), so a ball knocked or tossed upwards does not count. Grasps use the "contact" mode: a
closed hand touching the ball is welded to it (RLBench-style attach for two-handed squeezes).

Expert: both hands close, come down beside the ball with the palms' narrow side facing it,
squeeze inwards until they press on it, lift, and hold.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import mujoco

from envs_mjx import base, robot, scene
from envs_mjx.tasks import common

NAME = "lift_ball"
INSTRUCTIONS = (
    "lift the ball",
    "lift the ball with both arms",
    "pick up the large ball using both grippers",
    "squeeze the ball between the grippers and raise it",
)
BALL = "ball"


def default_config() -> ml_collections.ConfigDict:
    c = base.common_config()
    c.grasp_mode = "contact"
    c.max_episode_steps = 80
    c.ball_radius = 0.08
    c.ball_mass = 0.25
    c.ball_xy_range = 0.08  # half-width of the uniform ball placement square (m)
    c.lift_height = 0.20  # success: ball bottom this far above the table top
    # Expert settings (m, control steps).
    c.expert_clearance = 0.07  # lateral gap before the squeeze
    c.expert_squeeze = 0.005  # how far the hands push past first contact
    c.expert_lift = 0.30
    return c


def add_objects(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> list[str]:
    r = config.ball_radius
    body = spec.worldbody.add_body(name=BALL, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z + r])
    body.add_freejoint(name=f"{BALL}_joint")
    body.add_geom(
        name=f"{BALL}_geom",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[r, 0, 0],
        mass=config.ball_mass,
        rgba=[0.85, 0.15, 0.12, 1.0],
        contype=robot.BITS.obj,
        conaffinity=robot.BITS.object_affinity,
        friction=[1.0, 0.005, 0.0001],
    )
    return [BALL]


def init(key: jax.Array, config: ml_collections.ConfigDict):
    k_frame, k_ball = jax.random.split(key)
    origin, yaw = common.layout_frame(k_frame, config)
    local = jax.random.uniform(
        k_ball, (2,), minval=-config.ball_xy_range, maxval=config.ball_xy_range
    )
    xy = origin + common.rotate_xy(local, yaw)
    pos = jnp.concatenate([xy, jnp.array([scene.TABLE_TOP_Z + config.ball_radius])])
    qpos = common.free_joint_qpos(pos, jnp.array([1.0, 0.0, 0.0, 0.0]))
    return qpos[None], {}


def success(config, si, data, info, touch) -> jax.Array:
    del si, data
    bottom = info["object_pose"][0, 2] - config.ball_radius
    held = jnp.all(info["grasp"][:, 0] | touch["hand"][:, 0])
    return (bottom - scene.TABLE_TOP_Z >= config.lift_height) & held


def expert(config, si, state) -> jax.Array:
    ball = state.info["object_pose"][0, :3]
    r = config.ball_radius
    # Palm's narrow side (hand x axis) faces the ball: left hand looks along -y, right along +y.
    quats = [common.down_quat(jnp.float32(-jnp.pi / 2)), common.down_quat(jnp.float32(jnp.pi / 2))]
    sides = [1.0, -1.0]
    # The closed fingers' outer face is FINGER_HALF[0] from the grasp point; with the grasp
    # point at the ball's equator the palm's lower edge touches the ball at about the same
    # moment, and either contact starts the weld.
    z_grip = ball[2]
    start = state.obs["proprio"]

    def both(offsets_y, z, openness):
        return jnp.stack(
            [
                common.arm_pose(jnp.stack([ball[0], ball[1] + s * dy, z]), q, openness)
                for s, dy, q in zip(sides, offsets_y, quats, strict=True)
            ]
        )

    touch_gap = r + robot.FINGER_HALF[0]
    wide = touch_gap + config.expert_clearance
    squeeze = touch_gap - config.expert_squeeze
    above = both([wide, wide], z_grip + 0.12, 0.0)
    beside = both([wide, wide], z_grip, 0.0)
    pressed = both([squeeze, squeeze], z_grip, 0.0)
    lifted = both([squeeze, squeeze], z_grip + config.expert_lift, 0.0)
    return common.waypoint_plan(
        [start, above, beside, pressed, pressed, lifted],
        steps=[20, 8, 10, 3, 20],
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
    size_keys=("ball_radius",),
)
