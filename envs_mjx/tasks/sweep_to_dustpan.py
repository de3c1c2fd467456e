"""sweep_to_dustpan: the right arm sweeps five dirt particles into a dustpan the left arm holds.

Scene (all in the randomly offset and yawed workspace frame, x away from the robots, y left):
- a broom standing upright on the table on the right: a box head (``broom_head_half``, its long
  axis the broom's x axis) with a square vertical handle on top; its yaw is random within
  ``broom_yaw_range`` of the workspace x axis;
- a dustpan lying on the table on the left with its open front (mouth) facing the robots' right
  (-y): a thin plate, low walls at the back and sides, and a handle bar sticking out of the back
  wall; pose jittered by ``pan_xy_range`` / ``pan_yaw_range``;
- five dirt spheres (radius ``dirt_radius``) in a square region between the two, one per cell of
  a random 5 of the 9 cells of a 3 x 3 grid, jittered inside the cell (never overlapping).
The episode starts with both tools on the table; the expert grasps them (a weld at reset is not
possible: welds start in ``step`` from contacts of closed fingers). The dirt is light (5 g) and
has a damped free joint, so a pushed particle slides (and stops) like grit instead of rolling
away.

Contacts are few by design (see ``add_objects``): dirt touches the table, the floor, the broom
head, the dustpan and other dirt, never the hands; the broom head and the dustpan plate touch the
table and the floor; the two handles touch only the fingers and palm of the hand meant to hold
them (body excludes), and broom and dustpan do not touch each other.

Success: all five particle centres inside the dustpan's interior: in the dustpan frame, past
the front edge by at least a particle radius, before the back wall, between the side walls, and
between the plate bottom and ``pan_wall_height + dirt_radius`` above it.

Expert: both hands come down over the handles (the right one turned to the broom's yaw, the left
one across the dustpan bar), close, the left hand holds the dustpan in place; the right hand lifts
the broom a little, carries it behind the dirt and lowers it to just above the table. Then the
CURVED sweep: the broom head, kept radial, turns about a pivot on the robots' side of the dustpan
mouth (radius ``sweep_radius``), pushing the dirt along an arc that ends tangent to the dustpan's
axis just in front of its lip; a short straight push (head raised over the plate) moves the dirt
inside, and the broom is lifted out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np

from envs_mjx import base, quaternions, robot, scene
from envs_mjx.tasks import common

NAME = "sweep_to_dustpan"
INSTRUCTIONS = (
    "sweep the dirt into the dustpan",
    "sweep dirt to dustpan",
    "hold the dustpan and sweep all the dirt into it with the broom",
    "use the broom to brush the five dirt particles into the dust pan",
)
BROOM = "broom"
PAN = "dustpan"
NUM_DIRT = 5
DIRT = tuple(f"dirt{i}" for i in range(NUM_DIRT))
# Collision bits of this task (on top of robot.BITS, which uses 1..32).
TOOL_BIT = 64  # broom head and dustpan parts: what the dirt touches
DIRT_BIT = 128


def default_config() -> ml_collections.ConfigDict:
    c = base.common_config()
    c.max_episode_steps = 120
    # The cloud starts 2 mm above the table top: with the table (77 % of the rays) the
    # five 9 mm particles are 1.6 of the 2048 points on average (16 demonstrations, 3
    # frames each); without it the points are spread over the arms, tools and dirt. The
    # dustpan plate's top (3 mm) and the dirt's upper halves stay in.
    c.crop_lo = (scene.CROP_LO[0], scene.CROP_LO[1], scene.TABLE_TOP_Z + 0.002)
    # Broom (m, kg): head half sizes (long axis, face normal, height), handle half sizes.
    c.broom_head_half = (0.095, 0.015, 0.012)
    c.broom_handle_half = (0.008, 0.008, 0.085)
    c.broom_mass = (0.08, 0.04)  # head, handle
    c.broom_local = (0.09, -0.23)  # nominal position in the workspace frame
    c.broom_xy_range = (0.03, 0.02)
    c.broom_yaw_range = float(np.pi / 4)
    # Dustpan (its frame: x into the pan, y across, origin at the plate's bottom centre).
    c.pan_half = (0.06, 0.11)  # plate half depth and half width
    c.pan_plate_thickness = 0.003
    c.pan_wall_thickness = 0.008
    c.pan_wall_height = 0.04  # back wall; side walls are 3/4 of it
    c.pan_handle_half = (0.05, 0.008, 0.008)
    c.pan_handle_z = 0.03  # handle bar centre above the plate bottom
    c.pan_mass = 0.25
    c.pan_local = (0.0, 0.17)
    c.pan_xy_range = (0.015, 0.015)
    c.pan_yaw_range = 0.1  # around pi/2 + workspace yaw (mouth towards -y)
    # Dirt.
    c.dirt_radius = 0.009
    c.dirt_mass = 0.005
    # Free-joint damping (N s/m and N m s/rad): negligible on the 5 g particle's translation
    # (time constant 5 s) but it stops its spin at once (MJX integrates damping implicitly).
    c.dirt_damping = 1e-3
    # Friction: the dirt's own (priority 1) on the table, dustpan and other dirt; the broom
    # head's (priority 2) between head and dirt. A grippy head keeps pushed particles from
    # sliding along its face during the turn (pyramidal friction cones are anisotropic: the
    # table's friction on a particle sliding diagonally is not exactly opposite its motion).
    c.dirt_friction = 0.3
    c.broom_head_friction = 1.5
    c.dirt_center = (-0.035, -0.035)  # centre of the 3 x 3 spawn grid, workspace frame
    c.dirt_cell = 0.03  # grid cell size
    # Expert settings (m, rad).
    c.sweep_radius = 0.22
    c.expert_head_clearance = 0.004  # broom head bottom above the table while sweeping
    c.expert_carry_height = 0.03  # ... while carrying it over the dirt
    c.expert_push_in = 0.07  # straight push past the lip
    c.expert_max_arc = 1.2
    return c


def _box(body, name, pos, half, rgba, contype, conaffinity, mass, friction=1.0, **kw):
    common.add_box(
        body, name, pos, half, rgba, contype, conaffinity, mass=mass,
        friction=[friction, 0.005, 0.0001], **kw,
    )  # fmt: skip


def broom_grasp_z(config) -> float:
    """Grasp point height above the broom's bottom: 25 mm below the handle's top."""
    return 2 * config.broom_head_half[2] + 2 * config.broom_handle_half[2] - 0.025


def _add_broom(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> None:
    """Broom body: frame at the bottom centre of the head, head long axis along its x."""
    bits = robot.BITS
    hx, hy, hz = config.broom_head_half
    kx, ky, kz = config.broom_handle_half
    head_mass, handle_mass = config.broom_mass
    cx, cy = scene.WORKSPACE_CENTER  # spec poses apart; reset places the objects
    broom = spec.worldbody.add_body(name=BROOM, pos=[cx, cy - 0.2, scene.TABLE_TOP_Z])
    broom.add_freejoint(name=f"{BROOM}_joint")
    # The head touches dirt (TOOL_BIT), the table and the floor; its friction (priority over
    # the dirt's) is what the dirt feels on the face.
    _box(broom, "broom_head", (0, 0, hz), (hx, hy, hz), (0.15, 0.45, 0.75, 1.0), TOOL_BIT,
         bits.support, head_mass, config.broom_head_friction, priority=2)  # fmt: skip
    _box(broom, "broom_handle", (0, 0, 2 * hz + kz), (kx, ky, kz), (0.7, 0.55, 0.3, 1.0),
         bits.handle, bits.hand, handle_mass, 1.5)  # fmt: skip


def _add_dustpan(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> None:
    """Dustpan body: frame at the plate's bottom centre, x into the pan (the mouth at -x)."""
    bits = robot.BITS
    px, py = config.pan_half
    t, w, h = config.pan_plate_thickness, config.pan_wall_thickness, config.pan_wall_height
    hs = 0.75 * h  # side walls
    bx, by, bz = config.pan_handle_half
    cx, cy = scene.WORKSPACE_CENTER
    pan = spec.worldbody.add_body(name=PAN, pos=[cx, cy + 0.2, scene.TABLE_TOP_Z])
    pan.add_freejoint(name=f"{PAN}_joint")
    grey = (0.35, 0.38, 0.42, 1.0)
    # name, centre, half sizes, contype, conaffinity, share of the mass, friction. Only the
    # plate rests on the table; plate and walls touch the dirt; the handle only the hands.
    parts = (
        ("pan_plate", (0, 0, t / 2), (px, py, t / 2), TOOL_BIT, bits.support, 0.6, 0.6),
        ("pan_back", (px - w / 2, 0, t + h / 2), (w / 2, py, h / 2), TOOL_BIT, 0, 0.15, 1.0),
        ("pan_left", (0, py - w / 2, t + hs / 2), (px, w / 2, hs / 2), TOOL_BIT, 0, 0.05, 1.0),
        ("pan_right", (0, w / 2 - py, t + hs / 2), (px, w / 2, hs / 2), TOOL_BIT, 0, 0.05, 1.0),
        ("pan_handle", (px + bx, 0, config.pan_handle_z), (bx, by, bz), bits.handle, bits.hand,
         0.15, 1.5),
    )  # fmt: skip
    for name, pos, half, contype, conaffinity, share, friction in parts:
        rgba = (0.2, 0.2, 0.22, 1.0) if name == "pan_handle" else grey
        _box(pan, name, pos, half, rgba, contype, conaffinity, share * config.pan_mass, friction)


def _add_dirt(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> None:
    """Light damped spheres: a pushed particle slides along and stops, never rolls away."""
    r = config.dirt_radius
    cx, cy = scene.WORKSPACE_CENTER
    for i, name in enumerate(DIRT):
        body = spec.worldbody.add_body(name=name, pos=[cx + 0.03 * i, cy, scene.TABLE_TOP_Z + r])
        joint = body.add_freejoint(name=f"{name}_joint")
        joint.damping = [config.dirt_damping, 0.0, 0.0]
        body.add_geom(
            name=f"{name}_geom",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[r, 0, 0],
            mass=config.dirt_mass,
            rgba=[0.3, 0.22, 0.12, 1.0],
            contype=DIRT_BIT,
            conaffinity=robot.BITS.support | TOOL_BIT | DIRT_BIT,
            priority=1,
            friction=[config.dirt_friction, 0.005, 0.0001],
        )


def add_objects(spec: mujoco.MjSpec, config: ml_collections.ConfigDict) -> list[str]:
    _add_broom(spec, config)
    _add_dustpan(spec, config)
    # Each handle touches only the hand meant to hold it (6 -> 3 box-box pairs per handle).
    for tool, other in ((BROOM, "left/"), (PAN, "right/")):
        for part in ("link7", "finger_left", "finger_right"):
            spec.add_exclude(bodyname1=tool, bodyname2=f"{other}{part}")
    _add_dirt(spec, config)
    return [BROOM, PAN, *DIRT]


def dirt_positions(key: jax.Array, config: ml_collections.ConfigDict) -> jax.Array:
    """(5, 2) particle xy in the workspace frame: 5 random cells of a 3 x 3 grid, jittered."""
    k_cells, k_jitter = jax.random.split(key)
    cells = jax.random.permutation(k_cells, 9)[:NUM_DIRT]
    grid = jnp.stack([cells // 3, cells % 3], axis=-1).astype(jnp.float32) - 1.0  # (5, 2)
    # Jitter keeps a 2 mm gap between neighbours.
    slack = 0.5 * config.dirt_cell - config.dirt_radius - 0.001
    jitter = jax.random.uniform(k_jitter, (NUM_DIRT, 2), minval=-slack, maxval=slack)
    return jnp.asarray(config.dirt_center) + grid * config.dirt_cell + jitter


def init(key: jax.Array, config: ml_collections.ConfigDict):
    k_frame, k_broom, k_byaw, k_pan, k_pyaw, k_dirt = jax.random.split(key, 6)
    origin, yaw = common.layout_frame(k_frame, config)
    table = scene.TABLE_TOP_Z

    def jittered(k, nominal, half):
        half = jnp.asarray(half)
        return jnp.asarray(nominal) + jax.random.uniform(k, (2,), minval=-half, maxval=half)

    def world(local_xy, z):
        return jnp.concatenate([origin + common.rotate_xy(local_xy, yaw), jnp.array([z])])

    def spread(k, half):
        return jax.random.uniform(k, (), minval=-half, maxval=half)

    broom_yaw = yaw + spread(k_byaw, config.broom_yaw_range)
    pan_yaw = yaw + jnp.pi / 2 + spread(k_pyaw, config.pan_yaw_range)
    broom = common.free_joint_qpos(
        world(jittered(k_broom, config.broom_local, config.broom_xy_range), table),
        quaternions.yaw_quat_wxyz(broom_yaw),
    )
    pan = common.free_joint_qpos(
        world(jittered(k_pan, config.pan_local, config.pan_xy_range), table),
        quaternions.yaw_quat_wxyz(pan_yaw),
    )
    unit = jnp.array([1.0, 0.0, 0.0, 0.0])
    dirt = [
        common.free_joint_qpos(world(xy, table + config.dirt_radius), unit)
        for xy in dirt_positions(k_dirt, config)
    ]
    return jnp.stack([broom, pan, *dirt]), {"workspace_yaw": yaw}


def inside_pan(config, pan_pose: jax.Array, points: jax.Array) -> jax.Array:
    """(k,) bool: which of ``points`` (k, 3) lie in the dustpan's interior volume.

    Args:
      pan_pose: (7,) dustpan pose [xyz, quat xyzw] (frame at the plate's bottom centre).
    """
    local = (points - pan_pose[:3]) @ quaternions.quat_to_mat_xyzw(
        pan_pose[3:7]
    )  # R^T (p - o), row-wise
    px, py = config.pan_half
    w, r = config.pan_wall_thickness, config.dirt_radius
    in_x = (local[:, 0] >= -px + r) & (local[:, 0] <= px - w)
    in_y = jnp.abs(local[:, 1]) <= py - w
    in_z = (local[:, 2] >= 0.0) & (local[:, 2] <= config.pan_wall_height + r)
    return in_x & in_y & in_z


def success(config, si, data, info, touch) -> jax.Array:
    del si, data, touch
    poses = info["object_pose"]
    return jnp.all(inside_pan(config, poses[1], poses[2:, :3]))


MILESTONE_NAMES = ("broom_grasped", "pan_grasped", "one_dirt_in", "three_dirt_in")


def milestones(config, si, data, info, touch) -> jax.Array:
    """(4,) bool milestones (MILESTONE_NAMES): the right hand holds the broom, the left hand
    the dustpan (grasp weld or pinch on the object); at least one, and at least three, of
    the five particles are inside the dustpan (the success needs all five)."""
    del si, data

    poses = info["object_pose"]
    inside = jnp.sum(inside_pan(config, poses[1], poses[2:, :3]))
    return jnp.stack([
        common.holds(info, touch, 1, 0),
        common.holds(info, touch, 0, 1),
        inside >= 1,
        inside >= 3,
    ])  # fmt: skip


def arc_point(center, e_x, e_y, radius, alpha) -> tuple[jax.Array, jax.Array]:
    """Head centre (..., 2) and head yaw (...) at arc angle ``alpha`` (...).

    The head centre is ``center - radius * (cos a e_y + sin a e_x)``; its long axis is radial.
    The head is symmetric, so of the two radial headings the one nearest to the heading of
    ``-e_y`` (the workspace x axis for an unturned dustpan) is taken.
    """
    alpha = jnp.asarray(alpha)[..., None]
    radial = -(jnp.cos(alpha) * e_y + jnp.sin(alpha) * e_x)
    yaw = jnp.arctan2(radial[..., 1], radial[..., 0])
    ref = jnp.arctan2(-e_y[1], -e_y[0])
    yaw = ref + jnp.mod(yaw - ref + jnp.pi / 2, jnp.pi) - jnp.pi / 2
    return center + radius * radial, yaw


def arc_sweep(center, e_x, e_y, radius, alpha0, steps, z) -> jax.Array:
    """Closed broom-hand poses of the curved sweep, (steps, 8).

    The arc angle goes from ``alpha0`` to 0 on a smoothstep timing (see `arc_point`); with the
    head's long axis radial, every point of its face moves along its own circle, normal to the
    face, so dirt in front of it is pushed straight ahead. At angle 0 the head centre is
    ``center - radius e_y`` moving along ``e_x``.

    Args:
      center, e_x, e_y: (2,) pivot and the dustpan's axes; radius, alpha0, z: ().
    """
    t = jnp.arange(1, steps + 1, dtype=jnp.float32) / steps
    xy, yaw = arc_point(center, e_x, e_y, radius, alpha0 * (1.0 - common.smoothstep(t)))
    quat = jax.vmap(common.down_quat)(yaw)
    return jnp.concatenate([xy, jnp.full((steps, 1), z), quat, jnp.zeros((steps, 1))], axis=-1)


def expert(config, si, state) -> jax.Array:
    del si
    poses = state.info["object_pose"]
    broom, pan, dirt = poses[0], poses[1], poses[2:, :2]
    table = scene.TABLE_TOP_Z
    grasp_z = broom_grasp_z(config)
    pan_yaw = quaternions.yaw_of_xyzw(pan[3:7])
    e_x = jnp.stack([jnp.cos(pan_yaw), jnp.sin(pan_yaw)])  # into the pan
    e_y = jnp.stack([-jnp.sin(pan_yaw), jnp.cos(pan_yaw)])
    hy = config.broom_head_half[1]
    r = config.dirt_radius
    # Head centre at the end of the arc: its face one particle diameter short of the lip.
    lip = pan[:2] - config.pan_half[0] * e_x
    end = lip - (hy + 2 * r + 0.004) * e_x
    radius = config.sweep_radius
    center = end + radius * e_y
    # Start angle: behind the particle that is furthest along the arc, by the head's half depth
    # plus a particle and a margin at that particle's radius.
    rel = dirt - center  # (5, 2)
    dist = jnp.linalg.norm(rel, axis=-1)
    angle = jnp.arctan2(-jnp.sum(rel * e_x, -1), -jnp.sum(rel * e_y, -1))
    alpha0 = jnp.max(angle + (hy + r + 0.02) / dist)
    alpha0 = jnp.clip(alpha0, 0.3, config.expert_max_arc)

    z_sweep = table + config.expert_head_clearance + grasp_z
    z_carry = table + config.expert_carry_height + grasp_z
    sweep = arc_sweep(center, e_x, e_y, radius, alpha0, 25, z_sweep)  # (25, 8)
    start_xy, start_yaw = arc_point(center, e_x, e_y, radius, alpha0)

    # The right hand's x axis goes along the head's long axis; the grasp weld keeps that, so
    # the hand yaw is the head yaw throughout (the handle is square: any yaw pinches it).
    broom_yaw = quaternions.yaw_of_xyzw(broom[3:7])
    right_q = common.down_quat(broom_yaw)
    b = broom[:3]

    def right(xy, z, quat, openness):
        return common.arm_pose(jnp.concatenate([xy, jnp.reshape(z, (1,))]), quat, openness)

    r_over = right(b[:2], b[2] + grasp_z + 0.10, right_q, 1.0)
    r_at = right(b[:2], b[2] + grasp_z, right_q, 1.0)
    r_closed = right(b[:2], b[2] + grasp_z, right_q, 0.0)
    r_lifted = right(b[:2], z_carry, right_q, 0.0)
    q0 = common.down_quat(start_yaw)
    r_behind = right(start_xy, z_carry, q0, 0.0)
    r_down = right(start_xy, z_sweep, q0, 0.0)
    end_q = sweep[-1, 3:7]
    pushed_xy = end + config.expert_push_in * e_x
    r_pushed = right(pushed_xy, z_sweep + 0.004, end_q, 0.0)
    r_out = right(pushed_xy - 0.01 * e_x, z_sweep + 0.10, end_q, 0.0)

    # Left hand across the dustpan's handle bar (fingers along the pan's y axis).
    bar_x = config.pan_half[0] + config.pan_handle_half[0] + 0.01
    bar = pan[:3] + jnp.concatenate([bar_x * e_x, jnp.array([config.pan_handle_z])])
    left_q = common.down_quat(pan_yaw - jnp.pi)
    l_over = common.arm_pose(bar + jnp.array([0.0, 0.0, 0.10]), left_q, 1.0)
    l_at = common.arm_pose(bar, left_q, 1.0)
    l_closed = common.arm_pose(bar, left_q, 0.0)

    def both(left, right_pose):
        return jnp.stack([left, right_pose])

    before = common.waypoint_plan(
        [
            state.obs["proprio"],
            both(l_over, r_over),
            both(l_at, r_at),
            both(l_closed, r_closed),
            both(l_closed, r_lifted),
            both(l_closed, r_behind),
            both(l_closed, r_down),
        ],
        steps=[20, 10, 5, 6, 15, 5],
        arcs=[0.0, 0.0, 0.0, 0.0, 0.03, 0.0],
    )
    arc = jnp.stack([jnp.broadcast_to(l_closed, sweep.shape), sweep], axis=1)
    after = common.waypoint_plan(
        [both(l_closed, sweep[-1]), both(l_closed, r_pushed), both(l_closed, r_out)],
        steps=[10, 10],
    )
    return jnp.concatenate([before, arc, after], axis=0)


TASK = base.TaskDef(
    name=NAME,
    instructions=INSTRUCTIONS,
    default_config=default_config,
    add_objects=add_objects,
    init=init,
    success=success,
    expert=expert,
    tracked_object=0,
    size_keys=("broom_head_half", "broom_handle_half"),
    milestone_names=MILESTONE_NAMES,
    milestones=milestones,
)
