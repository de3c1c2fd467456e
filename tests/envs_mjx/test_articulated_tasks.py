"""Articulated objects: the scene/env extension, put_item_in_drawer and pick_laptop.

Geometry and physics are checked with C MuJoCo on the compiled models (cheap); one jitted
reset of the drawer task checks what only the MJX env does (mocap children, joint_qpos). The
expert rollouts are in test_tasks.py (parametrised over the registry).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import base, quaternions, registry, scene
from envs_mjx.tasks import common, pick_laptop, put_item_in_drawer

SMALL_OBS = {"camera_width": 8, "camera_height": 8, "num_points": 64}
DRAWER = put_item_in_drawer


@pytest.fixture(scope="module")
def drawer_env():
    return registry.load(DRAWER.NAME, **SMALL_OBS)


@pytest.fixture(scope="module")
def laptop_env():
    return registry.load(pick_laptop.NAME, **SMALL_OBS)


def _poses(m, d, bodies):
    """(n, 7) [xyz, quat xyzw] of bodies from C MuJoCo data."""
    return np.concatenate([d.xpos[bodies], np.roll(d.xquat[bodies], -1, axis=-1)], axis=-1)


def _home_data(env):
    """C MuJoCo data at the env's home state: arms at home, their mocap targets on the hands."""
    m, si = env.mj_model, env.scene
    d = mujoco.MjData(m)
    d.qpos[:] = si.home_qpos
    d.mocap_pos[si.mocap_id] = si.home_tcp_pos
    d.mocap_quat[si.mocap_id] = np.roll(si.home_tcp_quat, 1, axis=-1)
    mujoco.mj_forward(m, d)
    return d


def _place_cabinet(env, d, pos, yaw):
    cab = env.mj_model.body(DRAWER.CABINET).mocapid[0]
    d.mocap_pos[cab] = pos
    d.mocap_quat[cab] = quaternions.yaw_quat_wxyz_tuple(yaw)


# ---------------------------------------------------------------------------------------------
# The extension: non-free objects, task joints, segments, mocap children.


def test_scene_info_describes_articulated_objects(drawer_env, laptop_env):
    si, m = drawer_env.scene, drawer_env.mj_model
    assert drawer_env.n_objects == 4
    np.testing.assert_array_equal(si.free_objects, [0])
    assert si.object_qpos_adr[0] == m.joint("cube_joint").qposadr[0]
    assert np.all(si.object_qpos_adr[1:] == -1) and np.all(si.object_dof_adr[1:] == -1)
    assert si.task_joint_names == tuple(f"{n}_slide" for n in DRAWER.DRAWERS)
    for name, adr in zip(si.task_joint_names, si.task_joint_qpos_adr, strict=True):
        assert m.joint(name).qposadr[0] == adr
    assert si.grasp_eq.shape == (2, 4)
    lsi = laptop_env.scene
    assert lsi.task_joint_names == (pick_laptop.HINGE,) and laptop_env.n_objects == 1
    # Tasks with loose objects only have no task joints.
    assert registry.load("lift_ball", **SMALL_OBS).scene.task_joint_names == ()


def test_segments_follow_the_nearest_object(drawer_env, laptop_env):
    m, seg = drawer_env.mj_model, drawer_env.scene.geom_segment
    for g in range(m.ngeom):
        name = m.geom(g).name
        if name.startswith(DRAWER.CABINET):
            assert seg[g] == 0, name  # the carcass is background
        for v, drawer in enumerate(DRAWER.DRAWERS):
            if name.startswith(drawer):
                assert seg[g] == 4 + v, name
    assert seg[m.geom("cube_geom").id] == 3
    lm, lseg = laptop_env.mj_model, laptop_env.scene.geom_segment
    assert lseg[lm.geom("laptop_base").id] == 3
    assert lseg[lm.geom("laptop_lid_geom").id] == 3  # the lid belongs to the laptop


def test_unlisted_free_body_is_an_error():
    def add_objects(spec):
        for name in ("a", "b"):
            body = spec.worldbody.add_body(name=name, pos=[0.5, 0.0, 0.8])
            body.add_freejoint(name=f"{name}_joint")
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0])
        return ["a"]

    with pytest.raises(ValueError, match="b_joint"):
        scene.build_scene(add_objects)


def test_carry_mocap_children_matches_c_mujoco():
    """MJX places a mocap body's children from the model pose; the fix follows the mocap."""
    xml = """
    <mujoco><worldbody>
      <body name="cab" mocap="true" pos="0.5 0 0">
        <geom type="box" size=".1 .1 .1" contype="0" conaffinity="0"/>
        <body name="drawer" pos="-0.05 0 0.1">
          <joint type="slide" axis="-1 0 0" range="0 .2"/>
          <geom type="box" size=".05 .05 .02"/>
        </body>
      </body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    d.mocap_pos[0] = [0.3, 0.2, 0.1]
    d.mocap_quat[0] = quaternions.yaw_quat_wxyz_tuple(0.4)
    d.qpos[0] = 0.05
    mujoco.mj_kinematics(m, d)
    mx = mjx.put_model(m)
    carriers = base.mocap_parents(m)
    np.testing.assert_array_equal(carriers, [1])
    dx = mjx.make_data(mx).replace(
        qpos=jnp.asarray(d.qpos),
        mocap_pos=jnp.asarray(d.mocap_pos),
        mocap_quat=jnp.asarray(d.mocap_quat),
    )

    @jax.jit
    def drawer_pos(dx):
        plain = mjx.kinematics(mx, dx).xpos[2]
        fixed = mjx.kinematics(base.carry_mocap_children(mx, dx, carriers), dx).xpos[2]
        return plain, fixed

    plain, fixed = drawer_pos(dx)
    np.testing.assert_allclose(fixed, d.xpos[2], atol=1e-6)
    assert np.linalg.norm(np.asarray(plain) - d.xpos[2]) > 0.1  # the bug the fix works around


@pytest.fixture(scope="module")
def drawer_reset(drawer_env):
    reset = jax.jit(drawer_env.reset)
    states = [reset(k) for k in jax.random.split(jax.random.PRNGKey(3), 3)]
    return jax.tree.map(lambda *x: np.stack(x), *states)


def test_reset_places_cabinet_drawers_and_cube(drawer_env, drawer_reset):
    """One jitted reset: joint_qpos, mocap placement and the carried drawers agree with C MuJoCo."""
    env, states = drawer_env, drawer_reset
    m, si = env.mj_model, env.scene
    d = mujoco.MjData(m)
    batch_info = jax.tree.map(np.asarray, states.info)
    for e in range(3):
        info = {k: v[e] for k, v in batch_info.items()}
        qpos = np.asarray(states.data.qpos[e])
        np.testing.assert_allclose(qpos[si.task_joint_qpos_adr], info["drawer_ajar"], atol=1e-6)
        assert np.all((info["drawer_ajar"] >= 0) & (info["drawer_ajar"] <= env.config.drawer_ajar))
        d.qpos[:] = qpos
        d.mocap_pos[:] = np.asarray(states.data.mocap_pos[e])
        d.mocap_quat[:] = np.asarray(states.data.mocap_quat[e])
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(
            info["object_pose"], _poses(m, d, si.object_body), atol=2e-5
        )  # MJX poses (drawers carried by the mocap cabinet) == C MuJoCo's
        cab = m.body(DRAWER.CABINET).id
        np.testing.assert_allclose(d.xpos[cab], info["cabinet_pos"], atol=1e-6)
        # The instruction names a drawer; nothing is inside it yet.
        assert 0 <= info["instruction"] < len(DRAWER.INSTRUCTIONS)
        assert not bool(states.metrics["success"][e])
    # Different keys give different layouts.
    assert np.ptp(np.asarray(states.info["cabinet_pos"])[:, 0]) > 1e-3


# ---------------------------------------------------------------------------------------------
# put_item_in_drawer.


def test_instructions_name_their_variation():
    assert len(DRAWER.INSTRUCTIONS) % 3 == 0
    for i, text in enumerate(DRAWER.INSTRUCTIONS):
        named = [v for v in DRAWER.VARIATIONS if f" {v} " in f" {text} "]
        assert named == [DRAWER.VARIATIONS[int(DRAWER.variation(jnp.int32(i)))]], text


def test_drawers_within_reach(drawer_env):
    """Every handle, closed or pulled open, lies inside the clamped target box."""
    config = drawer_env.config
    g = DRAWER.drawer_geometry(config)
    for v in range(3):
        z = scene.TABLE_TOP_Z + g["pos"][2] + DRAWER.drawer_level(config, v) + g["handle"][2]
        assert scene.REACH_LO[2] + 0.03 < z < scene.REACH_HI[2] - 0.2
    assert scene.TABLE_TOP_Z + DRAWER.cabinet_height(config) + 0.1 < scene.REACH_HI[2]


def _drop_cube(env, drawer_index, opening, yaw, seconds=1.0):
    """C MuJoCo: cabinet at (0.6, -0.1) turned by yaw, drawer opened, cube dropped over it."""
    m, si, config = env.mj_model, env.scene, env.config
    d = _home_data(env)
    _place_cabinet(env, d, [0.6, -0.1, scene.TABLE_TOP_Z], yaw)
    d.qpos[si.task_joint_qpos_adr[drawer_index]] = opening
    mujoco.mj_kinematics(m, d)
    drawer = si.object_body[1 + drawer_index]
    g = DRAWER.drawer_geometry(config)
    spot = np.array(
        [
            config.expert_open - g["half"][0] - config.expert_place,
            0.0,
            g["inner_lo"][2] + config.cube_half + 0.01,
        ]
    )
    cube_pos = d.xpos[drawer] + d.xmat[drawer].reshape(3, 3) @ spot
    adr = si.object_qpos_adr[0]
    d.qpos[adr : adr + 3] = cube_pos
    d.qpos[adr + 3 : adr + 7] = quaternions.yaw_quat_wxyz_tuple(yaw)
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
    return _poses(m, d, si.object_body)


def _success(env, poses, instruction):
    info = {"object_pose": jnp.asarray(poses, jnp.float32), "instruction": jnp.int32(instruction)}
    return bool(DRAWER.success(env.config, env.scene, None, info, None))


@pytest.mark.parametrize("drawer_index", [0, 1, 2])
def test_cube_in_drawer_succeeds_only_for_that_drawer(drawer_env, drawer_index):
    poses = _drop_cube(drawer_env, drawer_index, 0.17, yaw=0.15)
    # The cube came to rest on the drawer's bottom, inside it.
    g = DRAWER.drawer_geometry(drawer_env.config)
    drawer = poses[1 + drawer_index]
    assert abs(poses[0, 2] - (drawer[2] + g["inner_lo"][2] + drawer_env.config.cube_half)) < 3e-3
    for instruction in range(len(DRAWER.INSTRUCTIONS)):
        named = int(DRAWER.variation(jnp.int32(instruction)))
        assert _success(drawer_env, poses, instruction) == (named == drawer_index)


def test_cube_outside_the_drawer_is_no_success(drawer_env):
    config = drawer_env.config
    poses = _drop_cube(drawer_env, 2, 0.17, yaw=0.0, seconds=0.01)
    g = DRAWER.drawer_geometry(config)
    drawer = poses[3]
    inside = drawer[:3] + np.array([-0.05, 0.0, g["inner_lo"][2] + config.cube_half])
    assert bool(DRAWER.in_drawer(config, jnp.asarray(drawer), jnp.asarray(inside)))
    for shift in ([0.0, g["inner_hi"][1] + 0.01, 0.0], [0.0, 0.0, 0.1], [-0.2, 0.0, 0.0]):
        point = inside + np.array(shift)
        assert not bool(DRAWER.in_drawer(config, jnp.asarray(drawer), jnp.asarray(point))), shift
    # On the table in front of the cabinet: not in any drawer.
    on_table = poses.copy()
    on_table[0, :3] = [0.35, 0.2, scene.TABLE_TOP_Z + config.cube_half]
    assert not any(_success(drawer_env, on_table, i) for i in range(3))


def test_drawer_slides_smoothly_and_stops(drawer_env):
    """A pull on the handle opens the drawer along the cabinet's front axis up to its limit."""
    m, si, config = drawer_env.mj_model, drawer_env.scene, drawer_env.config
    d = _home_data(drawer_env)
    yaw = -0.2
    _place_cabinet(drawer_env, d, [0.6, -0.1, scene.TABLE_TOP_Z], yaw)
    drawer = si.object_body[2]  # middle
    adr, dof = si.task_joint_qpos_adr[1], si.task_joint_dof_adr[1]
    mujoco.mj_forward(m, d)
    start = d.xpos[drawer].copy()
    out = np.array([-np.cos(yaw), -np.sin(yaw), 0.0])
    force = np.zeros(6)
    force[:3] = 5.0 * out
    openings = []
    for i in range(1000):  # 5 s: pull for 1 s, then let go
        d.xfrc_applied[drawer] = force if i < 200 else 0.0
        mujoco.mj_step(m, d)
        openings.append(d.qpos[adr])
    openings = np.asarray(openings)
    assert openings[199] > 0.05  # pulled out
    assert openings.max() <= config.drawer_travel + 0.005  # stopped by the limit
    assert abs(d.qvel[dof]) < 1e-3  # damping brought it to rest
    moved = d.xpos[drawer] - start
    np.testing.assert_allclose(moved / np.linalg.norm(moved), out, atol=1e-6)
    other = [d.qpos[si.task_joint_qpos_adr[k]] for k in (0, 2)]
    np.testing.assert_allclose(other, 0.0, atol=1e-9)


def test_init_randomises_layout(drawer_env):
    config = drawer_env.config
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    qpos, extra = jax.jit(jax.vmap(lambda k: DRAWER.init(k, config)))(keys)
    assert qpos.shape == (16, 1, 7)
    assert np.ptp(np.asarray(extra["cabinet_yaw"])) > 0.05
    assert np.all(np.abs(np.asarray(extra["cabinet_yaw"])) <= config.workspace_yaw)
    assert np.ptp(np.asarray(qpos[:, 0, 0])) > 0.02
    np.testing.assert_allclose(qpos[:, 0, 2], scene.TABLE_TOP_Z + config.cube_half)
    # The cube starts clear of the cabinet: left of its left side.
    cube_local = np.asarray(
        common.rotate_xy(qpos[:, 0, :2] - extra["cabinet_pos"][:, :2], -extra["cabinet_yaw"])
    )
    assert np.all(cube_local[:, 1] - config.cube_half > config.cabinet_half[1] + 0.05)
    joints = DRAWER.joint_qpos(config, jax.tree.map(lambda x: x[0], extra))
    assert set(joints) == set(drawer_env.scene.task_joint_names)


# ---------------------------------------------------------------------------------------------
# pick_laptop.


def test_lid_corners_match_mujoco(laptop_env):
    m, si, config = laptop_env.mj_model, laptop_env.scene, laptop_env.config
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    lid = m.geom("laptop_lid_geom")
    hinge_adr = si.task_joint_qpos_adr[0]
    adr = si.object_qpos_adr[0]
    for _ in range(4):
        d.qpos[:] = si.home_qpos
        quat = rng.normal(size=4)
        d.qpos[adr : adr + 7] = [*rng.uniform(0.3, 0.9, 3), *(quat / np.linalg.norm(quat))]
        d.qpos[hinge_adr] = rng.uniform(0.0, config.lid_range)
        mujoco.mj_kinematics(m, d)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        want = d.geom_xpos[lid.id] + (signs * lid.size) @ d.geom_xmat[lid.id].reshape(3, 3).T
        pose = _poses(m, d, si.object_body)[0]
        got = pick_laptop.lid_corners(config, jnp.asarray(pose), jnp.float32(d.qpos[hinge_adr]))
        np.testing.assert_allclose(got, want, atol=1e-5)


def test_closed_laptop_rests_and_success_needs_the_lid_lifted(laptop_env):
    m, si, config = laptop_env.mj_model, laptop_env.scene, laptop_env.config
    d = _home_data(laptop_env)
    for _ in range(200):  # 1 s on the table
        mujoco.mj_step(m, d)
    hinge = d.qpos[si.task_joint_qpos_adr[0]]
    assert abs(hinge) < 2e-3  # the joint limit holds the closed lid on the base
    adr = si.object_qpos_adr[0]
    assert abs(d.qpos[adr + 2] - scene.TABLE_TOP_Z) < 2e-3  # resting on the table

    def success(z_offset, angle):
        pose = _poses(m, d, si.object_body)
        pose[0, 2] = scene.TABLE_TOP_Z + z_offset
        data = type("D", (), {"qpos": jnp.asarray(d.qpos).at[si.task_joint_qpos_adr[0]].set(angle)})
        info = {"object_pose": jnp.asarray(pose, jnp.float32)}
        return bool(pick_laptop.success(config, si, data, info, None))

    lid_bottom = 2 * config.base_half[2]  # closed lid's lowest face above the base bottom
    assert not success(0.0, 0.0)
    assert not success(config.lift_height - lid_bottom - 0.01, 0.0)
    assert success(config.lift_height - lid_bottom + 0.01, 0.0)
    # A lid hanging open below the threshold does not count.
    assert not success(config.lift_height - lid_bottom + 0.01, -0.5)
