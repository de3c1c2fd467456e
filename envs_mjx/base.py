"""The env API: `State`, the generic bimanual env built from a task definition, and wrappers.

An env is a frozen dataclass of static things (models, indices, config) and three pure
functions: ``reset(key) -> State``, ``step(state, action) -> State`` and
``expert_plan(state) -> (max_episode_steps, 2, 8)``. Nothing in it mutates; batching is
``jax.vmap`` (see `vmap_env`), episode limits are a wrapper (`episode_limit`).

Those functions are this module's `reset`, `step`, `step_without_cloud`, `with_cloud`,
`observe` and `expert_plan`, each taking an `EnvContext` first: the static pieces of one env
(models, scene indices, config, camera rays, ...), which `make_env` builds once and binds with
``functools.partial``.

One control step (``control_dt``) is:
  1. clamp the action (target grasp-point poses + openness) to the reachable box;
  2. update the grasp welds from the contacts of the current state and the commanded openness
     (RLBench-style attach: a closed gripper touching an object gets welded to it at the
     current relative pose; opening the gripper releases it);
  3. ``substeps`` physics steps (``lax.scan`` of ``mjx.step``) while the mocap targets move
     linearly from the previous target to the new one, so the hands follow a smooth path;
  4. observations (ray-cast point cloud, proprioception), object poses, success.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import camera, quaternions, raycast, robot, scene, variants

# Contacts closer than this count as touching (m); MJX keeps every candidate pair with its
# signed distance, so "in contact" is a threshold on that distance.
TOUCH_DIST = 0.002
# Slack (m) on "the contact point lies between the finger pads" for pinch grasps.
PINCH_TOLERANCE = 0.004
# The ray-cast entries of an observation (the rest is proprioception).
CLOUD_KEYS = ("points", "colors", "segment")


@flax.struct.dataclass
class State:
    """Env state (a pytree). Shapes are unbatched; ``vmap_env`` adds a leading batch axis."""

    data: mjx.Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class TaskDef(NamedTuple):
    """What a task contributes to the generic env (each task module exports one as TASK).

    Attributes:
      name: registry name.
      instructions: language instruction strings; ``info["instruction"]`` indexes them.
      default_config: () -> ConfigDict with the common keys of ``common_config`` plus the
        task's own.
      add_objects: (spec, config) -> object body names, in ``info["object_pose"]`` order.
        An object is a world child with a free joint (a loose object) or, for articulated
        objects, a moving part without one (a drawer on a slide joint under a fixed or mocap
        cabinet); see `scene.build_scene`. ``object_pose`` is the 6D pose of each object body
        (a drawer's pose is the drawer body's, which moves along its slide); a child body
        that is not an object (a laptop's lid) belongs to its nearest object ancestor for
        segmentation and contacts, and grasp welds attach to the object bodies.
      init: (key, config) -> (object_qpos (n_free, 7) [xyz, wxyz] for the objects with a free
        joint, in object order (n_free = n when all are loose), extra_info dict of arrays).
      success: (config, scene_info, data, info, touch) -> () bool, where ``touch`` is the
        dict returned by `contact_summary`.
      expert: (config, scene_info, state) -> (T, 2, 8) plan, T <= max_episode_steps.
      tracked_object: index of the object carrying the pointflow labels.
      mocap: optional (config, info) -> (pos (k, 3), quat wxyz (k, 4)) placing the task's own
        mocap bodies (markers such as a target area, a cabinet), in increasing mocap index
        order.
      joint_qpos: optional (config, info) -> {joint name: () qpos} setting the task's hinge /
        slide joints at reset (``SceneInfo.task_joint_names``: drawer slides, a lid hinge);
        ``info`` holds init's extra_info, so randomness comes from init's key. Joints it
        does not name start at their reference position (qpos0).
      size_keys: config keys holding the size of the tracked object (floats or float
        tuples), scaled by the ``unseen_size`` variant (`envs_mjx.variants`).
      milestone_names: the task's milestones, in the order a successful episode reaches them
        (e.g. handover: the giver grasps, the cube is lifted, the receiver grasps).
      milestones: optional (config, scene_info, data, info, touch) -> (S,) bool, S =
        len(milestone_names): which milestones hold in ``data``; reported as
        ``metrics["milestones"]`` so an evaluation can tell how far a failing policy gets.
    """

    name: str
    instructions: tuple[str, ...]
    default_config: Callable[[], ml_collections.ConfigDict]
    add_objects: Callable
    init: Callable
    success: Callable
    expert: Callable
    tracked_object: int = 0
    mocap: Callable | None = None
    joint_qpos: Callable | None = None
    size_keys: tuple[str, ...] = ()
    milestone_names: tuple[str, ...] = ()
    milestones: Callable | None = None


def common_config() -> ml_collections.ConfigDict:
    """Env settings shared by all tasks (tasks add their own keys on top)."""
    c = ml_collections.ConfigDict()
    c.control_dt = 0.1  # s per action (10 Hz)
    c.physics_dt = 0.005  # s per physics step
    c.solver_iterations = 6
    c.ls_iterations = 8
    # MJX constraint rows for at most this many contacts (the most penetrating; 0: one per
    # candidate contact, e.g. 122 slots in lift_tray of which its expert uses <= 24).
    c.max_contact_points = 0
    # MJX broad phase: each collision function on at most this many geom pairs (the nearest
    # by bounding sphere; 0: all candidate pairs, e.g. 19 box-box pairs in lift_tray).
    c.max_geom_pairs = 0
    c.max_episode_steps = 100
    c.num_points = 2048
    c.camera_width = 48
    c.camera_height = 48
    # Ray caster of the cameras: "raycast" (envs_mjx.raycast) or "mjx" (one mjx.ray per ray).
    c.ray_caster = "raycast"
    c.crop_lo = scene.CROP_LO
    c.crop_hi = scene.CROP_HI
    # Grasp welds: "pinch" needs the object touching both fingers of the closed hand,
    # "contact" any part of the closed hand (two-handed squeezes of large objects).
    c.grasp_mode = "pinch"
    c.friction_grasp_only = False
    # Random workspace yaw (rad, uniform in +-) and xy offset (m, uniform in +-) of the layout.
    c.workspace_yaw = float(np.pi / 16)
    c.workspace_offset = 0.03
    # Generalisation variant (envs_mjx.variants): unseen object, lighting, distractors.
    c.variant = variants.DEFAULT
    return c


@dataclasses.dataclass(frozen=True, eq=False)
class Env:
    """A bimanual env: static description plus pure reset / step / expert_plan functions.

    ``observe(data, key) -> obs`` is the observation ``step`` ends with (cameras, point
    cloud, proprio) on its own, for benchmarks and tools; None for envs without cameras.

    Rendering the point cloud is most of a step's cost on CPU, and a closed-loop policy
    reads it only when it re-plans. ``step_without_cloud(state, action)`` is ``step``
    with the cloud entries of ``obs`` (``CLOUD_KEYS``) carried over unchanged from
    ``state`` (the rest of ``obs``, ``info``, metrics are fresh), and
    ``with_cloud(state)`` renders them for the state's own data and observation key
    (``info["obs_key"]``). So ``with_cloud(step_without_cloud(s, a))`` equals
    ``step(s, a)``: same physics, same key, same cloud.
    """

    name: str
    config: ml_collections.ConfigDict
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    scene: scene.SceneInfo
    instructions: tuple[str, ...]
    n_objects: int
    tracked_object: int
    action_shape: tuple[int, int]
    control_dt: float
    max_episode_steps: int
    substeps: int
    cameras: tuple[camera.CameraSpec, ...]
    reset: Callable[[jax.Array], State]
    step: Callable[[State, jax.Array], State]
    expert_plan: Callable[[State], jax.Array]
    observe: Callable[[mjx.Data, jax.Array], dict] | None = None
    step_without_cloud: Callable[[State, jax.Array], State] | None = None
    with_cloud: Callable[[State], State] | None = None
    milestone_names: tuple[str, ...] = ()  # the names of metrics["milestones"] (TaskDef.milestones)


# ---------------------------------------------------------------------------------------------
# Small pure pieces.


def object_poses(si: scene.SceneInfo, data: mjx.Data) -> jax.Array:
    """(n_obj, 7) [x, y, z, qx, qy, qz, qw] of every task object's body (world frame).

    For a moving part of an articulated object (a drawer) this is the part's own body pose.
    """
    pos = data.xpos[si.object_body]
    quat = quaternions.wxyz_to_xyzw(data.xquat[si.object_body])
    return jnp.concatenate([pos, quat], axis=-1)


def mocap_parents(m: mujoco.MjModel) -> np.ndarray:
    """(k,) ids of the mocap bodies that have child bodies (a cabinet carrying drawers)."""
    parents = set(int(p) for p in m.body_parentid[1:])
    return np.array([b for b in range(1, m.nbody) if m.body_mocapid[b] >= 0 and b in parents])


def carry_mocap_children(model: mjx.Model, data: mjx.Data, bodies: np.ndarray) -> mjx.Model:
    """``model`` with the mocap pose of each body in ``bodies`` as its model pose.

    MJX's kinematics places a body's children from the parent's model pose
    (``body_pos``/``body_quat``) and only then overwrites the mocap bodies' own poses, so
    the children of a mocap body would stay at the spec pose. Writing the mocap pose into the
    model (per env under ``vmap``, like the grasp welds' ``eq_data``) makes them follow.
    """
    if bodies.size == 0:
        return model
    mocap = model.body_mocapid[bodies]
    return model.replace(
        body_pos=model.body_pos.at[bodies].set(data.mocap_pos[mocap]),
        body_quat=model.body_quat.at[bodies].set(data.mocap_quat[mocap]),
    )


def proprio(si: scene.SceneInfo, data: mjx.Data) -> jax.Array:
    """(2, 8) per arm grasp point [xyz, quat xyzw, openness in [0, 1]]."""
    pos = data.site_xpos[si.tcp_site]
    quat = quaternions.wxyz_to_xyzw(quaternions.mat_to_quat_wxyz(data.site_xmat[si.tcp_site]))
    opening = data.qpos[si.arm_qpos_adr[:, 7]] / robot.FINGER_TRAVEL
    return jnp.concatenate([pos, quat, jnp.clip(opening, 0.0, 1.0)[:, None]], axis=-1)


@dataclasses.dataclass(frozen=True)
class GeomRoles:
    """Static per-geom lookup tables (numpy, (ngeom,) int32) used to read MJX contacts.

    Attributes:
      arm: 0 / 1 for the palm and finger geoms of the left / right hand, else -1.
      finger: 0 / 1 for the left / right finger geom of either hand, else -1.
      obj: index of the task object a geom belongs to, else -1.
      table: geom id of the table-top plane.
    """

    arm: np.ndarray
    finger: np.ndarray
    obj: np.ndarray
    table: int


def geom_roles(m: mujoco.MjModel, si: scene.SceneInfo) -> GeomRoles:
    """Builds the per-geom role tables of a compiled scene."""
    arm = np.full(m.ngeom, -1, np.int32)
    finger = np.full(m.ngeom, -1, np.int32)
    for a in range(2):
        arm[si.hand_geoms[a]] = a
        finger[si.hand_geoms[a, 1:]] = (0, 1)
    seg = si.geom_segment
    offset = scene.OBJECT_SEGMENT_OFFSET
    obj = np.where(seg >= offset, seg - offset, -1).astype(np.int32)
    return GeomRoles(arm=arm, finger=finger, obj=obj, table=int(si.table_geom))


def contact_summary(si: scene.SceneInfo, roles: GeomRoles, data: mjx.Data) -> dict:
    """Who touches what in ``data`` (signed contact distance below TOUCH_DIST).

    MJX keeps one slot per candidate geom pair; the slots' geom ids are read from the data
    (they are constants of the model, filled in by the collision pass). A finger contact is
    "inside" when the contact point lies between the two pads, i.e. its offset from the grasp
    point along the finger slide axis is within the current half opening: a closed hand
    pushing an object with the outside of its fingers is not pinching it.

    Returns:
      dict with hand (2, n) bool (any hand geom touches object j), pinch (2, n) bool (object j
      touches the inner side of both fingers of hand i) and table_contacts () float32
      (hand geoms touching the table-top plane).
    """
    n = si.n_objects
    contact = data._impl.contact
    g1, g2 = contact.geom1, contact.geom2
    valid = (g1 >= 0) & (g2 >= 0)
    touching = valid & (contact.dist < TOUCH_DIST)  # (ncon,)
    arm_t, finger_t, obj_t = (jnp.asarray(t) for t in (roles.arm, roles.finger, roles.obj))
    g1, g2 = jnp.maximum(g1, 0), jnp.maximum(g2, 0)
    arms = jnp.arange(2)[:, None, None]  # (2, 1, 1)
    objs = jnp.arange(n)[None, :, None]  # (1, n, 1)
    fingers = jnp.arange(2)[:, None, None, None]  # (2, 1, 1, 1)

    # Offset of every contact point along each hand's finger axis: (2, ncon).
    tcp = data.site_xpos[si.tcp_site]  # (2, 3)
    slide_axis = data.site_xmat[si.tcp_site][:, :, 1]  # (2, 3) hand y axis
    lateral = jnp.einsum("ak,ack->ac", slide_axis, contact.pos[None] - tcp[:, None])
    half_open = data.qpos[si.arm_qpos_adr[:, 7]]  # (2,)
    inside = jnp.abs(lateral) <= half_open[:, None] + PINCH_TOLERANCE  # (2, ncon)

    def pair(ga, gb):
        """(2, n, ncon) hand-object slot mask and (2, 2, n, ncon) finger-object mask."""
        hand = (arm_t[ga] == arms) & (obj_t[gb] == objs)
        return hand, hand[None] & (finger_t[ga] == fingers)

    hand_a, finger_a = pair(g1, g2)
    hand_b, finger_b = pair(g2, g1)
    hand = jnp.any((hand_a | hand_b) & touching, axis=-1)
    finger_in = (finger_a | finger_b) & (touching & inside[:, None, :])[None]
    finger = jnp.any(finger_in, axis=-1)  # (2 fingers, 2 arms, n)
    on_table = ((arm_t[g1] >= 0) & (g2 == roles.table)) | ((arm_t[g2] >= 0) & (g1 == roles.table))
    return {
        "hand": hand,
        "pinch": finger[0] & finger[1],
        "table_contacts": jnp.sum(on_table & touching).astype(jnp.float32),
    }


def grasp_weld_rows(si: scene.SceneInfo, data: mjx.Data) -> jax.Array:
    """eq_data rows that weld each hand to each object at their current relative pose.

    MJX's weld residual is ``x1 + R1 @ data[3:6] - (x2 + R2 @ data[0:3])`` for position and
    the axis part of ``conj(q2) q1 data[6:10]`` for rotation (body 1 = hand, body 2 = object),
    so anchor 0 on the object, the object origin in hand coordinates and
    ``relpose = conj(q1) q2`` make the current configuration exactly satisfied.

    Returns:
      (2, n, neq_data) rows.
    """
    nd = mujoco.mjNEQDATA
    p_h = data.xpos[si.hand_body][:, None]  # (2, 1, 3)
    r_h = data.xmat[si.hand_body][:, None]  # (2, 1, 3, 3)
    q_h = data.xquat[si.hand_body][:, None]  # (2, 1, 4)
    p_o = data.xpos[si.object_body][None]  # (1, n, 3)
    q_o = data.xquat[si.object_body][None]
    anchor = jnp.einsum("...ji,...j->...i", r_h, p_o - p_h)  # R_h^T (p_o - p_h)
    relpose = quaternions.quat_mul_wxyz(quaternions.quat_conj_wxyz(q_h), q_o)
    shape = anchor.shape[:2]
    return jnp.concatenate(
        [
            jnp.zeros(shape + (3,)),
            anchor,
            relpose,
            jnp.ones(shape + (1,)),
            jnp.zeros(shape + (nd - 11,)),
        ],
        axis=-1,
    )


def update_grasp(
    si: scene.SceneInfo,
    data: mjx.Data,
    touch: dict,
    grasp: jax.Array,
    rows: jax.Array,
    closed: jax.Array,
    mode: str,
) -> tuple[jax.Array, jax.Array]:
    """New grasp state and weld rows.

    A weld stays on while its gripper stays commanded closed; a new one starts when a closed
    gripper touches an object (both fingers in "pinch" mode, any hand geom in "contact" mode)
    and is frozen at the relative pose of that moment.

    Args:
      grasp: (2, n) bool current welds; rows: (2, n, neq_data) their eq_data.
      closed: (2,) bool commanded closed (openness < 0.5).

    Returns:
      grasp (2, n) bool, rows (2, n, neq_data).
    """
    touching = touch["pinch"] if mode == "pinch" else touch["hand"]
    new_grasp = closed[:, None] & (grasp | touching)
    starting = new_grasp & ~grasp
    rows = jnp.where(starting[..., None], grasp_weld_rows(si, data), rows)
    return new_grasp, rows


# ---------------------------------------------------------------------------------------------
# The generic env.


def _check_config(config: ml_collections.ConfigDict) -> int:
    """Validates timing / observation settings; returns the number of physics substeps."""
    ratio = config.control_dt / config.physics_dt
    substeps = int(round(ratio))
    if substeps < 1 or abs(ratio - substeps) > 1e-6:
        raise ValueError(
            "control_dt must be a positive integer multiple of physics_dt, got "
            f"control_dt={config.control_dt}, physics_dt={config.physics_dt}"
        )
    if config.ray_caster not in raycast.CASTERS:
        raise ValueError(f"ray_caster must be one of {raycast.CASTERS}, got {config.ray_caster!r}")
    if config.grasp_mode not in ("pinch", "contact"):
        raise ValueError(f"grasp_mode must be 'pinch' or 'contact', got {config.grasp_mode!r}")
    if not 1 <= config.num_points <= 16384:
        raise ValueError(f"num_points must be in [1, 16384], got {config.num_points}")
    for name in ("crop_lo", "crop_hi"):
        if len(tuple(config[name])) != 3:
            raise ValueError(f"{name} must have 3 entries, got {config[name]!r}")
    if config.max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {config.max_episode_steps}")
    return substeps


@dataclasses.dataclass(frozen=True, eq=False)
class EnvContext:
    """The static pieces of one env that reset / step / observe read, built once by `make_env`.

    Nothing in it changes after construction; the env's functions are the module-level
    functions below with a context bound as their first argument.

    Attributes:
      task: the task definition.
      config: the locked env config (sizes already scaled by the variant).
      variant: the generalisation variant (`envs_mjx.variants`).
      mj_model: the compiled scene (C MuJoCo).
      mjx_model: the same on the device.
      si: the scene's indices (`scene.SceneInfo`).
      roles: per-geom role tables for reading contacts (`geom_roles`).
      substeps: physics steps per control step.
      distractor_ids: (k,) mocap ids of the variant's distractors.
      task_mocap_ids: (m,) mocap ids of the task's own mocap bodies (placed by ``task.mocap``).
      carriers: mocap bodies carrying child bodies (`mocap_parents`).
      cameras: the cameras of the observation.
      ray_origins, ray_dirs: their rays (`camera.stack_rays`).
      reach_lo, reach_hi: (2, 3) reachable box per arm, the action clamp.
      crop_lo, crop_hi: (3,) point-cloud crop box.
    """

    task: TaskDef
    config: ml_collections.ConfigDict
    variant: variants.Variant
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    si: scene.SceneInfo
    roles: GeomRoles
    substeps: int
    distractor_ids: np.ndarray
    task_mocap_ids: np.ndarray
    carriers: np.ndarray
    cameras: tuple[camera.CameraSpec, ...]
    ray_origins: jax.Array
    ray_dirs: jax.Array
    reach_lo: jax.Array
    reach_hi: jax.Array
    crop_lo: tuple[float, float, float]
    crop_hi: tuple[float, float, float]


def make_context(task: TaskDef, config: ml_collections.ConfigDict) -> EnvContext:
    """Compiles the scene of ``task`` under ``config`` (variant applied) into its context."""
    variant = variants.get(config.get("variant", variants.DEFAULT))
    config = variants.scaled_config(config, task.size_keys, variant)
    config.lock()
    substeps = _check_config(config)

    def add_objects(spec):
        names = task.add_objects(spec, config)
        variants.add_distractors(spec, variant.num_distractors)
        return names

    mj_model, si = scene.build_scene(
        add_objects,
        timestep=config.physics_dt,
        solver_iterations=config.solver_iterations,
        ls_iterations=config.ls_iterations,
        max_contact_points=config.max_contact_points,
        max_geom_pairs=config.max_geom_pairs,
    )
    if variant.object_rgb is not None:
        segment_id = scene.OBJECT_SEGMENT_OFFSET + task.tracked_object
        variants.recolor(mj_model, si.geom_segment, segment_id, variant.object_rgb)
    mjx_model = mjx.put_model(mj_model)
    distractor_ids = np.array(
        [
            mj_model.body_mocapid[mj_model.body(f"{variants.DISTRACTOR_PREFIX}{i}").id]
            for i in range(variant.num_distractors)
        ],
        dtype=np.int64,
    )
    task_mocap_ids = np.setdiff1d(
        np.arange(mj_model.nmocap), np.concatenate([si.mocap_id, distractor_ids])
    )
    if task_mocap_ids.size and task.mocap is None:
        raise ValueError(f"task {task.name!r} adds mocap bodies but defines no mocap placement")
    cams = scene.default_cameras(config.camera_width, config.camera_height)
    ray_origins, ray_dirs = camera.stack_rays(cams)
    return EnvContext(
        task=task,
        config=config,
        variant=variant,
        mj_model=mj_model,
        mjx_model=mjx_model,
        si=si,
        roles=geom_roles(mj_model, si),
        substeps=substeps,
        distractor_ids=distractor_ids,
        task_mocap_ids=task_mocap_ids,
        carriers=mocap_parents(mj_model),
        cameras=cams,
        ray_origins=ray_origins,
        ray_dirs=ray_dirs,
        reach_lo=jnp.asarray(si.reach_lo),
        reach_hi=jnp.asarray(si.reach_hi),
        crop_lo=tuple(config.crop_lo),
        crop_hi=tuple(config.crop_hi),
    )


# ---------------------------------------------------------------------------------------------
# Observation and success.


def observe_cloud(ctx: EnvContext, data: mjx.Data, key: jax.Array) -> dict:
    """The ray-cast part of the observation: ``points``, ``colors``, ``segment`` (CLOUD_KEYS).

    ``key`` (the state's ``info["obs_key"]``) draws the point subsample; its fold 1 draws the
    lighting of the brightness / flicker variants.
    """
    variant = ctx.variant
    light = {}
    if variant.brightness != 1.0 or variant.flicker is not None:
        light["brightness"] = variants.brightness(variant, jax.random.fold_in(key, 1))
    cloud = camera.point_cloud(
        ctx.mjx_model,
        data,
        ctx.ray_origins,
        ctx.ray_dirs,
        key,
        num_points=ctx.config.num_points,
        crop_lo=ctx.crop_lo,
        crop_hi=ctx.crop_hi,
        geom_segment=ctx.si.geom_segment,
        caster=ctx.config.ray_caster,
        **light,
    )
    return {name: cloud[name] for name in CLOUD_KEYS}


def observe_body(ctx: EnvContext, data: mjx.Data) -> dict:
    """The cheap part of the observation: hand poses, joint positions and velocities."""
    si = ctx.si
    return {
        "proprio": proprio(si, data),
        "joint_pos": data.qpos[si.arm_qpos_adr.reshape(-1)],
        "joint_vel": data.qvel[si.arm_dof_adr.reshape(-1)],
    }


def observe(ctx: EnvContext, data: mjx.Data, key: jax.Array) -> dict:
    """The whole observation of ``data`` (cloud drawn with ``key``, then the body part)."""
    return {**observe_cloud(ctx, data, key), **observe_body(ctx, data)}


def with_cloud(ctx: EnvContext, state: State) -> State:
    """``state`` with its cloud entries rendered for its own data and ``info["obs_key"]``."""
    return state.replace(obs={**state.obs, **observe_cloud(ctx, state.data, state.info["obs_key"])})


def evaluate(ctx: EnvContext, data: mjx.Data, info: dict) -> tuple[dict, jax.Array]:
    """Success of the task in ``data`` and the metrics (``success``, ``table_contacts``, and
    ``milestones`` (S,) float32 for a task with milestones, `TaskDef.milestones`)."""
    touch = contact_summary(ctx.si, ctx.roles, data)
    success = ctx.task.success(ctx.config, ctx.si, data, info, touch)
    metrics = {
        "success": success.astype(jnp.float32),
        "table_contacts": touch["table_contacts"],
    }
    if ctx.task.milestones is not None:
        milestones = ctx.task.milestones(ctx.config, ctx.si, data, info, touch)
        shape = (len(ctx.task.milestone_names),)
        metrics["milestones"] = jnp.asarray(milestones, jnp.float32).reshape(shape)
    return metrics, success


# ---------------------------------------------------------------------------------------------
# Reset.


def initial_qpos(ctx: EnvContext, object_qpos: jax.Array, extra: dict) -> jax.Array:
    """(nq,) home posture with the task's free objects and task joints placed.

    Args:
      object_qpos: (n_free, 7) [xyz, wxyz] from ``task.init``, in object order.
      extra: init's extra info, read by ``task.joint_qpos``.
    """
    task, si = ctx.task, ctx.si
    qpos = jnp.asarray(si.home_qpos, jnp.float32)
    free = si.free_objects
    if object_qpos.shape != (free.size, 7):
        raise ValueError(
            f"task {task.name!r}: init must return ({free.size}, 7) qpos for its free "
            f"objects, got {object_qpos.shape}"
        )
    for row, j in enumerate(free):  # static loop over a handful of objects
        adr = int(si.object_qpos_adr[j])
        qpos = qpos.at[adr : adr + 7].set(object_qpos[row])
    if task.joint_qpos is not None:
        for name, value in task.joint_qpos(ctx.config, extra).items():
            if name not in si.task_joint_names:
                raise ValueError(
                    f"task {task.name!r}: joint_qpos names {name!r}, not one of its "
                    f"joints {si.task_joint_names}"
                )
            adr = int(si.task_joint_qpos_adr[si.task_joint_names.index(name)])
            qpos = qpos.at[adr].set(value)
    return qpos


def initial_mocap(ctx: EnvContext, key: jax.Array, extra: dict) -> tuple[jax.Array, jax.Array]:
    """Mocap poses at reset: (nmocap, 3) positions and (nmocap, 4) wxyz quaternions.

    The arms' targets sit at the home grasp poses, the task's mocap bodies where
    ``task.mocap`` puts them, the distractors at random resting poses drawn from
    ``fold_in(key, 0xD157)`` (``key`` is the reset key).
    """
    si, nmocap = ctx.si, ctx.mj_model.nmocap
    mocap_pos = jnp.zeros((nmocap, 3)).at[si.mocap_id].set(si.home_tcp_pos)
    mocap_quat = (
        jnp.zeros((nmocap, 4))
        .at[si.mocap_id]
        .set(quaternions.xyzw_to_wxyz(jnp.asarray(si.home_tcp_quat, jnp.float32)))
    )
    if ctx.task_mocap_ids.size:
        pos, quat = ctx.task.mocap(ctx.config, extra)
        mocap_pos = mocap_pos.at[ctx.task_mocap_ids].set(pos)
        mocap_quat = mocap_quat.at[ctx.task_mocap_ids].set(quat)
    if ctx.distractor_ids.size:
        # A key of its own (not a 5th split) keeps the other variants' draws unchanged.
        pos, quat = variants.distractor_poses(
            jax.random.fold_in(key, 0xD157), ctx.variant.num_distractors
        )
        mocap_pos = mocap_pos.at[ctx.distractor_ids].set(pos)
        mocap_quat = mocap_quat.at[ctx.distractor_ids].set(quat)
    return mocap_pos, mocap_quat


def reset(ctx: EnvContext, key: jax.Array) -> State:
    """A fresh episode: the task's random layout, arms at home, open grippers, no welds.

    ``key`` is split into the task's init key, the instruction key, the first observation
    key (``info["obs_key"]``) and the key the steps go on with (``info["key"]``).
    """
    task, si, mj_model = ctx.task, ctx.si, ctx.mj_model
    init_key, instr_key, obs_key, next_key = jax.random.split(key, 4)
    object_qpos, extra = task.init(init_key, ctx.config)
    qpos = initial_qpos(ctx, object_qpos, extra)
    mocap_pos, mocap_quat = initial_mocap(ctx, key, extra)
    data = mjx.make_data(ctx.mjx_model).replace(
        qpos=qpos,
        mocap_pos=mocap_pos,
        mocap_quat=mocap_quat,
        ctrl=jnp.zeros((mj_model.nu,)).at[si.finger_actuator].set(robot.FINGER_TRAVEL),
    )
    # Poses and contacts are all a reset needs (observations, success); mjx.step recomputes
    # everything else from qpos/qvel, and skipping the full forward halves reset's compile.
    model = carry_mocap_children(ctx.mjx_model, data, ctx.carriers)
    data = mjx.collision(model, mjx.kinematics(model, data))
    info = {
        "object_pose": object_poses(si, data),
        "instruction": jax.random.randint(instr_key, (), 0, len(task.instructions)),
        "step": jnp.int32(0),
        "grasp": jnp.zeros((2, si.n_objects), bool),
        "grasp_eq_data": jnp.asarray(mj_model.eq_data[si.grasp_eq], jnp.float32),
        "key": next_key,
        "obs_key": obs_key,
        **extra,
    }
    metrics, success = evaluate(ctx, data, info)
    return State(
        data=data,
        obs=observe(ctx, data, obs_key),
        reward=success.astype(jnp.float32),
        done=success,
        metrics=metrics,
        info=info,
    )


# ---------------------------------------------------------------------------------------------
# Step.


def grip(
    ctx: EnvContext, data: mjx.Data, info: dict, target: jax.Array
) -> tuple[mjx.Model, mjx.Data, jax.Array, jax.Array]:
    """Grasp welds and finger command of one step, from the contacts of the current state.

    Args:
      data, info: the current state's.
      target: (2, 8) clamped action; openness below 0.5 commands a closed gripper.

    Returns:
      model: ``ctx.mjx_model`` with the weld rows in ``eq_data`` and the mocap carriers'
        children placed (`carry_mocap_children`); data: with the welds' ``eq_active`` and the
        finger ``ctrl``; grasp (2, n) bool and rows (2, n, neq_data), the new welds.
    """
    si, mjx_model = ctx.si, ctx.mjx_model
    grasp_eq_flat = si.grasp_eq.reshape(-1)
    closed = target[:, 7] < 0.5
    touch = contact_summary(si, ctx.roles, data)
    grasp, rows = update_grasp(
        si, data, touch, info["grasp"], info["grasp_eq_data"], closed, ctx.config.grasp_mode
    )
    if ctx.config.friction_grasp_only:
        grasp = jnp.zeros_like(grasp)
    eq_active = data.eq_active.at[grasp_eq_flat].set(grasp.reshape(-1))
    ctrl = data.ctrl.at[si.finger_actuator].set(robot.finger_ctrl(target[:, 7]))
    data = data.replace(eq_active=eq_active, ctrl=ctrl)
    model = mjx_model.replace(
        eq_data=mjx_model.eq_data.at[grasp_eq_flat].set(rows.reshape(-1, rows.shape[-1]))
    )
    model = carry_mocap_children(model, data, ctx.carriers)
    return model, data, grasp, rows


def physics(ctx: EnvContext, model: mjx.Model, data: mjx.Data, target: jax.Array) -> mjx.Data:
    """Runs the substeps with mocap targets interpolated from the previous target.

    Positions move linearly and orientations by nlerp from the mocap poses in ``data`` to
    ``target`` (2, 8), reaching it at the last substep.
    """
    ids, substeps = ctx.si.mocap_id, ctx.substeps
    pos0, quat0 = data.mocap_pos[ids], data.mocap_quat[ids]
    pos1, quat1 = target[:, :3], quaternions.xyzw_to_wxyz(target[:, 3:7])

    def substep(d, k):
        t = (k + 1.0) / substeps
        d = d.replace(
            mocap_pos=d.mocap_pos.at[ids].set(pos0 + t * (pos1 - pos0)),
            mocap_quat=d.mocap_quat.at[ids].set(quaternions.nlerp_wxyz(quat0, quat1, t)),
        )
        return mjx.step(model, d), None

    data, _ = jax.lax.scan(substep, data, jnp.arange(substeps, dtype=jnp.float32))
    return data


def advance(ctx: EnvContext, state: State, action: jax.Array, render: bool) -> State:
    """One control step (see the module docstring); ``render=False`` keeps the old cloud.

    ``info["key"]`` is split into the next ``info["key"]`` and the new ``info["obs_key"]``,
    which draws the new cloud, so the key is the same whether or not it is rendered now.
    """
    action = jnp.asarray(action, jnp.float32)
    if action.shape != (2, 8):
        raise ValueError(f"action must have shape (2, 8), got {action.shape}")
    target = robot.clamp_action(action, ctx.reach_lo, ctx.reach_hi)
    info = state.info
    model, data, grasp, rows = grip(ctx, state.data, info, target)
    data = physics(ctx, model, data, target)
    key, obs_key = jax.random.split(info["key"])
    info = {
        **info,
        "object_pose": object_poses(ctx.si, data),
        "step": info["step"] + 1,
        "grasp": grasp,
        "grasp_eq_data": rows,
        "key": key,
        "obs_key": obs_key,
    }
    metrics, success = evaluate(ctx, data, info)
    return State(
        data=data,
        obs=observe(ctx, data, obs_key) if render else {**state.obs, **observe_body(ctx, data)},
        reward=success.astype(jnp.float32),
        done=success,
        metrics=metrics,
        info=info,
    )


def step(ctx: EnvContext, state: State, action: jax.Array) -> State:
    """One control step with a fresh observation (``Env.step``)."""
    return advance(ctx, state, action, render=True)


def step_without_cloud(ctx: EnvContext, state: State, action: jax.Array) -> State:
    """`step` with the cloud entries of ``obs`` carried over (``Env.step_without_cloud``)."""
    return advance(ctx, state, action, render=False)


def expert_plan(ctx: EnvContext, state: State) -> jax.Array:
    """The task's scripted plan from ``state``, padded to (max_episode_steps, 2, 8)."""
    plan = ctx.task.expert(ctx.config, ctx.si, state)
    return pad_plan(plan, ctx.config.max_episode_steps)


def pad_plan(plan: jax.Array, length: int) -> jax.Array:
    """(T, 2, 8) -> (length, 2, 8): truncated, or padded by repeating the last action."""
    index = jnp.minimum(jnp.arange(length), plan.shape[0] - 1)
    return plan[index]


# ---------------------------------------------------------------------------------------------
# The env.


def make_env(task: TaskDef, config: ml_collections.ConfigDict) -> Env:
    """Compiles the scene of ``task`` and returns its env (see the module docstring).

    The env's functions are this module's `reset`, `step`, ... with the `EnvContext` of
    ``task`` and ``config`` bound.
    """
    ctx = make_context(task, config)
    config = ctx.config
    return Env(
        name=task.name,
        config=config,
        mj_model=ctx.mj_model,
        mjx_model=ctx.mjx_model,
        scene=ctx.si,
        instructions=tuple(task.instructions),
        n_objects=ctx.si.n_objects,
        tracked_object=task.tracked_object,
        action_shape=(2, 8),
        control_dt=float(config.control_dt),
        max_episode_steps=int(config.max_episode_steps),
        substeps=ctx.substeps,
        cameras=ctx.cameras,
        milestone_names=tuple(task.milestone_names),
        reset=functools.partial(reset, ctx),
        step=functools.partial(step, ctx),
        expert_plan=functools.partial(expert_plan, ctx),
        observe=functools.partial(observe, ctx),
        step_without_cloud=functools.partial(step_without_cloud, ctx),
        with_cloud=functools.partial(with_cloud, ctx),
    )


# ---------------------------------------------------------------------------------------------
# Wrappers.


def vmap_env(env: Env) -> Env:
    """The same env with batched ``reset(keys: (B, 2))``, ``step(states, actions (B, 2, 8))``
    and ``observe(datas, keys (B, 2))``."""
    return dataclasses.replace(
        env,
        reset=jax.vmap(env.reset),
        step=jax.vmap(env.step),
        expert_plan=jax.vmap(env.expert_plan),
        observe=None if env.observe is None else jax.vmap(env.observe),
        step_without_cloud=_vmap_or_none(env.step_without_cloud),
        with_cloud=_vmap_or_none(env.with_cloud),
    )


def _vmap_or_none(fn: Callable | None) -> Callable | None:
    return None if fn is None else jax.vmap(fn)


def episode_limit(env: Env, max_steps: int | None = None) -> Env:
    """Marks episodes ``done`` (and ``info["truncated"]``) once ``info["step"] >= max_steps``.

    ``truncated`` is true only for episodes that hit the limit without success, so
    ``done & ~truncated`` is a success. Defaults to ``env.max_episode_steps``.
    """
    limit = env.max_episode_steps if max_steps is None else int(max_steps)
    if limit < 1:
        raise ValueError(f"max_steps must be >= 1, got {limit}")

    def mark(state: State) -> State:
        out_of_time = state.info["step"] >= limit
        truncated = out_of_time & ~(state.metrics["success"] > 0.5)
        return state.replace(
            done=state.done | out_of_time, info={**state.info, "truncated": truncated}
        )

    return dataclasses.replace(
        env,
        reset=lambda key: mark(env.reset(key)),
        step=lambda state, action: mark(env.step(state, action)),
        step_without_cloud=None
        if env.step_without_cloud is None
        else lambda state, action: mark(env.step_without_cloud(state, action)),
        max_episode_steps=limit,
    )


def tree_any_nan(tree: Any) -> jax.Array:
    """True if any floating leaf of ``tree`` holds a NaN (handy in tests and rollouts)."""
    leaves = [
        jnp.any(jnp.isnan(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
    ]
    return jnp.any(jnp.stack(leaves)) if leaves else jnp.array(False)
