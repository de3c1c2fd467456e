"""The embodiment: two 7-DoF arms with Franka Panda kinematics and parallel-jaw grippers.

Kinematics follow the public Panda modified Denavit-Hartenberg table (Craig's convention:
link frame i is reached from frame i-1 by Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i)), so every
body of the MuJoCo chain sits at a DH frame and every hinge turns about that frame's z axis.
Geometry is primitive only: one capsule per link segment, a box palm and two box fingers.

Control is Cartesian: each hand's grasp point ("tcp" site) is welded, softly, to a mocap body
whose pose is the clamped action target; the joints follow through the dynamics. Fingers of one
hand are coupled by a joint equality and driven by one position actuator.

Quaternions are xyzw at this module's public boundary and wxyz only where MuJoCo needs them.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx import quaternions

# (a_{i-1}, d_i, alpha_{i-1}) for joints 1..7, metres and radians (public Franka table).
PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
# Public joint position limits (rad).
PANDA_JOINT_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
# The usual "ready" posture: hand pointing down in front of the base.
PANDA_HOME_QPOS = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
# The hand is mounted on the flange turned by -45 degrees about the flange z axis.
HAND_MOUNT_YAW = -math.pi / 4
# Grasp point (tool centre point) distance from the flange along the hand z axis.
TCP_OFFSET = 0.1034
# Finger slide origin above the hand frame and per-finger travel (opening 2 * travel).
FINGER_BASE_Z = 0.0584
FINGER_TRAVEL = 0.04
FINGER_HALF = (0.010, 0.010, 0.026)  # box half sizes (x, y = pad normal, z = length)
PALM_HALF = (0.025, 0.095, 0.029)
PALM_CENTER_Z = 0.030
LINK_RADII = (0.065, 0.06, 0.06, 0.055, 0.055, 0.05, 0.05, 0.045)
NUM_ARM_JOINTS = 7
# Index of the first link whose capsule may touch the table (forearm and wrist only).
FIRST_TABLE_LINK = 4


@dataclasses.dataclass(frozen=True)
class CollisionBits:
    """contype / conaffinity bit masks of the scene's collision roles.

    Two geoms collide when ``contype1 & conaffinity2 | contype2 & conaffinity1`` is non zero, so
    each role's affinity lists the roles it touches. Hands and arm links meet the table as an
    invisible plane at the table top (cheap plane collisions; the reach box keeps the hands
    above the table's footprint), objects meet the visible table box and the floor ("support"),
    each other and the hands.
    """

    table: int = 1  # the table-top plane (hands, links)
    hand: int = 2
    obj: int = 4
    link: int = 8
    handle: int = 16  # object parts only the hands touch (e.g. tray handles)
    support: int = 32  # the table box and the floor (objects only)

    @property
    def object_affinity(self) -> int:
        """conaffinity of an ordinary task object geom."""
        return self.support | self.hand | self.obj


BITS = CollisionBits()


@dataclasses.dataclass(frozen=True)
class ArmNames:
    """Element names of one arm inside the compiled model."""

    prefix: str
    bodies: tuple[str, ...]  # link1..link7 (link 7 carries the hand), finger_left, finger_right
    joints: tuple[str, ...]  # 7 arm hinges then 2 finger slides
    hand_body: str  # the body carrying palm and grasp site (link 7)
    finger_bodies: tuple[str, str]
    tcp_site: str
    mocap_body: str
    mocap_site: str
    finger_actuator: str
    palm_geom: str
    finger_geoms: tuple[str, str]


def dh_link_pose(a: float, d: float, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Pose of link frame i in frame i-1 at q_i = 0 (modified DH).

    Returns:
      pos: (3,) = Rx(alpha) @ (a, 0, 0) + Rx(alpha) @ (0, 0, d) in frame i-1.
      quat: (4,) wxyz of Rx(alpha).
    """
    pos = np.array([a, -math.sin(alpha) * d, math.cos(alpha) * d])
    quat = np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])
    return pos, quat


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def panda_tcp_fk(q: np.ndarray) -> np.ndarray:
    """Brute-force forward kinematics of the grasp point in the arm base frame (numpy).

    Args:
      q: (7,) joint angles.

    Returns:
      (4, 4) homogeneous transform of the tcp frame (hand frame shifted by TCP_OFFSET along z).
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (NUM_ARM_JOINTS,):
        raise ValueError(f"q must have shape (7,), got {q.shape}")
    t = np.eye(4)
    for (a, d, alpha), qi in zip(PANDA_DH, q, strict=True):
        step = np.eye(4)
        step[:3, :3] = _rot_x(alpha) @ _rot_z(qi)
        step[:3, 3] = _rot_x(alpha) @ np.array([a, 0.0, 0.0]) + _rot_x(alpha) @ _rot_z(qi) @ [
            0.0,
            0.0,
            d,
        ]
        t = t @ step
    tool = np.eye(4)
    tool[:3, :3] = _rot_z(HAND_MOUNT_YAW)
    tool[:3, 3] = [0.0, 0.0, FLANGE_D + TCP_OFFSET]
    return t @ tool


def _segment_geom(body, name, start, end, radius, rgba, contype, conaffinity):
    """A capsule from start to end (body frame), or a sphere where they coincide."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    if np.linalg.norm(end - start) < 1e-6:
        return body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            pos=start,
            size=[radius, 0, 0],
            rgba=rgba,
            contype=contype,
            conaffinity=conaffinity,
        )
    return body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=np.concatenate([start, end]),
        size=[radius, 0, 0],
        rgba=rgba,
        contype=contype,
        conaffinity=conaffinity,
    )


def _hand_to_link7(p_hand) -> np.ndarray:
    """A point of the hand frame expressed in the link-7 frame (flange offset + mount yaw)."""
    return np.array([0.0, 0.0, FLANGE_D]) + _rot_z(HAND_MOUNT_YAW) @ np.asarray(p_hand, float)


def add_panda_arm(
    spec: mujoco.MjSpec,
    prefix: str,
    base_pos: tuple[float, float, float],
    base_yaw: float,
    *,
    link_rgba=(0.92, 0.92, 0.95, 1.0),
    hand_rgba=(0.25, 0.25, 0.28, 1.0),
    joint_damping: float = 4.0,
    joint_armature: float = 0.1,
    nullspace_stiffness: float = 2.0,
    finger_kp: float = 300.0,
    finger_force: float = 60.0,
    mocap_solref: tuple[float, float] = (0.02, 1.0),
) -> ArmNames:
    """Adds one Panda arm, its gripper and its mocap target to ``spec``.

    The base sits at ``base_pos`` turned by ``base_yaw`` about world z. Links carry gravity
    compensation, damping and armature so a soft mocap weld on the grasp point moves the arm
    smoothly; a weak joint spring towards the home posture settles the one-dimensional null
    space (elbow) that the 6-D weld leaves free.

    The kinematic tree is kept shallow because MJX compile time grows with its depth: the
    fixed base column is a world geom and link 1 a child of the world; the hand (palm, grasp
    site, finger slides) is part of the link-7 body, placed by the flange offset and mount yaw.
    """
    c = mujoco.mjtGeom
    hb = BITS
    names_bodies, names_joints = [], []
    base_rot = _rot_z(base_yaw)
    base = np.asarray(base_pos, float)
    yaw_q = list(quaternions.yaw_quat_wxyz_tuple(base_yaw))
    # Base column from the mounting surface up towards the shoulder (link 1 origin is d1 up).
    spec.worldbody.add_geom(
        name=f"{prefix}link0",
        type=c.mjGEOM_CAPSULE,
        fromto=np.concatenate([base, base + [0.0, 0.0, 0.26]]),
        size=[LINK_RADII[0], 0, 0],
        rgba=link_rgba,
        contype=0,
        conaffinity=0,
    )

    parent = spec.worldbody
    for i, ((a, d, alpha), (lo, hi)) in enumerate(
        zip(PANDA_DH, PANDA_JOINT_LIMITS, strict=True), start=1
    ):
        pos, quat = dh_link_pose(a, d, alpha)
        if i == 1:  # link 1 hangs off the world: compose with the base pose
            pos, quat = base + base_rot @ pos, np.array(yaw_q)
        body = parent.add_body(name=f"{prefix}link{i}", pos=pos, quat=quat, gravcomp=1.0)
        body.add_joint(
            name=f"{prefix}joint{i}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=[lo, hi],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=joint_damping,
            armature=joint_armature,
            stiffness=nullspace_stiffness,
            springref=PANDA_HOME_QPOS[i - 1],
        )
        names_bodies.append(body.name)
        names_joints.append(f"{prefix}joint{i}")
        # The capsule of link i runs from its origin to the next frame's origin (or the flange).
        if i < NUM_ARM_JOINTS:
            nxt = dh_link_pose(*PANDA_DH[i])[0]
        else:
            nxt = np.array([0.0, 0.0, FLANGE_D])
        touches_table = i >= FIRST_TABLE_LINK
        _segment_geom(
            body,
            f"{prefix}link{i}_geom",
            (0, 0, 0),
            nxt,
            LINK_RADII[i],
            link_rgba,
            hb.link if touches_table else 0,
            hb.table if touches_table else 0,
        )
        parent = body

    hand = parent  # link 7 carries the hand
    mount_q = list(quaternions.yaw_quat_wxyz_tuple(HAND_MOUNT_YAW))
    hand_aff = hb.table | hb.obj | hb.handle
    hand.add_geom(
        name=f"{prefix}palm",
        type=c.mjGEOM_BOX,
        pos=_hand_to_link7([0, 0, PALM_CENTER_Z]),
        quat=mount_q,
        size=list(PALM_HALF),
        rgba=hand_rgba,
        contype=hb.hand,
        conaffinity=hand_aff,
    )
    hand.add_site(
        name=f"{prefix}tcp",
        pos=_hand_to_link7([0, 0, TCP_OFFSET]),
        quat=mount_q,
        size=[0.005, 0, 0],
    )
    finger_geoms = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add_body(
            name=f"{prefix}finger_{side}",
            pos=_hand_to_link7([0, 0, FINGER_BASE_Z]),
            quat=mount_q,
            gravcomp=1.0,
        )
        finger.add_joint(
            name=f"{prefix}finger_{side}_joint",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, sign, 0],
            range=[0.0, FINGER_TRAVEL],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=2.0,
            armature=0.01,
        )
        # Inner pad face at y = +-q (joint value), so the opening is 2 q.
        finger.add_geom(
            name=f"{prefix}finger_{side}_geom",
            type=c.mjGEOM_BOX,
            pos=[0, sign * FINGER_HALF[1], FINGER_HALF[2]],
            size=list(FINGER_HALF),
            rgba=hand_rgba,
            contype=hb.hand,
            conaffinity=hand_aff,
            friction=[1.5, 0.005, 0.0001],
        )
        names_bodies.append(finger.name)
        names_joints.append(f"{prefix}finger_{side}_joint")
        finger_geoms.append(f"{prefix}finger_{side}_geom")

    # Fingers move together: right = left.
    spec.add_equality(
        name=f"{prefix}finger_coupling",
        type=mujoco.mjtEq.mjEQ_JOINT,
        name1=f"{prefix}finger_right_joint",
        name2=f"{prefix}finger_left_joint",
        data=np.array([0, 1, 0, 0, 0] + [0] * 7, dtype=float),
    )
    act = spec.add_actuator(name=f"{prefix}fingers", target=f"{prefix}finger_left_joint")
    act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    act.set_to_position(kp=finger_kp, kv=10.0)
    act.ctrlrange = [0.0, FINGER_TRAVEL]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-finger_force, finger_force]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    mocap = spec.worldbody.add_body(name=f"{prefix}target", mocap=True)
    mocap.add_site(name=f"{prefix}target_site", size=[0.005, 0, 0], rgba=[0, 0, 0, 0])
    spec.add_equality(
        name=f"{prefix}hand_weld",
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        name1=f"{prefix}tcp",
        name2=f"{prefix}target_site",
        solref=list(mocap_solref),
        data=np.array([0] * 10 + [1.0, 0.0], dtype=float),
    )
    return ArmNames(
        prefix=prefix,
        bodies=tuple(names_bodies),
        joints=tuple(names_joints),
        hand_body=f"{prefix}link7",
        finger_bodies=(f"{prefix}finger_left", f"{prefix}finger_right"),
        tcp_site=f"{prefix}tcp",
        mocap_body=f"{prefix}target",
        mocap_site=f"{prefix}target_site",
        finger_actuator=f"{prefix}fingers",
        palm_geom=f"{prefix}palm",
        finger_geoms=(finger_geoms[0], finger_geoms[1]),
    )


def clamp_action(action: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Clamps per-arm target positions to a box and openness to [0, 1]; normalises quaternions.

    Args:
      action: (2, 8) [x, y, z, qx, qy, qz, qw, open] per arm.
      lo, hi: (2, 3) reachable box per arm (world frame).

    Returns:
      (2, 8) clamped action; a NaN entry is replaced so the physics never sees it.
    """
    action = jnp.nan_to_num(action)
    pos = jnp.clip(action[:, :3], lo, hi)
    quat = quaternions.normalize_xyzw(action[:, 3:7])
    # Canonical sign (qw >= 0) so the same rotation always gives the same target.
    quat = jnp.where(quat[:, 3:4] < 0, -quat, quat)
    grip = jnp.clip(action[:, 7:8], 0.0, 1.0)
    return jnp.concatenate([pos, quat, grip], axis=-1)


def finger_ctrl(openness: jax.Array) -> jax.Array:
    """Finger joint target per arm from openness in [0, 1]: (2,) -> (2,) metres."""
    return jnp.clip(openness, 0.0, 1.0) * FINGER_TRAVEL
