"""pick_laptop: lift a closed laptop off the table with both hands, squeezing its sides.

Scene: a laptop (a base box and a lid box on a hinge along the base's back edge, the one
away from the robots) lying closed on the table at a random position and yaw around the
randomly offset and yawed workspace centre. The laptop is one object: the base body carries
the free joint, the lid is its child on the hinge (``laptop_lid_hinge``, 0 = closed, opening
up to ``lid_range``; the joint limit holds the closed lid on the base, since parent and child
bodies do not collide) and shares the laptop's segment id. Grasps use the "contact" mode
(two-handed squeeze, as in lift_ball): a closed hand touching the laptop is welded to it.

Success (REFERENCE §5: "lid >= ~0.25 m above table"): the lid's lowest corner is at least
``lift_height`` above the table top.

Expert: both hands close, come down beside the laptop's left and right sides with the palms'
narrow side facing them, squeeze inwards a few millimetres past first contact (welds start),
lift, and hold.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import mujoco

from envs_mjx import base, quaternions, robot, scene
from envs_mjx.tasks import common

NAME = "pick_laptop"
INSTRUCTIONS = (
    "pick up the laptop",
    "lift the laptop with both arms",
    "pick up the notebook from the table",
    "hold the laptop by its sides and raise it",
)
LAPTOP = "laptop"
LID = "laptop_lid"
HINGE = "laptop_lid_hinge"


def default_config() -> ml_collections.ConfigDict:
    c = base.common_config()
    c.grasp_mode = "contact"
    c.max_episode_steps = 80
    c.base_half = (0.11, 0.16, 0.009)  # depth (x), width (y), thickness half sizes (m)
    c.lid_half = (0.11, 0.16, 0.005)
    c.base_mass = 0.8
    c.lid_mass = 0.4
    c.lid_range = 1.9  # rad, hinge travel from closed
    c.hinge_damping = 0.05
    c.laptop_xy_range = (0.04, 0.05)  # half ranges around the layout origin (m)
    c.laptop_yaw_range = 0.2  # extra yaw relative to the layout (rad)
    c.lift_height = 0.25  # success: lid's lowest corner this far above the table top
    # Expert settings (m).
    c.expert_height = 0.02  # grasp point above the table while squeezing
    c.expert_clearance = 0.07  # lateral gap before the squeeze
    c.expert_squeeze = 0.005  # how far the hands push past first contact
    c.expert_lift = 0.32
    return c


def _box(body, name, pos, half, rgba, mass, **kw):
    common.add_box(
        body, name, pos, half, rgba, robot.BITS.obj, robot.BITS.object_affinity, mass=mass,
        friction=[1.0, 0.005, 0.0001], **kw,
    )  # fmt: skip


def hinge_pos(config: ml_collections.ConfigDict) -> tuple[float, float, float]:
    """The lid hinge's position in the base frame (origin: base bottom face centre)."""
    return (config.base_half[0], 0.0, 2 * config.base_half[2])


def add_objects(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> list[str]:
    bx, by, bz = config.base_half
    lx, ly, lz = config.lid_half
    laptop = spec.worldbody.add_body(name=LAPTOP, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z])
    laptop.add_freejoint(name=f"{LAPTOP}_joint")
    _box(
        laptop, f"{LAPTOP}_base", (0, 0, bz), (bx, by, bz), (0.25, 0.27, 0.3, 1.0), config.base_mass
    )
    # The lid's frame sits on the hinge; closed, the lid lies on the base's top face.
    lid = laptop.add_body(name=LID, pos=list(hinge_pos(config)))
    lid.add_joint(
        name=HINGE,
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0.0, 1.0, 0.0],  # positive angle lifts the lid's front edge
        range=[0.0, config.lid_range],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=config.hinge_damping,
        armature=0.002,
    )
    _box(lid, f"{LID}_geom", (-lx, 0, lz), (lx, ly, lz), (0.6, 0.63, 0.68, 1.0), config.lid_mass)
    return [LAPTOP]


def init(key: jax.Array, config: ml_collections.ConfigDict):
    k_frame, k_xy, k_yaw = jax.random.split(key, 3)
    origin, yaw = common.layout_frame(k_frame, config)
    rx, ry = config.laptop_xy_range
    local = jax.random.uniform(k_xy, (2,), minval=jnp.array([-rx, -ry]), maxval=jnp.array([rx, ry]))
    laptop_yaw = yaw + jax.random.uniform(
        k_yaw, (), minval=-config.laptop_yaw_range, maxval=config.laptop_yaw_range
    )
    pos = jnp.concatenate([origin + common.rotate_xy(local, yaw), jnp.array([scene.TABLE_TOP_Z])])
    return common.free_joint_qpos(pos, quaternions.yaw_quat_wxyz(laptop_yaw))[None], {}


def lid_corners(config, laptop_pose: jax.Array, angle: jax.Array) -> jax.Array:
    """World positions (8, 3) of the lid box's corners.

    Args:
      laptop_pose: (7,) base pose [xyz, quat xyzw] (frame on the base's bottom face centre).
      angle: () hinge angle (0 = closed).
    """
    lx, ly, lz = config.lid_half
    signs = jnp.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    local = jnp.array([-lx, 0.0, lz]) + signs * jnp.array([lx, ly, lz])  # (8, 3) lid frame
    c, s = jnp.cos(angle), jnp.sin(angle)
    hinge_rot = jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about the lid's y
    in_base = jnp.asarray(hinge_pos(config)) + local @ hinge_rot.T
    return laptop_pose[:3] + in_base @ quaternions.quat_to_mat_xyzw(laptop_pose[3:7]).T


def _hinge_angle(si, data) -> jax.Array:
    return data.qpos[si.task_joint_qpos_adr[si.task_joint_names.index(HINGE)]]


def success(config, si, data, info, touch) -> jax.Array:
    del touch
    corners = lid_corners(config, info["object_pose"][0], _hinge_angle(si, data))
    return jnp.min(corners[:, 2]) - scene.TABLE_TOP_Z >= config.lift_height


def expert(config, si, state) -> jax.Array:
    laptop = state.info["object_pose"][0]
    x, y, z, w = laptop[3:7]
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    side = common.rotate_xy(jnp.array([0.0, 1.0]), yaw)  # the laptop's +y (left) side
    # Palm's narrow side (hand x axis) faces the laptop: left hand looks along -side.
    quats = [common.down_quat(yaw - jnp.pi / 2), common.down_quat(yaw + jnp.pi / 2)]
    z_grip = scene.TABLE_TOP_Z + config.expert_height

    def both(gap, z, openness):
        return jnp.stack(
            [
                common.arm_pose(
                    jnp.concatenate([laptop[:2] + sign * gap * side, z[None]]), q, openness
                )
                for sign, q in zip((1.0, -1.0), quats, strict=True)
            ]
        )

    # The closed fingers' outer face is FINGER_HALF[0] from the grasp point.
    touch_gap = config.base_half[1] + robot.FINGER_HALF[0]
    wide = touch_gap + config.expert_clearance
    squeeze = touch_gap - config.expert_squeeze
    z = jnp.asarray(z_grip, jnp.float32)
    above = both(wide, z + 0.12, 0.0)
    beside = both(wide, z, 0.0)
    pressed = both(squeeze, z, 0.0)
    lifted = both(squeeze, z + config.expert_lift, 0.0)
    return common.waypoint_plan(
        [state.obs["proprio"], above, beside, pressed, pressed, lifted],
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
    size_keys=("base_half", "lid_half"),
)
