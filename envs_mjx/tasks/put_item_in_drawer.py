"""put_item_in_drawer: open the named drawer of a cabinet and put the cube inside.

Scene: a cabinet (a carcass of boxes: plinth, top, two sides and a back) standing on the table
to the right of the workspace with its front facing the robots, and three drawers (top,
middle, bottom), each an open-top box (bottom, front panel, back and side walls) on a slide
joint along the cabinet's outward axis, with joint damping and a travel limit so it slides
smoothly and stops. A drawer's handle is a short fin sticking out of the middle of its front
panel. A cube lies on the table to the left. The carcass is a mocap body (fixed: the physics
never moves it), so each env places it without recompiling; cabinet pose and yaw follow the
random layout frame, the drawers start ajar by a random few millimetres, and the cube's
position and yaw are random.

Objects (``info["object_pose"]`` order): the cube (tracked for pointflow), then the top,
middle and bottom drawer bodies. Collision roles: the cube touches the hands, the table, the
carcass (top and sides) and every drawer wall; the hands touch the handles only (not the
walls or the carcass); drawers and carcass never touch each other (the slides guide them).

Variations: ``info["instruction"]`` indexes INSTRUCTIONS, whose entry ``i`` names drawer
``VARIATIONS[i % 3]`` (top, middle, bottom), so the key that draws the instruction chooses
the variation. Success: the cube's centre lies inside the named drawer's interior, a box in
the drawer's own frame (between the walls, above the drawer bottom, below the top of the
walls).

Expert: the right arm comes down in front of the named drawer's handle, moves in so its open
fingers straddle the fin, closes (pinch weld on the drawer), pulls the drawer out, lets go
and backs off. Meanwhile the left arm picks the cube (pinch), lifts it, and once the drawer is
open carries it over the drawer's exposed part, lowers it and releases it there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np

from envs_mjx import base, quaternions, robot, scene
from envs_mjx.tasks import common

NAME = "put_item_in_drawer"
VARIATIONS = ("top", "middle", "bottom")
_TEMPLATES = (
    "put the item in the {} drawer",
    "open the {} drawer and put the cube inside",
    "place the cube into the {} drawer",
)
# Entry i names drawer VARIATIONS[i % 3].
INSTRUCTIONS = tuple(t.format(v) for t in _TEMPLATES for v in VARIATIONS)
CUBE = "cube"
CABINET = "cabinet"
DRAWERS = tuple(f"drawer_{v}" for v in VARIATIONS)  # objects 1, 2, 3
# Drawer walls and carcass: touched by the cube only (the hands touch the handles).
CABINET_BIT = 64
WALL = 0.01  # drawer wall thickness (m)
EXPERT_STEPS = 106  # length of the scripted plan (control steps)
FRONT = 0.015  # drawer front panel thickness (m)


def default_config() -> ml_collections.ConfigDict:
    c = base.common_config()
    c.max_episode_steps = 110
    # Cabinet carcass (m): half depth (x) and half width (y), plinth / top plate thickness,
    # side / back wall thickness, vertical drawer pitch. Its front is at the layout origin.
    c.cabinet_half = (0.15, 0.17)
    c.cabinet_plate = 0.02
    c.cabinet_wall = 0.015
    c.drawer_pitch = 0.13
    c.cabinet_xy = (0.15, -0.12)  # carcass centre in the layout frame
    # Drawers (m): outer height of the front panel, height of the walls (interior top), travel
    # limit, slide damping (N s / m), mass (kg), random initial opening range.
    c.drawer_height = 0.12
    c.drawer_wall_height = 0.08
    c.drawer_travel = 0.20
    c.drawer_damping = 10.0
    c.drawer_mass = 0.5
    c.drawer_ajar = 0.01
    c.handle_half = (0.0225, 0.008, 0.012)  # fin: out of the panel, across, up (m)
    # Cube (m, kg): half size, mass, placement around its nominal spot in the layout frame.
    c.cube_half = 0.025
    c.cube_mass = 0.1
    c.cube_xy = (-0.04, 0.18)
    c.cube_xy_range = (0.04, 0.04)
    c.cube_yaw_range = 0.4
    # Expert settings (m).
    c.expert_open = 0.17  # drawer opening the right arm pulls to
    c.expert_standoff = 0.08  # grasp point in front of the handle before moving in
    c.expert_carry_height = 0.05  # cube bottom above the cabinet top while carrying
    c.expert_place = 0.10  # release point in front of the carcass front, along the drawer
    c.expert_drop = 0.01  # cube bottom above the drawer bottom when released
    return c


def drawer_geometry(config: ml_collections.ConfigDict) -> dict:
    """Static drawer dimensions (m) in the drawer body frame (origin: bottom face centre).

    Returns:
      dict with half (3,) outer half sizes (depth, width, panel height), pos (3,) the body
      origin of the bottom drawer (closed) in the cabinet frame, inner_lo / inner_hi (3,) the
      interior box, handle (3,) the handle fin's centre.
    """
    dx, dy = config.cabinet_half
    plate, wall = config.cabinet_plate, config.cabinet_wall
    clearance = 0.005
    hx = dx - (wall + clearance) / 2  # the drawer runs from the carcass front to the back wall
    hy = dy - wall - clearance
    h = config.drawer_height
    inner_lo = np.array([-hx + FRONT, -hy + WALL, WALL])
    inner_hi = np.array([hx - WALL, hy - WALL, config.drawer_wall_height])
    fx = config.handle_half[0]
    return {
        "half": np.array([hx, hy, h / 2]),
        "pos": np.array([-dx + hx, 0.0, plate + clearance]),
        "inner_lo": inner_lo,
        "inner_hi": inner_hi,
        "handle": np.array([-hx - fx, 0.0, h / 2]),
    }


def drawer_level(config: ml_collections.ConfigDict, variation: int) -> float:
    """Height (m) of drawer ``VARIATIONS[variation]``'s body origin above the bottom one's."""
    return (len(VARIATIONS) - 1 - variation) * config.drawer_pitch


def cabinet_height(config: ml_collections.ConfigDict) -> float:
    """Height (m) of the carcass: plinth, the drawer slots and the top plate."""
    return 2 * config.cabinet_plate + len(VARIATIONS) * config.drawer_pitch


def add_objects(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> list[str]:
    bits = robot.BITS
    dx, dy = config.cabinet_half
    plate, wall = config.cabinet_plate, config.cabinet_wall
    height = cabinet_height(config)
    wood = (0.72, 0.70, 0.66, 1.0)
    cab = spec.worldbody.add_body(
        name=CABINET, mocap=True, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z]
    )
    for name, pos, half, contype in (
        ("plinth", (0, 0, plate / 2), (dx, dy, plate / 2), 0),
        ("top", (0, 0, height - plate / 2), (dx, dy, plate / 2), CABINET_BIT),
        ("side_left", (0, dy - wall / 2, height / 2), (dx, wall / 2, height / 2), CABINET_BIT),
        ("side_right", (0, -dy + wall / 2, height / 2), (dx, wall / 2, height / 2), CABINET_BIT),
        ("back", (dx - wall / 2, 0, height / 2), (wall / 2, dy - wall, height / 2 - plate), 0),
    ):
        common.add_box(cab, f"{CABINET}_{name}", pos, half, wood, contype, 0)
    g = drawer_geometry(config)
    hx, hy, hz = g["half"]
    wall_h = config.drawer_wall_height
    panel = (0.55, 0.62, 0.78, 1.0)
    for v, name in enumerate(DRAWERS):
        pos = g["pos"] + np.array([0.0, 0.0, drawer_level(config, v)])
        drawer = cab.add_body(name=name, pos=list(pos))
        drawer.add_joint(
            name=f"{name}_slide",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[-1.0, 0.0, 0.0],  # out of the cabinet front
            range=[0.0, config.drawer_travel],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=config.drawer_damping,
            armature=0.05,
        )
        m = config.drawer_mass / 5
        inner_z = wall_h / 2 + WALL / 2
        for part, ppos, half in (
            ("bottom", (0, 0, WALL / 2), (hx, hy, WALL / 2)),
            ("front", (-hx + FRONT / 2, 0, hz), (FRONT / 2, hy, hz)),
            ("back", (hx - WALL / 2, 0, inner_z), (WALL / 2, hy, (wall_h - WALL) / 2)),
            ("left", (0, hy - WALL / 2, inner_z), (hx, WALL / 2, (wall_h - WALL) / 2)),
            ("right", (0, -hy + WALL / 2, inner_z), (hx, WALL / 2, (wall_h - WALL) / 2)),
        ):
            common.add_box(drawer, f"{name}_{part}", ppos, half, panel, CABINET_BIT, 0, mass=m)
        common.add_box(
            drawer,
            f"{name}_handle",
            g["handle"],
            config.handle_half,
            (0.25, 0.25, 0.28, 1.0),
            bits.handle,
            bits.hand,
            mass=0.01,
            friction=[1.5, 0.005, 0.0001],
        )
    h = config.cube_half
    cube = spec.worldbody.add_body(name=CUBE, pos=[*scene.WORKSPACE_CENTER, scene.TABLE_TOP_Z + h])
    cube.add_freejoint(name=f"{CUBE}_joint")
    common.add_box(
        cube,
        f"{CUBE}_geom",
        (0, 0, 0),
        (h, h, h),
        (0.9, 0.2, 0.15, 1.0),
        bits.obj,
        bits.object_affinity | CABINET_BIT,
        mass=config.cube_mass,
        friction=[1.0, 0.005, 0.0001],
    )
    return [CUBE, *DRAWERS]


def init(key: jax.Array, config: ml_collections.ConfigDict):
    k_frame, k_cube, k_yaw, k_ajar = jax.random.split(key, 4)
    origin, yaw = common.layout_frame(k_frame, config)
    qpos = common.place_on_table(
        k_cube, k_yaw, origin, yaw, config.cube_xy, config.cube_xy_range,
        config.cube_yaw_range, config.cube_half,
    )  # fmt: skip
    cabinet_xy = origin + common.rotate_xy(jnp.asarray(config.cabinet_xy), yaw)
    extra = {
        "cabinet_pos": jnp.concatenate([cabinet_xy, jnp.array([scene.TABLE_TOP_Z])]),
        "cabinet_yaw": yaw,
        "drawer_ajar": jax.random.uniform(
            k_ajar, (len(DRAWERS),), minval=0.0, maxval=config.drawer_ajar
        ),
    }
    return qpos[None], extra


def mocap(config, info) -> tuple[jax.Array, jax.Array]:
    """Pose of the cabinet's mocap body: (1, 3) position and (1, 4) wxyz quaternion."""
    del config
    return info["cabinet_pos"][None], quaternions.yaw_quat_wxyz(info["cabinet_yaw"])[None]


def joint_qpos(config, info) -> dict:
    """Initial drawer openings (m along each slide)."""
    del config
    return {f"{name}_slide": info["drawer_ajar"][v] for v, name in enumerate(DRAWERS)}


def variation(instruction: jax.Array) -> jax.Array:
    """Index into VARIATIONS (0 top, 1 middle, 2 bottom) of an instruction index."""
    return instruction % len(VARIATIONS)


def in_drawer(config, drawer_pose: jax.Array, point: jax.Array) -> jax.Array:
    """True when ``point`` (3,) lies inside the interior of the drawer at ``drawer_pose`` (7,)."""
    g = drawer_geometry(config)
    local = quaternions.quat_to_mat_xyzw(drawer_pose[3:7]).T @ (point - drawer_pose[:3])
    return jnp.all((local >= g["inner_lo"]) & (local <= g["inner_hi"]))


def success(config, si, data, info, touch) -> jax.Array:
    del si, data, touch
    poses = info["object_pose"]
    drawer = poses[1 + variation(info["instruction"])]
    return in_drawer(config, drawer, poses[0, :3])


MILESTONE_NAMES = ("handle_grasped", "drawer_open", "cube_grasped", "cube_lifted")


def milestones(config, si, data, info, touch) -> jax.Array:
    """(4,) bool milestones (MILESTONE_NAMES): the right hand holds the named drawer (grasp weld
    or pinch on its handle); that drawer is out by half the expert's pull
    (``expert_open / 2``, room for the cube); the left hand holds the cube; the cube's lowest
    point is 5 cm above the table."""
    v = variation(info["instruction"])
    drawer = 1 + v

    opening = data.qpos[_slide_qpos_adr(si)[v]]
    bottom = info["object_pose"][0, 2] - config.cube_half
    return jnp.stack([
        common.holds(info, touch, 1, drawer),
        opening >= 0.5 * config.expert_open,
        common.holds(info, touch, 0, 0),
        bottom - scene.TABLE_TOP_Z >= 0.05,
    ])  # fmt: skip


def _slide_qpos_adr(si) -> jax.Array:
    """(3,) qpos addresses of the drawers' slides, in VARIATIONS order."""
    names = si.task_joint_names
    return jnp.array([si.task_joint_qpos_adr[names.index(f"{n}_slide")] for n in DRAWERS])


def expert(config, si, state) -> jax.Array:
    info = state.info
    poses = info["object_pose"]
    v = variation(info["instruction"])
    drawer = poses[1 + v]
    rot = quaternions.quat_to_mat_xyzw(drawer[3:7])
    g = drawer_geometry(config)
    out = rot[:, 0] * jnp.array([-1.0, -1.0, 0.0])  # pulling direction (cabinet -x), level
    up = jnp.array([0.0, 0.0, 1.0])
    cab_quat = common.down_quat(quaternions.yaw_of_xyzw(drawer[3:7]))
    start = state.obs["proprio"]

    # Right arm: the handle's fin between the open fingers, pinch, pull, let go, back off.
    opening = state.data.qpos[_slide_qpos_adr(si)[v]]
    pull = jnp.maximum(config.expert_open - opening, 0.0)
    handle = drawer[:3] + rot @ jnp.asarray(g["handle"], jnp.float32)
    standoff = handle + config.expert_standoff * out
    pulled = handle + pull * out
    backed = pulled + 0.08 * out

    def right(pos, openness):
        return common.arm_pose(pos, cab_quat, openness)

    r_plan = [
        (right(standoff + 0.03 * up, 1.0), 20),
        (right(standoff, 1.0), 8),
        (right(handle, 1.0), 8),
        (right(handle, 0.0), 4),
        (right(handle, 0.0), 2),
        (right(pulled, 0.0), 20),
        (right(pulled, 1.0), 4),
        (right(backed + 0.10 * up, 1.0), 10),
        (right(backed + 0.25 * up, 1.0), 10),
    ]

    # Left arm: pick the cube, lift it above the cabinet top, wait for the drawer to open,
    # carry it over the drawer's part outside the carcass, lower, release, up.
    cube = poses[0]
    h = config.cube_half
    # A cube has a quarter-turn symmetry: grip it with the wrist turned least from the drawer.
    cube_yaw, cab_yaw = quaternions.yaw_of_xyzw(cube[3:7]), quaternions.yaw_of_xyzw(drawer[3:7])
    turn = jnp.round((cube_yaw - cab_yaw) / (jnp.pi / 2)) * (jnp.pi / 2)
    grip_quat = common.down_quat(cube_yaw - turn)
    # Release over the drawer's part outside the carcass once it is expert_open out, far
    # enough in front of the carcass that the palm clears the other drawers' handles.
    place_x = config.expert_open - g["half"][0] - config.expert_place
    target = drawer[:3] + pull * out + rot @ jnp.array([place_x, 0.0, 0.0])
    release_z = target[2] + g["inner_lo"][2] + config.expert_drop + h
    carry_z = info["cabinet_pos"][2] + cabinet_height(config) + config.expert_carry_height + h
    raised = jnp.stack([cube[0], cube[1], carry_z])
    over = jnp.stack([target[0], target[1], carry_z])
    lowered = jnp.stack([target[0], target[1], release_z])

    def left(pos, quat, openness):
        return common.arm_pose(pos, quat, openness)

    l_plan = [
        (left(cube[:3] + 0.12 * up, grip_quat, 1.0), 20),
        (left(cube[:3], grip_quat, 1.0), 10),
        (left(cube[:3], grip_quat, 0.0), 5),
        (left(raised, grip_quat, 0.0), 15),
        (left(raised, grip_quat, 0.0), 16),  # the drawer is pulled open until step 62
        (left(over, cab_quat, 0.0), 14),
        (left(lowered, cab_quat, 0.0), 14),
        (left(lowered, cab_quat, 1.0), 4),
        (left(lowered + 0.12 * up, cab_quat, 1.0), 8),
    ]
    return jnp.concatenate([_arm_plan(start[0], l_plan), _arm_plan(start[1], r_plan)], axis=1)


def _arm_plan(start: jax.Array, plan: list) -> jax.Array:
    """One arm's (EXPERT_STEPS, 1, 8) trajectory from ``start`` (8,) through ``plan``.

    ``plan`` lists (pose (8,), static segment steps); the arm holds its last pose until
    EXPERT_STEPS.
    """
    poses = [start[None]] + [pose[None] for pose, _ in plan]
    steps = [n for _, n in plan]
    if sum(steps) > EXPERT_STEPS:
        raise ValueError(f"plan of {sum(steps)} steps exceeds EXPERT_STEPS={EXPERT_STEPS}")
    return base.pad_plan(common.waypoint_plan(poses, steps), EXPERT_STEPS)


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
    mocap=mocap,
    joint_qpos=joint_qpos,
    milestone_names=MILESTONE_NAMES,
    milestones=milestones,
)
