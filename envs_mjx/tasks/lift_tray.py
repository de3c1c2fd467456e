"""lift_tray: lift a tray with an item on it by its two handles, keeping it level.

Scene: a tray (a plate with low rims around the item area and a raised handle bar at each
end, left and right) resting on the table, and a cube (the item) on the plate at a random spot.
The tray's yaw follows the random workspace yaw. Grasps use the default "pinch" mode: a handle
between the closed fingers welds the tray to that hand.

Success (all at once): tray plate bottom and item bottom at least ``lift_height`` above the
table top, the tray held by both grippers (a grasp weld or a pinch on it per hand) and level
(its up axis within ``max_tilt`` of vertical). The paper's 0.45 m is kept: both arms reach it
with the hands pointing down (grasp points at about 1.25 m, below the 1.45 m reach limit).

Expert: open hands above the handles, down around them, close, lift both hands together, hold.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import mujoco

from envs_mjx import base, quaternions, robot, scene
from envs_mjx.tasks import common

NAME = "lift_tray"
INSTRUCTIONS = (
    "lift the tray",
    "lift the tray with both arms and keep it level",
    "pick up the tray by its handles",
    "raise the tray with the item on it",
)
TRAY = "tray"
ITEM = "item"
# Parts of the tray that only the item touches (plate and rims); the table box is "support".
TRAY_BIT = 64


def default_config() -> ml_collections.ConfigDict:
    c = base.common_config()
    c.max_episode_steps = 90
    # MJX constraint rows for the 48 most penetrating of the scene's 122 candidate contacts
    # (the expert never has more than 24 at a control step): 1.4-1.5x the physics steps/s on
    # CPU, expert 256/256 as without the cap (docs/envs.md, "Collisions"); 0 restores all slots.
    c.max_contact_points = 48
    c.plate_half = (0.10, 0.22, 0.006)  # x depth, y width (handles included), thickness
    c.inner_half_y = 0.15  # rims enclose |y| <= inner_half_y
    c.rim_height = 0.02
    c.handle_y = 0.19  # handle bar centre, |y| in the tray frame
    c.handle_half = (0.045, 0.008, 0.010)
    c.handle_z = 0.045  # bar centre above the plate bottom
    c.tray_mass = 0.4
    c.item_half = 0.025
    c.item_mass = 0.1
    c.item_xy_range = (0.04, 0.07)
    c.lift_height = 0.45
    c.max_tilt = 0.17  # rad (~10 degrees)
    c.expert_lift = 0.50
    return c


def add_objects(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> list[str]:
    bits = robot.BITS
    px, py, pz = config.plate_half
    tray = spec.worldbody.add_body(name=TRAY, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z])
    tray.add_freejoint(name=f"{TRAY}_joint")
    wood = (0.55, 0.75, 0.35, 1.0)
    # The body frame sits on the plate's bottom face; masses are set per geom so the tray's
    # centre of mass is the plate's.
    common.add_box(
        tray, "plate", (0, 0, pz), (px, py, pz), wood, TRAY_BIT, bits.support, mass=config.tray_mass
    )
    rim_h = config.rim_height / 2
    z_rim = 2 * pz + rim_h
    iy = config.inner_half_y
    for name, pos, half in (
        ("rim_front", (px - 0.004, 0, z_rim), (0.004, iy, rim_h)),
        ("rim_back", (-px + 0.004, 0, z_rim), (0.004, iy, rim_h)),
        ("rim_left", (0, iy, z_rim), (px, 0.004, rim_h)),
        ("rim_right", (0, -iy, z_rim), (px, 0.004, rim_h)),
    ):
        common.add_box(tray, name, pos, half, wood, TRAY_BIT, 0, mass=0.01)
    hx, hy, hz = config.handle_half
    post_half = (0.006, 0.006, (config.handle_z - hz - 2 * pz) / 2)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        y = sign * config.handle_y
        common.add_box(
            tray,
            f"handle_{side}",
            (0, y, config.handle_z),
            (hx, hy, hz),
            (0.35, 0.25, 0.15, 1.0),
            bits.handle,
            bits.hand,
            mass=0.01,
            friction=[1.5, 0.005, 0.0001],
        )
        for px_post in (-hx + 0.006, hx - 0.006):  # posts carrying the bar (visual only)
            common.add_box(
                tray,
                f"post_{side}_{px_post > 0:d}",
                (px_post, y, 2 * pz + post_half[2]),
                post_half,
                (0.35, 0.25, 0.15, 1.0),
                0,
                0,
                mass=0.005,
            )
    h = config.item_half
    item = spec.worldbody.add_body(
        name=ITEM, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z + 0.1]
    )
    item.add_freejoint(name=f"{ITEM}_joint")
    common.add_box(
        item,
        f"{ITEM}_geom",
        (0, 0, 0),
        (h, h, h),
        (0.95, 0.75, 0.1, 1.0),
        # contype 0: the item collides only through its own affinity (table, floor, tray), not
        # with the hands, which the task never needs; skipping those six box-box pairs saves
        # a sixth of the contact rows.
        0,
        bits.support | TRAY_BIT,
        mass=config.item_mass,
        friction=[1.0, 0.005, 0.0001],
    )
    return [TRAY, ITEM]


def init(key: jax.Array, config: ml_collections.ConfigDict):
    k_frame, k_item, k_item_yaw = jax.random.split(key, 3)
    origin, yaw = common.layout_frame(k_frame, config)
    rx, ry = config.item_xy_range
    item_local = jax.random.uniform(
        k_item, (2,), minval=jnp.array([-rx, -ry]), maxval=jnp.array([rx, ry])
    )
    item_yaw = yaw + jax.random.uniform(k_item_yaw, (), minval=-0.5, maxval=0.5)
    tray_pos = jnp.concatenate([origin, jnp.array([scene.TABLE_TOP_Z])])
    item_z = scene.TABLE_TOP_Z + 2 * config.plate_half[2] + config.item_half
    item_pos = jnp.concatenate([origin + common.rotate_xy(item_local, yaw), jnp.array([item_z])])
    qpos = jnp.stack(
        [
            common.free_joint_qpos(tray_pos, quaternions.yaw_quat_wxyz(yaw)),
            common.free_joint_qpos(item_pos, quaternions.yaw_quat_wxyz(item_yaw)),
        ]
    )
    return qpos, {}


MILESTONE_NAMES = ("left_grasps", "right_grasps", "tray_lifted", "item_lifted", "level")


def milestones(config, si, data, info, touch) -> jax.Array:
    """(5,) bool milestones (MILESTONE_NAMES): the left hand (arm 0) holds the tray; the right
    hand holds it; the tray's bottom (its frame is on the plate's bottom face) is
    ``lift_height`` above the table; the item's bottom is too (it stayed on the tray); the
    lifted tray is level. :func:`success` is all of them at once."""
    del si, data
    tray, item = info["object_pose"][0], info["object_pose"][1]
    tray_lifted = tray[2] - scene.TABLE_TOP_Z >= config.lift_height
    item_lifted = item[2] - config.item_half - scene.TABLE_TOP_Z >= config.lift_height
    level = quaternions.z_axis_xyzw(tray[3:7])[2] >= jnp.cos(config.max_tilt)
    return jnp.stack([
        common.holds(info, touch, 0, 0),
        common.holds(info, touch, 1, 0),
        tray_lifted,
        item_lifted,
        tray_lifted & level,
    ])  # fmt: skip


def success(config, si, data, info, touch) -> jax.Array:
    """() bool: every milestone at once (both hands hold the tray, tray and item lifted,
    the tray level)."""
    return jnp.all(milestones(config, si, data, info, touch))


def expert(config, si, state) -> jax.Array:
    tray = state.info["object_pose"][0]
    x, y, z, w = tray[3:7]
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    quat = common.down_quat(yaw)

    def both(dz, openness):
        poses = []
        for sign in (1.0, -1.0):  # left hand takes the +y handle
            local = jnp.stack([0.0 * yaw, sign * config.handle_y])
            xy = tray[:2] + common.rotate_xy(local, yaw)
            pos = jnp.concatenate([xy, (tray[2] + config.handle_z + dz)[None]])
            poses.append(common.arm_pose(pos, quat, openness))
        return jnp.stack(poses)

    # Grasp point at the bar's centre height: fingertips end 7 mm below it, well above the plate.
    above = both(0.12, 1.0)
    around = both(0.0, 1.0)
    closed = both(0.0, 0.0)
    lifted = both(config.expert_lift, 0.0)
    return common.waypoint_plan(
        [state.obs["proprio"], above, around, closed, closed, lifted],
        steps=[20, 10, 6, 4, 35],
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
    milestone_names=MILESTONE_NAMES,
    milestones=milestones,
    size_keys=("plate_half", "inner_half_y", "rim_height", "handle_y", "handle_half", "handle_z"),
)
