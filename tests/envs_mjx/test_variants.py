"""Generalisation variants: each changes what the policy sees and nothing the task checks.

Fast tests: model-level properties for every task and variant (compiled C models, no JAX
compile), observations of every variant on one task, and C MuJoCo physics parity between the
default scene and every variant that must not change the physics. The observation change of
every (task, variant) and the expert's success per variant through MJX are slow tests.
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx import base, registry, variants
from envs_mjx.scene import OBJECT_SEGMENT_OFFSET

# Every model array that shapes the dynamics of the task's bodies (visual ones excluded).
PHYSICS_FIELDS = (
    "body_mass", "body_inertia", "body_pos", "body_quat", "geom_size", "geom_pos",
    "geom_quat", "geom_friction", "geom_contype", "geom_conaffinity", "jnt_range",
    "dof_damping", "eq_data", "actuator_gainprm", "actuator_biasprm", "qpos0",
)  # fmt: skip
VISUAL_ONLY = ("unseen_color", "lighting_dark", "lighting_flicker", "distractors_few",
               "distractors_many")  # fmt: skip


def _model(task: str, variant: str) -> base.Env:
    return envs_mjx.load(task, variant=variant)


@pytest.fixture(scope="module")
def default_envs():
    return {t: _model(t, "default") for t in envs_mjx.ALL_TASKS}


def test_registry_lists_every_variant_and_group():
    assert set(variants.ALL_VARIANTS) == {
        "default", "unseen_color", "unseen_size", "lighting_dark", "lighting_flicker",
        "distractors_few", "distractors_many",
    }  # fmt: skip
    for group, names in variants.GROUPS.items():
        assert len(names) >= 2, group  # the issue asks for at least two settings each
    assert variants.expand(["lighting", "default"]) == ("lighting_dark", "lighting_flicker",
                                                        "default")  # fmt: skip
    assert variants.expand(["all"]) == variants.ALL_VARIANTS


def test_unknown_variant_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown variant 'foggy'.*lighting_dark"):
        envs_mjx.load("lift_ball", variant="foggy")


@pytest.mark.parametrize("task", envs_mjx.ALL_TASKS)
def test_every_task_variant_changes_the_model_as_documented(task, default_envs):
    ref = default_envs[task]
    seg = ref.scene.geom_segment
    tracked = np.flatnonzero(seg == OBJECT_SEGMENT_OFFSET + ref.tracked_object)
    assert tracked.size
    # unseen_color: exactly the tracked object's geoms change colour.
    env = _model(task, "unseen_color")
    changed = np.flatnonzero(np.any(env.mj_model.geom_rgba != ref.mj_model.geom_rgba, axis=1))
    np.testing.assert_array_equal(changed, tracked)
    np.testing.assert_allclose(env.mj_model.geom_rgba[tracked, :3],
                               np.tile(variants.UNSEEN_COLOR_RGB, (tracked.size, 1)),
                               atol=1e-6)  # fmt: skip
    # unseen_size: the tracked object's geoms shrink (and only its sizes change).
    env = _model(task, "unseen_size")
    for key in registry.task_def(task).size_keys:
        np.testing.assert_allclose(np.ravel(env.config[key]),
                                   np.ravel(ref.config[key]) * variants.UNSEEN_SCALE)  # fmt: skip
    size_changed = np.flatnonzero(
        np.any(~np.isclose(env.mj_model.geom_size, ref.mj_model.geom_size), axis=1)
    )
    assert size_changed.size and set(size_changed) <= set(tracked), (size_changed, tracked)
    # distractors: contact-free mocap bodies inside the crop box, segment 0 (background).
    for name, count in (("distractors_few", 2), ("distractors_many", 5)):
        env = _model(task, name)
        m = env.mj_model
        assert m.nbody == ref.mj_model.nbody + count and m.nmocap == ref.mj_model.nmocap + count
        geoms = [m.body(f"{variants.DISTRACTOR_PREFIX}{i}").geomadr[0] for i in range(count)]
        assert np.all(m.geom_contype[geoms] == 0) and np.all(m.geom_conaffinity[geoms] == 0)
        assert np.all(env.scene.geom_segment[geoms] == 0)
        np.testing.assert_array_equal(env.scene.geom_segment[: ref.mj_model.ngeom], seg)


def _c_trajectory(m: mujoco.MjModel, steps: int = 60) -> np.ndarray:
    """qpos of ``steps`` C MuJoCo steps from home with a fixed finger command."""
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    d.ctrl[:] = 0.01
    out = []
    for _ in range(steps):
        mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    return np.stack(out)


@pytest.mark.parametrize("task", envs_mjx.ALL_TASKS)
def test_visual_variants_leave_the_physics_unchanged(task, default_envs):
    ref = default_envs[task].mj_model
    ref_traj = _c_trajectory(ref)
    for name in VISUAL_ONLY:
        m = _model(task, name).mj_model
        for field in PHYSICS_FIELDS:
            a, b = getattr(ref, field), getattr(m, field)
            np.testing.assert_array_equal(a, b[: a.shape[0]], err_msg=f"{name}: {field}")
        assert m.nq == ref.nq and m.nv == ref.nv and m.neq == ref.neq
        # Same dynamics: identical C MuJoCo trajectories (distractors have no contacts).
        np.testing.assert_array_equal(_c_trajectory(m), ref_traj, err_msg=name)


def _obs(env, key):
    state = jax.jit(env.reset)(key)
    return jax.tree.map(np.asarray, state.obs), state


def _assert_obs_change(task: str, name: str, ref_obs: dict, obs: dict, env) -> None:
    """The variant's observation differs from the default's in the way it should."""
    col = np.abs(obs["colors"] - ref_obs["colors"]).mean()
    pts = np.abs(obs["points"] - ref_obs["points"]).mean()
    # Robot state is never affected.
    np.testing.assert_array_equal(obs["proprio"], ref_obs["proprio"])
    if name == "unseen_color":
        picked = obs["segment"] == OBJECT_SEGMENT_OFFSET + env.tracked_object
        assert picked.sum() >= 3, task  # a 5 cm cube gets ~8 of 2048 points
        np.testing.assert_allclose(obs["points"], ref_obs["points"])  # same geometry
        hue = obs["colors"][picked] / np.maximum(obs["colors"][picked].max(-1, keepdims=True),
                                                 1e-6)  # fmt: skip
        target = np.asarray(variants.UNSEEN_COLOR_RGB) / max(variants.UNSEEN_COLOR_RGB)
        np.testing.assert_allclose(hue, np.broadcast_to(target, hue.shape), atol=0.02)
    elif name == "lighting_dark":
        np.testing.assert_allclose(obs["points"], ref_obs["points"])
        np.testing.assert_allclose(obs["colors"], ref_obs["colors"] * variants.DARK_BRIGHTNESS,
                                   atol=1e-5)  # fmt: skip
    elif name == "lighting_flicker":
        np.testing.assert_allclose(obs["points"], ref_obs["points"])
        ratio = obs["colors"].sum() / ref_obs["colors"].sum()
        assert variants.FLICKER_RANGE[0] <= ratio <= variants.FLICKER_RANGE[1] and ratio < 0.999
    elif name.startswith("distractors"):
        assert pts > 1e-4, task
        # Distractor points are background and lie in the side strips.
        seg_ids = {int(s) for s in np.unique(obs["segment"])}
        assert seg_ids <= {int(s) for s in np.unique(ref_obs["segment"])}
    elif name == "unseen_size":
        assert pts > 1e-5 or col > 1e-5, task
        picked_ref = (ref_obs["segment"] == OBJECT_SEGMENT_OFFSET + env.tracked_object).sum()
        picked = (obs["segment"] == OBJECT_SEGMENT_OFFSET + env.tracked_object).sum()
        assert picked < picked_ref, (task, picked, picked_ref)  # a smaller object, fewer points


def _assert_same_resets(name: str, ref_state, state) -> None:
    """A variant resets the task's objects where the default scene does for the same key
    (its colours, light and distractors come from keys folded out of the reset key), so
    the scenes' success rates compare episodes of the same initial states."""
    ref, pose = np.asarray(ref_state.info["object_pose"]), np.asarray(state.info["object_pose"])
    if name == "unseen_size":  # a smaller object rests lower: the same place on the table
        np.testing.assert_allclose(pose[:, :2], ref[:, :2], atol=1e-6, err_msg=name)
    else:
        np.testing.assert_allclose(pose, ref, atol=1e-6, err_msg=name)


# One env compile per variant (CI time): the fast run takes two whose observation checks
# are exact; every variant of every task (flicker included) runs in the slow test below.
FAST_VARIANTS = ("lighting_dark", "distractors_many")


def test_variants_change_the_observation_of_lift_ball():
    key = jax.random.PRNGKey(5)
    ref_obs, ref_state = _obs(envs_mjx.load("lift_ball"), key)
    for name in FAST_VARIANTS:
        env = envs_mjx.load("lift_ball", variant=name)
        obs, state = _obs(env, key)
        _assert_obs_change("lift_ball", name, ref_obs, obs, env)
        _assert_same_resets(name, ref_state, state)


@pytest.mark.slow
def test_flicker_changes_every_step():
    env = envs_mjx.load("lift_ball", variant="lighting_flicker")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    sums = [float(state.obs["colors"].sum())]
    for _ in range(3):
        state = step(state, state.obs["proprio"])
        sums.append(float(state.obs["colors"].sum()))
    assert len({round(s, 3) for s in sums}) == len(sums), sums


@pytest.mark.slow
@pytest.mark.parametrize("task", envs_mjx.ALL_TASKS)
def test_every_variant_changes_the_observation_of_every_task(task):
    key = jax.random.PRNGKey(1)
    ref_obs, ref_state = _obs(envs_mjx.load(task), key)
    for name in variants.ALL_VARIANTS[1:]:
        env = envs_mjx.load(task, variant=name)
        obs, state = _obs(env, key)
        _assert_obs_change(task, name, ref_obs, obs, env)
        _assert_same_resets(name, ref_state, state)
