"""handover_item_easy and sweep_to_dustpan: layouts, success conditions, expert geometry, physics.

Everything here is cheap: task functions are jitted alone (no MJX step) and physics is checked
with C MuJoCo on the compiled models. The expert rollouts through the MJX env are in
test_tasks.py (parametrised over the registry).
"""

import collections

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco.mjx._src import collision_driver

from envs_mjx import quaternions, registry, robot, scene
from envs_mjx.rollout import episode_keys
from envs_mjx.tasks import common
from envs_mjx.tasks import handover_item_easy as handover
from envs_mjx.tasks import sweep_to_dustpan as sweep

SMALL_OBS = {"camera_width": 8, "camera_height": 8, "num_points": 64}
TABLE = scene.TABLE_TOP_Z
KEYS = episode_keys(jax.random.PRNGKey(5), 64)


@pytest.fixture(scope="module")
def sweep_env():
    return registry.load(sweep.NAME, **SMALL_OBS)


def _yaw(quat_wxyz):
    w, x, y, z = np.moveaxis(np.asarray(quat_wxyz), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _to_workspace(xy, origin, yaw):
    """World xy (..., 2) -> workspace-frame xy."""
    return np.asarray(common.rotate_xy(jnp.asarray(xy) - origin[..., None, :], -yaw[..., None]))


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


# Hands at home: grasp points over the arms' bases, pointing down, open.
HOME_PROPRIO = jnp.array(
    [[0.307, 0.3, 1.237, *scene.DOWN_QUAT, 1.0], [0.307, -0.3, 1.237, *scene.DOWN_QUAT, 1.0]]
)


def _fake_state(poses, extra, proprio=HOME_PROPRIO):
    """The parts of a State the experts read: info object poses (+ extras) and proprio."""
    info = {"object_pose": jnp.asarray(poses, jnp.float32), **extra}
    return type("S", (), {"info": info, "obs": {"proprio": proprio}})()


def _poses_from_qpos(qpos):
    """(n, 7) free-joint qpos [xyz, wxyz] -> object poses [xyz, xyzw]."""
    return jnp.concatenate([qpos[:, :3], quaternions.wxyz_to_xyzw(qpos[:, 3:])], axis=-1)


# ---------------------------------------------------------------------------------------------
# handover_item_easy


def test_handover_instructions_name_the_fixed_roles():
    for text in handover.INSTRUCTIONS:
        assert "left" in text
    assert (handover.GIVER, handover.RECEIVER) == (1, 0)


def test_handover_cube_starts_on_the_givers_side():
    cfg = handover.default_config()
    qpos, extra = jax.jit(jax.vmap(lambda k: handover.init(k, cfg)))(KEYS)
    qpos, origin = np.asarray(qpos[:, 0]), np.asarray(extra["workspace_origin"])
    yaw = np.asarray(extra["workspace_yaw"])
    np.testing.assert_allclose(qpos[:, 2], TABLE + cfg.cube_half, atol=1e-6)
    local = _to_workspace(qpos[:, None, :2], origin, yaw)[:, 0]
    lo = np.asarray(cfg.cube_local) - np.asarray(cfg.cube_xy_range)
    hi = np.asarray(cfg.cube_local) + np.asarray(cfg.cube_xy_range)
    assert np.all((local >= lo - 1e-6) & (local <= hi + 1e-6))
    assert np.all(qpos[:, 1] < -0.03)  # right of the centre line: the right arm's side
    rel_yaw = _wrap(_yaw(qpos[:, 3:]) - yaw)
    assert np.all(np.abs(rel_yaw) <= cfg.cube_yaw_range + 1e-5)
    assert np.std(local[:, 0]) > 0.02 and np.std(rel_yaw) > 0.3  # it is random


def _handover_info(cube_z, receiver_weld, giver_weld):
    grasp = jnp.array([[receiver_weld], [giver_weld]])
    return {
        "object_pose": jnp.array([[0.45, 0.0, cube_z, 0.0, 0.0, 0.0, 1.0]]),
        "grasp": grasp,
    }


def _touch(pinch=((False,), (False,)), hand=((False,), (False,))):
    return {"pinch": jnp.array(pinch), "hand": jnp.array(hand)}


@pytest.mark.parametrize(
    "cube_z, receiver_weld, giver_weld, touch, expected",
    [
        (1.0, True, False, _touch(), True),  # handed over and lifted
        (1.0, False, False, _touch(pinch=((True,), (False,))), True),  # receiver pinch only
        (1.0, True, True, _touch(), False),  # both still hold it
        (1.0, True, False, _touch(pinch=((True,), (True,))), False),  # giver still pinches
        (1.0, True, False, _touch(hand=((True,), (True,))), False),  # giver still touches it
        (1.0, False, True, _touch(), False),  # only the giver holds it
        (TABLE + 0.025 + 0.04, True, False, _touch(), False),  # held but only 4 cm up
        (TABLE + 0.025 + 0.06, True, False, _touch(), True),  # 6 cm up is enough
    ],
)
def test_handover_success_needs_the_receiver_only(
    cube_z, receiver_weld, giver_weld, touch, expected
):
    cfg = handover.default_config()
    info = _handover_info(cube_z, receiver_weld, giver_weld)
    assert bool(handover.success(cfg, None, None, info, touch)) is expected


def test_side_quat_points_the_hand_sideways_with_fingers_along_x():
    for yaw in (0.0, 0.3, -0.2):
        q = np.asarray(handover.side_quat(jnp.float32(yaw), 1.0))
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, np.roll(q, 1))
        mat = mat.reshape(3, 3)
        ex = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        ey = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        np.testing.assert_allclose(mat[:, 2], -ey, atol=1e-6)  # approach along -y
        np.testing.assert_allclose(mat[:, 1], ex, atol=1e-6)  # fingers slide along x
        np.testing.assert_allclose(np.linalg.det(mat), 1.0, atol=1e-6)


def test_handover_expert_meets_with_crossed_hands_and_releases():
    cfg = handover.default_config()
    plan_fn = jax.jit(lambda k: handover.expert(cfg, None, _fake_state(*_handover_reset(k, cfg))))
    for key in KEYS[:4]:
        plan = np.asarray(plan_fn(key))
        assert plan.shape[0] <= cfg.max_episode_steps
        assert np.all(np.isfinite(plan))
        # The moment the receiver closes, the giver is still closed and holds the cube above it.
        closing = np.nonzero(plan[:, 0, 7] < 0.5)[0][0]
        assert plan[closing, 1, 7] < 0.5
        receiver, giver = plan[closing, 0], plan[closing, 1]
        np.testing.assert_allclose(receiver[:2], giver[:2], atol=1e-5)  # same vertical line
        # The receiver's finger pads (+-FINGER_HALF[0] across its grasp point, the hand lying
        # sideways) stay below the giver's fingertips (7 mm below its grasp point).
        gap = (giver[2] - 0.007) - (receiver[2] + robot.FINGER_HALF[0])
        assert gap > 0.005, gap
        # The hands are turned 90 degrees apart (one points down, the other sideways).
        zr, zg = np.zeros(9), np.zeros(9)
        mujoco.mju_quat2Mat(zr, np.roll(receiver[3:7], 1))
        mujoco.mju_quat2Mat(zg, np.roll(giver[3:7], 1))
        assert abs(np.dot(zr.reshape(3, 3)[:, 2], zg.reshape(3, 3)[:, 2])) < 1e-5
        # The plan ends with the giver open and away, the receiver closed and higher.
        assert plan[-1, 1, 7] > 0.5 and plan[-1, 0, 7] < 0.5
        assert plan[-1, 1, 2] > giver[2] + 0.05 and plan[-1, 0, 2] > receiver[2]


def _handover_reset(key, cfg):
    qpos, extra = handover.init(key, cfg)
    return _poses_from_qpos(qpos), extra


# ---------------------------------------------------------------------------------------------
# sweep_to_dustpan: layout


def test_dirt_positions_are_separate_and_in_the_region():
    cfg = sweep.default_config()
    xy = np.asarray(jax.jit(jax.vmap(lambda k: sweep.dirt_positions(k, cfg)))(KEYS))
    assert xy.shape == (64, sweep.NUM_DIRT, 2)
    gaps = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1) + np.eye(sweep.NUM_DIRT)
    assert gaps.min() >= 2 * cfg.dirt_radius + 0.002 - 1e-6  # never overlapping
    half = 1.5 * cfg.dirt_cell
    assert np.all(np.abs(xy - np.asarray(cfg.dirt_center)) <= half)
    assert len({tuple(np.round(x.ravel(), 4)) for x in xy}) == 64  # every key differs


def test_sweep_init_places_everything_on_the_table_and_nothing_in_the_pan():
    cfg = sweep.default_config()
    qpos, extra = jax.jit(jax.vmap(lambda k: sweep.init(k, cfg)))(KEYS)
    qpos, ws_yaw = np.asarray(qpos), np.asarray(extra["workspace_yaw"])
    assert qpos.shape == (64, 2 + sweep.NUM_DIRT, 7)
    np.testing.assert_allclose(qpos[:, :2, 2], TABLE, atol=1e-6)  # broom and pan bottoms
    np.testing.assert_allclose(qpos[:, 2:, 2], TABLE + cfg.dirt_radius, atol=1e-6)
    np.testing.assert_allclose(qpos[:, :, 4:6], 0.0, atol=1e-6)  # upright: yaw only
    assert np.all(np.abs(_wrap(_yaw(qpos[:, 0, 3:]) - ws_yaw)) <= cfg.broom_yaw_range + 1e-5)
    pan_rel = _wrap(_yaw(qpos[:, 1, 3:]) - ws_yaw - np.pi / 2)
    assert np.all(np.abs(pan_rel) <= cfg.pan_yaw_range + 1e-5)
    assert np.all(qpos[:, 0, 1] < qpos[:, 2:, 1].min(-1))  # broom on the right of the dirt
    assert np.all(qpos[:, 1, 1] > qpos[:, 2:, 1].max(-1))  # dustpan on the left
    poses = jax.vmap(_poses_from_qpos)(jnp.asarray(qpos))
    inside = jax.vmap(lambda p: sweep.inside_pan(cfg, p[1], p[2:, :3]))(poses)
    assert not np.asarray(inside).any()
    # The broom head's footprint is clear of every particle.
    head = np.asarray(cfg.broom_head_half)[:2] + cfg.dirt_radius
    yaw = _yaw(qpos[:, 0, 3:])
    rel = _to_workspace(qpos[:, 2:, :2], qpos[:, 0, :2], yaw)
    assert not np.any(np.all(np.abs(rel) <= head, axis=-1))


# ---------------------------------------------------------------------------------------------
# sweep_to_dustpan: success


def _pan_pose(yaw=0.3, xy=(0.45, 0.2)):
    q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])  # wxyz
    return jnp.asarray([*xy, TABLE, *np.roll(q, -1)], jnp.float32)


def _in_pan(pan, local):
    """World points of pan-frame points (k, 3)."""
    yaw = float(_yaw(np.roll(np.asarray(pan[3:7]), 1)))
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return jnp.asarray(np.asarray(pan[:3]) + np.asarray(local) @ rot.T, jnp.float32)


def test_inside_pan_is_the_interior_volume():
    cfg = sweep.default_config()
    pan = _pan_pose()
    px, py = cfg.pan_half
    w, r, h = cfg.pan_wall_thickness, cfg.dirt_radius, cfg.pan_wall_height
    z = cfg.pan_plate_thickness + r
    local = [
        ((0.0, 0.0, z), True),
        ((-px + r + 0.002, 0.0, z), True),  # just past the lip
        ((px - w - 0.002, py - w - 0.002, z), True),  # back corner
        ((-px + r - 0.003, 0.0, z), False),  # centre not a radius past the lip
        ((-px - 0.03, 0.0, r), False),  # in front of the pan on the table
        ((px + 0.01, 0.0, z), False),  # behind the back wall
        ((0.0, py + 0.01, z), False),  # beside a side wall
        ((0.0, 0.0, h + r + 0.01), False),  # above the walls
    ]
    points = _in_pan(pan, [p for p, _ in local])
    got = np.asarray(sweep.inside_pan(cfg, pan, points))
    np.testing.assert_array_equal(got, [e for _, e in local])


def test_sweep_success_needs_all_five_particles_inside():
    cfg = sweep.default_config()
    pan = _pan_pose(yaw=-0.4, xy=(0.5, 0.15))
    z = cfg.pan_plate_thickness + cfg.dirt_radius
    inside = _in_pan(pan, [(-0.02 + 0.01 * i, -0.05 + 0.025 * i, z) for i in range(5)])
    broom = jnp.array([0.4, -0.2, TABLE, 0.0, 0.0, 0.0, 1.0])
    dirt = jnp.concatenate([inside, jnp.tile(jnp.array([[0.0, 0.0, 0.0, 1.0]]), (5, 1))], -1)
    poses = jnp.concatenate([broom[None], pan[None], dirt])
    assert bool(sweep.success(cfg, None, None, {"object_pose": poses}, None))
    for i in range(5):
        moved = poses.at[2 + i, :3].set(_in_pan(pan, [(-cfg.pan_half[0] - 0.02, 0.0, 0.009)])[0])
        assert not bool(sweep.success(cfg, None, None, {"object_pose": moved}, None)), i


# ---------------------------------------------------------------------------------------------
# sweep_to_dustpan: the curved sweep


def _hand_x(quat_xyzw):
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.roll(np.asarray(quat_xyzw), 1))
    return mat.reshape(3, 3)[:, 0]


def test_arc_sweep_is_a_circular_arc_with_the_head_radial():
    yaw = 1.9
    e_x = jnp.array([np.cos(yaw), np.sin(yaw)])
    e_y = jnp.array([-np.sin(yaw), np.cos(yaw)])
    center, radius, alpha0 = jnp.array([0.3, 0.05]), 0.22, 0.9
    poses = np.asarray(sweep.arc_sweep(center, e_x, e_y, radius, alpha0, 25, 0.9))
    assert poses.shape == (25, 8)
    rel = poses[:, :2] - np.asarray(center)
    np.testing.assert_allclose(np.linalg.norm(rel, axis=-1), radius, atol=1e-5)
    np.testing.assert_allclose(poses[-1, :2], np.asarray(center - radius * e_y), atol=1e-5)
    assert np.all(poses[:, 7] == 0.0) and np.allclose(poses[:, 2], 0.9)
    for pose, r in zip(poses, rel, strict=True):
        hand_x = _hand_x(pose[3:7])
        assert abs(hand_x[2]) < 1e-5  # hand still pointing down
        assert abs(abs(np.dot(hand_x[:2], r / np.linalg.norm(r))) - 1.0) < 1e-4  # radial head
    # Curved, not straight: the chord's sagitta is centimetres, and the heading turns by alpha0.
    chord = poses[-1, :2] - poses[0, :2]
    normal = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
    sagitta = np.max(np.abs((poses[:, :2] - poses[0, :2]) @ normal))
    assert sagitta > 0.02
    turn = _wrap(np.arctan2(*_hand_x(poses[-1, 3:7])[1::-1]) - np.arctan2(
        *_hand_x(poses[0, 3:7])[1::-1]))  # fmt: skip
    first = alpha0 * (1 - float(common.smoothstep(1 / 25)))  # the first pose is one step in
    np.testing.assert_allclose(abs(turn), first, atol=1e-4)
    # Moving towards the dustpan (along e_x) at the end.
    step = poses[-1, :2] - poses[-2, :2]
    assert np.dot(step, np.asarray(e_x)) > 0.99 * np.linalg.norm(step)


def test_sweep_expert_covers_every_particle():
    """On 64 layouts, the planned arc starts behind all dirt and its head band covers it."""
    cfg = sweep.default_config()
    grasp_z = sweep.broom_grasp_z(cfg)

    def plan_of(key):
        qpos, extra = sweep.init(key, cfg)
        poses = _poses_from_qpos(qpos)
        return sweep.expert(cfg, None, _fake_state(poses, extra)), poses

    plans, poses = jax.jit(jax.vmap(plan_of))(KEYS)
    plans, poses = np.asarray(plans), np.asarray(poses)
    assert plans.shape[1] <= cfg.max_episode_steps and np.all(np.isfinite(plans))
    hx, hy, _ = cfg.broom_head_half
    r = cfg.dirt_radius
    for plan, pose in zip(plans, poses, strict=True):
        right, left = plan[:, 1], plan[:, 0]
        # Sweeping: the steps with the head down again after the broom was grasped and lifted.
        grasped = np.nonzero(right[:, 7] < 0.5)[0][0]
        lifted = grasped + np.nonzero(right[grasped:, 2] > TABLE + grasp_z + 0.02)[0][0]
        low = lifted + np.nonzero(right[lifted:, 2] < TABLE + grasp_z + 0.01)[0]
        sweep_part = right[low[0] : low[-1] + 1]
        # The head's bottom stays above the table while sweeping (the hand never pushes it in).
        assert np.all(sweep_part[:, 2] - grasp_z > TABLE + 0.002)
        # Every particle lies in the band the head face sweeps through, ahead of its start:
        # where the head's face line passes the particle, the particle is within its width.
        axes = np.stack([_hand_x(q)[:2] for q in sweep_part[:, 3:7]])  # (S, 2) head axis
        normals = np.stack([-axes[:, 1], axes[:, 0]], axis=-1)
        for p in pose[2:, :2]:
            rel = p - sweep_part[:, :2]  # (S, 2) from the head centre
            along, across = np.sum(rel * axes, -1), np.sum(rel * normals, -1)
            assert abs(across[0]) > hy + r  # not under the head when it comes down
            assert np.any(np.sign(across) != np.sign(across[0]))  # the head passes it
            reached = np.argmax(np.sign(across) != np.sign(across[0]))
            assert abs(along[reached]) <= hx - r + 1e-3  # within the head's width
        # The sweep is curved: the head turns by a sizeable angle on its way to the dustpan.
        turn = np.abs(_wrap(np.arctan2(axes[:, 1], axes[:, 0]) - np.arctan2(*axes[0, ::-1])))
        assert 0.3 - 1e-4 <= turn.max() <= np.pi / 2
        # The dustpan hand stays closed and still during the sweep.
        assert np.all(left[low[0] :, 7] == 0.0)
        np.testing.assert_allclose(left[low[0] :, :3] - left[low[0], :3], 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# sweep_to_dustpan: model and physics (C MuJoCo)


def test_sweep_contacts_are_few_and_only_where_needed(sweep_env):
    m, si = sweep_env.mj_model, sweep_env.scene
    seg = si.geom_segment
    hand = {int(g): a for a in range(2) for g in si.hand_geoms[a]}
    pairs = list(collision_driver.geom_pairs(m))
    assert len(pairs) <= 70  # compile time grows with the pair groups and their count
    by_kind = collections.Counter()
    for g1, g2, _ in pairs:
        offset = scene.OBJECT_SEGMENT_OFFSET
        objs = sorted(int(s) - offset for s in (seg[g1], seg[g2]) if s >= offset)
        for g, other in ((g1, g2), (g2, g1)):
            if g in hand:
                obj = int(seg[other]) - 3
                assert obj in (-3, -2, -1, 0, 1), m.geom(other).name  # hands never touch dirt
                if obj == 0:
                    assert hand[g] == 1  # the broom handle: right hand only
                if obj == 1:
                    assert hand[g] == 0  # the dustpan handle: left hand only
        if len(objs) == 2 and objs[0] == 0:
            assert objs[1] >= 2  # the broom touches dirt, not the dustpan
        by_kind[tuple(objs)] += 1
    dirt = range(2, 2 + sweep.NUM_DIRT)
    assert all(by_kind[(0, d)] == 1 for d in dirt)  # each particle: the broom head
    assert all(by_kind[(1, d)] == 4 for d in dirt)  # plate, back wall, two side walls
    assert all(by_kind[(a, b)] == 1 for a in dirt for b in dirt if a < b)  # dirt on dirt


def _settled_data(env, key):
    """C MuJoCo data of a reset layout (arms at home, objects from init)."""
    m, si = env.mj_model, env.scene
    qpos, _ = sweep.init(key, env.config)
    d = mujoco.MjData(m)
    d.qpos[:] = si.home_qpos
    for j, adr in enumerate(si.object_qpos_adr):
        d.qpos[adr : adr + 7] = np.asarray(qpos[j])
    d.mocap_pos[si.mocap_id] = si.home_tcp_pos
    d.mocap_quat[si.mocap_id] = np.roll(si.home_tcp_quat, 1, axis=-1)
    d.ctrl[si.finger_actuator] = robot.FINGER_TRAVEL
    mujoco.mj_forward(m, d)
    return d


def test_layout_rests_still(sweep_env):
    """Broom standing, dustpan and dirt lying: nothing moves in 1 s of physics."""
    m, si = sweep_env.mj_model, sweep_env.scene
    for key in KEYS[:3]:
        d = _settled_data(sweep_env, key)
        start = d.xpos[si.object_body].copy()
        mujoco.mj_step(m, d, nstep=200)
        np.testing.assert_allclose(d.xpos[si.object_body], start, atol=2e-3)
        assert d.xmat[si.object_body[0]].reshape(3, 3)[2, 2] > 0.999  # broom upright


def test_pushed_dirt_slides_and_stops_instead_of_rolling(sweep_env):
    """A particle launched at 0.3 m/s stops within a few cm (friction, damped spin)."""
    m, si = sweep_env.mj_model, sweep_env.scene
    d = _settled_data(sweep_env, KEYS[0])
    adr, dof = si.object_qpos_adr[2], si.object_dof_adr[2]
    d.qpos[adr : adr + 3] = [0.75, -0.45, TABLE + sweep_env.config.dirt_radius]  # free spot
    d.qvel[dof] = 0.3
    mujoco.mj_forward(m, d)
    x0 = d.qpos[adr]
    mujoco.mj_step(m, d, nstep=200)  # 1 s
    travel = d.qpos[adr] - x0
    mu = sweep_env.config.dirt_friction
    assert 0.005 < travel < 2 * 0.3**2 / (2 * mu * 9.81)  # about the sliding distance
    assert np.linalg.norm(d.qvel[dof : dof + 6]) < 1e-3
