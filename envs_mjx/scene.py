"""The bimanual table-top scene: floor, table, two Panda arms, task objects and cameras.

World frame: x points away from the robots across the table, y to the robots' left, z up.
The table top is at ``TABLE_TOP_Z``; both arm bases stand on pedestals at table height behind
the table's back edge, facing +x, the left arm at +y. Tasks add their objects through a callback
that edits the same ``mujoco.MjSpec``; everything is compiled once into an ``mujoco.MjModel``
and described by a static ``SceneInfo`` of indices the jitted env code gathers with.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from envs_mjx import robot
from envs_mjx.camera import CameraSpec

TABLE_TOP_Z = 0.75
TABLE_CENTER_XY = (0.52, 0.0)
TABLE_HALF_XY = (0.40, 0.60)
ARM_PREFIXES = ("left/", "right/")
ARM_BASES = ((0.0, 0.30, TABLE_TOP_Z), (0.0, -0.30, TABLE_TOP_Z))
# Centre of the area where tasks place objects (comfortably inside both arms' reach).
WORKSPACE_CENTER = (0.45, 0.0)
# Box the grasp-point targets are clamped to. The lower bound keeps the fingertips (7 mm below
# the grasp point when the hand points down) just above the table top.
REACH_LO = (0.15, -0.55, TABLE_TOP_Z + 0.012)
REACH_HI = (0.85, 0.55, 1.45)
# Point-cloud crop: the table top region and the space above it, robots' bases excluded.
CROP_LO = (0.12, -0.60, TABLE_TOP_Z - 0.005)
CROP_HI = (0.92, 0.60, 1.50)
# Grasp point orientation with the hand pointing straight down and the fingers sliding along
# world y (the arms' home orientation), xyzw: a half turn about x.
DOWN_QUAT = (1.0, 0.0, 0.0, 0.0)
DUMMY_MATERIAL = "dummy"
# Segment ids of the point cloud (``obs["segment"]``, the demonstration store's
# ``data/segment``): background, the arms, and OBJECT_SEGMENT_OFFSET + i for object i. The
# policy library reads the same convention (``ppi_jax.observation``; equal by test).
SEGMENT_BACKGROUND = 0
SEGMENT_LEFT_ARM = 1
SEGMENT_RIGHT_ARM = 2
OBJECT_SEGMENT_OFFSET = 3


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Static indices into the compiled model (numpy, closed over by the jitted code).

    Shapes: A = 2 arms, n = number of task objects.
    """

    arm_qpos_adr: np.ndarray  # (2, 9) qpos address of 7 arm + 2 finger joints per arm
    arm_dof_adr: np.ndarray  # (2, 9) dof address of the same joints
    tcp_site: np.ndarray  # (2,) grasp-point site ids
    hand_body: np.ndarray  # (2,) ids of the bodies carrying the hands (link 7)
    mocap_id: np.ndarray  # (2,) mocap index of each arm's target body
    finger_actuator: np.ndarray  # (2,) actuator ids
    hand_geoms: np.ndarray  # (2, 3) palm, left finger, right finger geom ids
    table_geom: int  # the table-top plane the hands collide with
    object_body: np.ndarray  # (n,) object body ids
    object_qpos_adr: np.ndarray  # (n,) qpos address of each object's free joint, -1 if none
    object_dof_adr: np.ndarray  # (n,) dof address of each object's free joint, -1 if none
    grasp_eq: np.ndarray  # (2, n) equality ids of the hand-object grasp welds
    geom_segment: np.ndarray  # (ngeom,) int32 entity id per geom
    home_qpos: np.ndarray  # (nq,) arms at home, fingers open, objects at their spec pose
    home_tcp_pos: np.ndarray  # (2, 3) grasp point at home
    home_tcp_quat: np.ndarray  # (2, 4) xyzw grasp point orientation at home
    reach_lo: np.ndarray  # (2, 3)
    reach_hi: np.ndarray  # (2, 3)
    # Articulated objects: the task's hinge / slide joints (drawer slides, a laptop's lid
    # hinge), i.e. every joint that is neither an arm joint nor an object's free joint.
    task_joint_names: tuple[str, ...] = ()  # (k,) in model order
    task_joint_qpos_adr: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.int64)
    )  # (k,)
    task_joint_dof_adr: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.int64)
    )  # (k,)

    @property
    def n_objects(self) -> int:
        return int(self.object_body.shape[0])

    @property
    def free_objects(self) -> np.ndarray:
        """(n_free,) indices of the objects that have a free joint, in object order."""
        return np.flatnonzero(self.object_qpos_adr >= 0)


def default_cameras(width: int = 48, height: int = 48) -> tuple[CameraSpec, ...]:
    """Front, left shoulder, right shoulder and overhead cameras aimed at the workspace."""
    cx, cy = WORKSPACE_CENTER
    z = TABLE_TOP_Z
    size = {"width": width, "height": height}
    return (
        CameraSpec("front", (1.45, 0.0, z + 0.75), (cx, cy, z + 0.2), fovy=55.0, **size),
        CameraSpec(
            "left_shoulder", (0.05, 0.85, z + 1.0), (cx + 0.1, cy - 0.1, z), fovy=50.0, **size
        ),
        CameraSpec(
            "right_shoulder", (0.05, -0.85, z + 1.0), (cx + 0.1, cy + 0.1, z), fovy=50.0, **size
        ),
        CameraSpec(
            "overhead", (cx + 0.05, cy, z + 1.05), (cx + 0.05, cy, z), up=(1.0, 0.0, 0.0), **size
        ),
    )


def new_spec(
    timestep: float,
    solver_iterations: int,
    ls_iterations: int,
    max_contact_points: int = 0,
    max_geom_pairs: int = 0,
) -> mujoco.MjSpec:
    """An empty spec with the simulation options this benchmark uses (radians, Newton).

    Two MJX numerics (C MuJoCo ignores both), 0 leaving them out:
    ``max_contact_points``: of the contacts of all candidate geom pairs (per condim), only
    that many, the most penetrating, get constraint rows, which shrinks the solver's
    problem; ``max_geom_pairs``: each collision function runs on at most that many pairs of
    its geom types, the nearest by bounding sphere (a broad phase), instead of on all.
    """
    caps = {"max_contact_points": max_contact_points, "max_geom_pairs": max_geom_pairs}
    for name, value in caps.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an int >= 0 (0: no cap); got {value!r}")
    spec = mujoco.MjSpec()
    spec.modelname = "bimanual_panda"
    spec.compiler.degree = False
    spec.option.timestep = timestep
    spec.option.iterations = solver_iterations
    spec.option.ls_iterations = ls_iterations
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    # mjx.ray needs at least one material in the model.
    spec.add_material(name=DUMMY_MATERIAL)
    for name, value in caps.items():
        if value:
            spec.add_numeric(name=name, data=[float(value)])
    return spec


def add_table(spec: mujoco.MjSpec) -> None:
    """Floor, table and two visual pedestals.

    The table is two geoms: a visible box (floor to top) that objects rest on, and an
    invisible plane at the top that hands and arm links collide with. Plane contacts are far
    cheaper to compile and run in MJX than box-box ones; the plane is infinite, which matches
    the table wherever the clamped hand targets can go and acts as the mounting surface behind
    the table.
    """
    world = spec.worldbody
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3.0, 3.0, 0.1],
        rgba=[0.55, 0.55, 0.52, 1.0],
        contype=robot.BITS.support,
        conaffinity=0,
    )
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[TABLE_CENTER_XY[0], TABLE_CENTER_XY[1], TABLE_TOP_Z / 2],
        size=[TABLE_HALF_XY[0], TABLE_HALF_XY[1], TABLE_TOP_Z / 2],
        rgba=[0.62, 0.47, 0.33, 1.0],
        contype=robot.BITS.support,
        conaffinity=0,
        friction=[0.8, 0.005, 0.0001],
    )
    world.add_geom(
        name="table_plane",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[TABLE_CENTER_XY[0], TABLE_CENTER_XY[1], TABLE_TOP_Z],
        size=[TABLE_HALF_XY[0], TABLE_HALF_XY[1], 0.1],
        rgba=[0.0, 0.0, 0.0, 0.0],  # invisible: cameras see the box
        contype=robot.BITS.table,
        conaffinity=0,
    )
    for prefix, (bx, by, bz) in zip(ARM_PREFIXES, ARM_BASES, strict=True):
        world.add_geom(
            name=f"pedestal_{prefix[:-1]}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[bx, by, bz / 2],
            size=[0.09, 0.09, bz / 2],
            rgba=[0.3, 0.3, 0.32, 1.0],
            contype=0,
            conaffinity=0,
        )


def add_grasp_welds(
    spec: mujoco.MjSpec, arms: Sequence[robot.ArmNames], object_bodies: Sequence[str]
) -> None:
    """One inactive weld per (hand, object); the env turns them on when a grasp closes."""
    for arm in arms:
        prefix = arm.prefix
        for name in object_bodies:
            spec.add_equality(
                name=f"{prefix}grasp/{name}",
                type=mujoco.mjtEq.mjEQ_WELD,
                objtype=mujoco.mjtObj.mjOBJ_BODY,
                name1=arm.hand_body,
                name2=name,
                active=False,
                solref=[0.02, 1.0],
                data=np.array([0.0] * 6 + [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]),
            )


def _top_body(m: mujoco.MjModel, body: int) -> int:
    """The ancestor of ``body`` (non-world) that is a direct child of the world body."""
    while m.body_parentid[body] != 0:
        body = m.body_parentid[body]
    return body


def _owner_object(m: mujoco.MjModel, body: int, object_index: dict) -> int:
    """Index of the nearest object body among ``body`` and its ancestors, -1 if none."""
    while body != 0:
        if body in object_index:
            return object_index[body]
        body = int(m.body_parentid[body])
    return -1


def geom_segments(m: mujoco.MjModel, object_bodies: Sequence[int]) -> np.ndarray:
    """Entity id per geom: 0 background, 1 left arm, 2 right arm, 3 + i object i.

    A geom belongs to object i when object i's body is its body or the nearest object body
    among its ancestors: a laptop's lid (a child body that is not an object itself) belongs to
    the laptop, a drawer (an object) to itself rather than to its cabinet, and the geoms of a
    non-object body with no object above it (a cabinet's carcass) are background.

    Returns:
      (ngeom,) int32.
    """
    seg = np.full(m.ngeom, SEGMENT_BACKGROUND, np.int32)
    object_index = {int(b): i for i, b in enumerate(object_bodies)}
    for g in range(m.ngeom):
        body = int(m.geom_bodyid[g])
        # World geoms (the arms' base columns among them) are classified by their name.
        top = _top_body(m, body) if body != 0 else 0
        name = m.body(top).name if body != 0 else m.geom(g).name
        owner = _owner_object(m, body, object_index)
        if owner >= 0:
            seg[g] = OBJECT_SEGMENT_OFFSET + owner
        elif name.startswith(ARM_PREFIXES[0]):
            seg[g] = SEGMENT_LEFT_ARM
        elif name.startswith(ARM_PREFIXES[1]):
            seg[g] = SEGMENT_RIGHT_ARM
    return seg


def build_scene(
    add_objects: Callable[[mujoco.MjSpec], Sequence[str]],
    *,
    timestep: float = 0.005,
    solver_iterations: int = 6,
    ls_iterations: int = 8,
    max_contact_points: int = 0,
    max_geom_pairs: int = 0,
    arm_kwargs: dict | None = None,
) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compiles table, arms and the task's objects; returns the model and its indices.

    Args:
      add_objects: edits the spec and returns the names of the task's object bodies, in the
        order of ``info["object_pose"]``. An object body is either a child of the world body
        with a free joint (a loose object) or any body without one (a moving part of an
        articulated object, e.g. a drawer on a slide joint under a fixed or mocap cabinet).
        Other hinge / slide joints the task adds (a lid hinge inside an object) are listed in
        ``SceneInfo.task_joint_names``.
      timestep: physics step (s).
      solver_iterations, ls_iterations: constraint solver budget (static in MJX).
      max_contact_points, max_geom_pairs: MJX contact caps (``new_spec``); 0: none.
      arm_kwargs: extra keyword arguments of ``robot.add_panda_arm`` (gains, damping).
    """
    spec = new_spec(timestep, solver_iterations, ls_iterations, max_contact_points, max_geom_pairs)
    add_table(spec)
    arms = []
    for prefix, base in zip(ARM_PREFIXES, ARM_BASES, strict=True):
        arms.append(robot.add_panda_arm(spec, prefix, base, 0.0, **(arm_kwargs or {})))
    object_names = list(add_objects(spec))
    add_grasp_welds(spec, arms, object_names)
    m = spec.compile()

    def jid(name):
        return m.joint(name).id

    arm_qpos = np.array([[m.jnt_qposadr[jid(j)] for j in arm.joints] for arm in arms])
    arm_dof = np.array([[m.jnt_dofadr[jid(j)] for j in arm.joints] for arm in arms])
    object_body = np.array([m.body(n).id for n in object_names], dtype=np.int64)
    free = int(mujoco.mjtJoint.mjJNT_FREE)
    free_joints = []  # per object: its free joint id, or -1
    for b in object_body:
        joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] == b]
        has_free = [j for j in joints if m.jnt_type[j] == free]
        if has_free and len(joints) != 1:
            raise ValueError(f"object body {m.body(b).name!r} has a free joint and other joints")
        free_joints.append(has_free[0] if has_free else -1)
    not_task = {jid(j) for arm in arms for j in arm.joints} | set(free_joints)
    task_joints = [j for j in range(m.njnt) if j not in not_task]
    scalar_types = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    for j in task_joints:
        if m.jnt_type[j] not in scalar_types:
            raise ValueError(
                f"joint {m.joint(j).name!r}: a free joint must belong to an object body and "
                "other task joints must be hinges or slides"
            )
    grasp_eq = np.array(
        [[m.equality(f"{p}grasp/{n}").id for n in object_names] for p in ARM_PREFIXES],
        dtype=np.int64,
    ).reshape(2, len(object_names))

    home = m.qpos0.copy()
    for a in range(2):
        home[arm_qpos[a, :7]] = robot.PANDA_HOME_QPOS
        home[arm_qpos[a, 7:]] = robot.FINGER_TRAVEL
    d = mujoco.MjData(m)
    d.qpos[:] = home
    mujoco.mj_kinematics(m, d)
    tcp_site = np.array([m.site(arm.tcp_site).id for arm in arms])
    home_tcp_quat = np.zeros((2, 4))
    for a in range(2):
        wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(wxyz, d.site_xmat[tcp_site[a]])
        home_tcp_quat[a] = np.roll(wxyz, -1)
    info = SceneInfo(
        arm_qpos_adr=arm_qpos,
        arm_dof_adr=arm_dof,
        tcp_site=tcp_site,
        hand_body=np.array([m.body(arm.hand_body).id for arm in arms]),
        mocap_id=np.array([m.body_mocapid[m.body(arm.mocap_body).id] for arm in arms]),
        finger_actuator=np.array([m.actuator(arm.finger_actuator).id for arm in arms]),
        hand_geoms=np.array(
            [[m.geom(n).id for n in (arm.palm_geom, *arm.finger_geoms)] for arm in arms]
        ),
        table_geom=int(m.geom("table_plane").id),
        object_body=object_body,
        object_qpos_adr=np.array(
            [m.jnt_qposadr[j] if j >= 0 else -1 for j in free_joints], dtype=np.int64
        ),
        object_dof_adr=np.array(
            [m.jnt_dofadr[j] if j >= 0 else -1 for j in free_joints], dtype=np.int64
        ),
        grasp_eq=grasp_eq,
        geom_segment=geom_segments(m, object_body),
        home_qpos=home,
        home_tcp_pos=d.site_xpos[tcp_site].copy(),
        home_tcp_quat=home_tcp_quat,
        reach_lo=np.tile(np.asarray(REACH_LO), (2, 1)),
        reach_hi=np.tile(np.asarray(REACH_HI), (2, 1)),
        task_joint_names=tuple(m.joint(j).name for j in task_joints),
        task_joint_qpos_adr=np.array([m.jnt_qposadr[j] for j in task_joints], dtype=np.int64),
        task_joint_dof_adr=np.array([m.jnt_dofadr[j] for j in task_joints], dtype=np.int64),
    )
    return m, info
