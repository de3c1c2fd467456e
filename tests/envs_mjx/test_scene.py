"""Scene, robot and control tests: kinematics, tracking, joint limits, grasp welds."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import base, quaternions, registry, robot, scene
from envs_mjx.tasks import common

# Small cameras: observations are not under test here and rendering would only cost time.
SMALL_OBS = {"camera_width": 8, "camera_height": 8, "num_points": 64}


@pytest.fixture(scope="module")
def env():
    return registry.load("lift_ball", **SMALL_OBS)


def _random_q(rng):
    return np.array([rng.uniform(lo, hi) for lo, hi in robot.PANDA_JOINT_LIMITS])


def _quat_angle_deg(q1, q2):
    """Angle (deg) between two unit quaternions of either sign."""
    dot = min(1.0, abs(float(np.dot(q1, q2))))
    return math.degrees(2 * math.acos(dot))


# ---------------------------------------------------------------------------------------------
# Kinematics (numpy / C MuJoCo, no compilation).


def test_fk_zero_pose_matches_closed_form():
    # At q = 0 the Panda is upright: the flange sits at x = a4 + a5 + a7, z = d1 + d3 + d5 - d_f
    # (the last link points down), and the grasp point TCP_OFFSET further down.
    t = robot.panda_tcp_fk(np.zeros(7))
    expected = [0.0825 - 0.0825 + 0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107 - robot.TCP_OFFSET]
    np.testing.assert_allclose(t[:3, 3], expected, atol=1e-12)
    np.testing.assert_allclose(t[:3, 2], [0, 0, -1], atol=1e-12)  # pointing down


def test_fk_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"\(7,\)"):
        robot.panda_tcp_fk(np.zeros(6))


def test_model_grasp_site_matches_dh_fk(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    si = env.scene
    for _ in range(5):
        qs = [_random_q(rng), _random_q(rng)]
        for arm in range(2):
            d.qpos[si.arm_qpos_adr[arm, :7]] = qs[arm]
        mujoco.mj_kinematics(m, d)
        for arm in range(2):
            t = robot.panda_tcp_fk(qs[arm])
            base_pos = np.asarray(scene.ARM_BASES[arm])
            np.testing.assert_allclose(
                d.site_xpos[si.tcp_site[arm]], base_pos + t[:3, 3], atol=1e-9
            )
            np.testing.assert_allclose(
                d.site_xmat[si.tcp_site[arm]].reshape(3, 3), t[:3, :3], atol=1e-9
            )


def test_model_joint_limits_are_the_public_ones(env):
    m = env.mj_model
    for arm in range(2):
        for i, (lo, hi) in enumerate(robot.PANDA_JOINT_LIMITS):
            jid = m.joint(f"{scene.ARM_PREFIXES[arm]}joint{i + 1}").id
            np.testing.assert_allclose(m.jnt_range[jid], [lo, hi])
            assert m.jnt_limited[jid]


def test_home_pose_points_down(env):
    si = env.scene
    np.testing.assert_allclose(si.home_tcp_quat, np.tile(scene.DOWN_QUAT, (2, 1)), atol=1e-3)
    assert np.all(si.home_tcp_pos[:, 2] > scene.TABLE_TOP_Z + 0.3)


def test_geom_segments(env):
    m, seg = env.mj_model, env.scene.geom_segment
    assert seg.shape == (m.ngeom,) and seg.dtype == np.int32
    for g in range(m.ngeom):
        name = m.geom(g).name
        if name.startswith("left/"):
            assert seg[g] == 1, name
        elif name.startswith("right/"):
            assert seg[g] == 2, name
        elif name == "ball_geom":
            assert seg[g] == 3
        else:
            assert seg[g] == 0, name


def test_model_has_material_and_no_cylinders(env):
    m = env.mj_model
    assert m.nmat >= 1
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH)


# ---------------------------------------------------------------------------------------------
# Small pure functions.


def test_clamp_action():
    lo = jnp.array([[0.0, -1.0, 0.5]] * 2)
    hi = jnp.array([[1.0, 1.0, 1.5]] * 2)
    action = jnp.array(
        [
            [2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 1.7],
            [0.5, jnp.nan, 1.0, 0.0, 0.0, 0.0, -1.0, -0.2],
        ]
    )
    out = np.asarray(robot.clamp_action(action, lo, hi))
    np.testing.assert_allclose(out[0], [1.0, 0.0, 0.5, 0, 0, 0, 1.0, 1.0])
    # NaN -> 0 -> clamped into the box; the quaternion keeps its rotation with qw >= 0.
    np.testing.assert_allclose(out[1], [0.5, 0.0, 1.0, 0, 0, 0, 1.0, 0.0])


def test_grasp_weld_rows_hold_in_mujoco(env):
    """Rows from grasp_weld_rows give a zero weld residual in C MuJoCo (same layout as MJX)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    si = env.scene
    rng = np.random.default_rng(2)
    d.qpos[:] = si.home_qpos
    d.qpos[si.arm_qpos_adr[0, :7]] = robot.PANDA_HOME_QPOS + rng.uniform(-0.3, 0.3, 7)
    ball_adr = si.object_qpos_adr[0]
    d.qpos[ball_adr : ball_adr + 3] = [0.5, 0.1, 0.9]
    quat = rng.normal(size=4)
    d.qpos[ball_adr + 3 : ball_adr + 7] = quat / np.linalg.norm(quat)
    mujoco.mj_kinematics(m, d)
    rows = base.grasp_weld_rows(
        si, type("D", (), {"xpos": d.xpos, "xmat": d.xmat.reshape(-1, 3, 3), "xquat": d.xquat})
    )
    eq = si.grasp_eq[0, 0]
    original = m.eq_data[eq].copy()
    m.eq_data[eq] = np.asarray(rows[0, 0])
    d.eq_active[:] = 0
    d.eq_active[eq] = 1
    mujoco.mj_forward(m, d)
    weld_rows = np.asarray(d.efc_id)[: d.ne] == eq
    assert weld_rows.sum() == 6
    np.testing.assert_allclose(d.efc_pos[: d.ne][weld_rows], 0.0, atol=1e-6)
    m.eq_data[eq] = original  # leave the shared model as it was


def test_pad_plan():
    plan = jnp.arange(3 * 16, dtype=jnp.float32).reshape(3, 2, 8)
    padded = base.pad_plan(plan, 5)
    assert padded.shape == (5, 2, 8)
    np.testing.assert_array_equal(padded[:3], plan)
    np.testing.assert_array_equal(padded[3], plan[2])
    np.testing.assert_array_equal(padded[4], plan[2])
    np.testing.assert_array_equal(base.pad_plan(plan, 2), plan[:2])


def test_waypoint_plan_endpoints_and_smoothness():
    a = jnp.zeros((2, 8)).at[:, 6].set(1.0).at[:, 7].set(1.0)
    b = a.at[:, :3].set(jnp.array([0.2, -0.1, 0.3])).at[:, 7].set(0.0)
    plan = common.waypoint_plan([a, b], steps=[10], arcs=[0.05])
    assert plan.shape == (10, 2, 8)
    np.testing.assert_allclose(plan[-1], b, atol=1e-6)
    # The Bezier arc bows upwards: mid-way the height exceeds the chord's.
    assert float(plan[4, 0, 2]) > 0.5 * 0.3
    steps = np.linalg.norm(np.diff(np.asarray(plan[:, 0, :3]), axis=0), axis=-1)
    assert steps[0] < steps[4] and steps[-1] < steps[4]  # starts and stops gently
    with pytest.raises(ValueError):
        common.waypoint_plan([a, b], steps=[3, 4])


# ---------------------------------------------------------------------------------------------
# Physics through the jitted env (one compilation shared by the scenarios below).

T = 70


def _targets_far_from_ball():
    """(2, 8) reachable targets well clear of the ball, with turned and tilted hands."""
    tilt = jnp.array([jnp.sin(0.15), 0.0, 0.0, jnp.cos(0.15)])  # 17 deg about x
    left_q = quaternions.quat_mul_xyzw(common.down_quat(jnp.float32(0.5)), tilt)
    right_q = common.down_quat(jnp.float32(-0.4))
    return jnp.stack(
        [
            common.arm_pose(jnp.array([0.33, 0.33, 1.00]), left_q, 1.0),
            common.arm_pose(jnp.array([0.40, -0.27, 1.02]), right_q, 0.0),
        ]
    )


@pytest.fixture(scope="module")
def scenarios(env):
    """Rolls out three action sequences from one reset state, batched.

    0: both hands move to targets away from the ball and hold (tracking, limits, ball still);
    1: the expert plan up to mid-lift, then both grippers open (grasp on, release, drop);
    2: the expert plan with the grippers left open (open hands never weld);
    3: both hands commanded far below the table top, tilted (the table stops them).
    """
    state = jax.jit(env.reset)(jax.random.PRNGKey(7))
    plan = env.expert_plan(state)
    start = state.obs["proprio"]
    far = _targets_far_from_ball()
    reach = jnp.concatenate([common.segment(start, far, 20), jnp.repeat(far[None], T - 20, 0)])
    release = jnp.concatenate([plan[:60], jnp.repeat(plan[59:60].at[:, :, 7].set(1.0), T - 60, 0)])
    open_hands = plan[:T].at[:, :, 7].set(1.0)
    tilt = jnp.array([jnp.sin(0.35), 0.0, 0.0, jnp.cos(0.35)])  # 40 deg about x
    low_q = quaternions.quat_mul_xyzw(common.down_quat(jnp.float32(0.0)), tilt)
    low = jnp.stack(
        [
            common.arm_pose(jnp.array([0.30, 0.35, 0.40]), low_q, 0.0),
            common.arm_pose(jnp.array([0.30, -0.35, 0.40]), low_q, 0.0),
        ]
    )
    dive = jnp.concatenate([common.segment(start, low, 30), jnp.repeat(low[None], T - 30, 0)])
    actions = jnp.stack([reach, release, open_hands, dive])
    hand_geoms = env.scene.hand_geoms.reshape(-1)

    def run(actions):
        def one(s, a):
            s = env.step(s, a)
            rec = {
                "proprio": s.obs["proprio"],
                "joint_pos": s.obs["joint_pos"],
                "grasp": s.info["grasp"],
                "ball": s.info["object_pose"][0],
                "table_contacts": s.metrics["table_contacts"],
                "hand_geom_z": s.data.geom_xpos[hand_geoms, 2],
            }
            return s, rec

        return jax.lax.scan(one, state, actions)[1]

    traj = jax.jit(jax.vmap(run))(actions)
    return state, jax.tree.map(np.asarray, traj), np.asarray(far)


def test_hand_tracks_reachable_target(scenarios):
    _, traj, far = scenarios
    final = traj["proprio"][0, -1]
    for arm in range(2):
        assert np.linalg.norm(final[arm, :3] - far[arm, :3]) < 0.01
        assert _quat_angle_deg(final[arm, 3:7], far[arm, 3:7]) < 3.0
    # Openness follows the command: left open, right closed.
    assert final[0, 7] > 0.95 and final[1, 7] < 0.05


def test_arm_stays_within_joint_limits(scenarios):
    _, traj, _ = scenarios
    q = traj["joint_pos"].reshape(-1, 2, 9)  # all scenarios and steps
    lo = np.array([lo for lo, _ in robot.PANDA_JOINT_LIMITS])
    hi = np.array([hi for _, hi in robot.PANDA_JOINT_LIMITS])
    margin = 0.02  # soft joint limits may be entered by a hair
    assert np.all(q[..., :7] >= lo - margin) and np.all(q[..., :7] <= hi + margin)
    assert np.all(q[..., 7:] >= -0.002) and np.all(q[..., 7:] <= robot.FINGER_TRAVEL + 0.002)


def test_ungrasped_object_does_not_move_when_hands_are_away(scenarios):
    state, traj, _ = scenarios
    ball0 = np.asarray(state.info["object_pose"][0])
    np.testing.assert_allclose(traj["ball"][0], np.broadcast_to(ball0, (T, 7)), atol=1e-3)
    assert not traj["grasp"][0].any()
    assert traj["table_contacts"][0].max() == 0


def test_grasp_activates_when_closed_on_object_and_releases_on_open(scenarios):
    state, traj, _ = scenarios
    grasp, ball = traj["grasp"][1][:, :, 0], traj["ball"][1]  # (T, 2), (T, 7)
    z0 = float(state.info["object_pose"][0, 2])
    assert not grasp[:20].any()  # still approaching: no contact, no weld
    assert grasp[55].all()  # both hands welded during the lift
    assert ball[59, 2] > z0 + 0.1  # lifted by the welds
    assert not grasp[-1].any()  # opened: released
    assert ball[-1, 2] < ball[59, 2] - 0.05  # and the ball drops


def test_open_hands_never_weld(scenarios):
    _, traj, _ = scenarios
    assert not traj["grasp"][2].any()


def test_hand_does_not_pass_through_the_table(scenarios):
    _, traj, _ = scenarios
    # Targets below the table are clamped above it; the tilted palm meets the table plane.
    assert traj["proprio"][3, :, :, 2].min() > scene.TABLE_TOP_Z
    assert traj["hand_geom_z"][3].min() > scene.TABLE_TOP_Z
    assert traj["table_contacts"][3].max() > 0  # it did press on the table
