"""Every registered task: registry, interface shapes, jitted reset/step, and the expert.

The expert test compiles one batched rollout per task (reset + step + plan in one program)
and runs a full episode on 2 seeds; that compile dominates (about a minute per task on CPU).
"""

import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from envs_mjx import base, registry, scene
from envs_mjx.rollout import expert_policy, rollout

TASKS = registry.ALL_TASKS


def test_registry_lists_the_first_three_tasks():
    assert set(TASKS) >= {"lift_ball", "push_box", "lift_tray"}


def test_package_reexports_the_api():
    # In a fresh interpreter: under pytest the tests/envs_mjx folder shadows the package name.
    code = (
        "import envs_mjx, envs_mjx.registry as r; "
        "assert envs_mjx.ALL_TASKS == r.ALL_TASKS; "
        "assert all(callable(f) for f in (envs_mjx.load, envs_mjx.rollout)); "
        "assert envs_mjx.State is envs_mjx.base.State"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_unknown_task_lists_all_tasks():
    with pytest.raises(ValueError) as err:
        registry.load("lift_elephant")
    for name in TASKS:
        assert name in str(err.value)


def test_unknown_config_key_is_an_error():
    with pytest.raises(ValueError, match="num_pointz"):
        registry.load("lift_ball", num_pointz=5)
    with pytest.raises(ValueError, match="bogus"):
        registry.load("lift_ball", config={"bogus": 1})


def test_bad_config_values_are_errors():
    with pytest.raises(ValueError, match="control_dt"):
        registry.load("lift_ball", control_dt=0.0123)
    with pytest.raises(ValueError, match="grasp_mode"):
        registry.load("lift_ball", grasp_mode="glue")
    with pytest.raises(ValueError, match="ray_caster"):
        registry.load("lift_ball", ray_caster="optix")


def test_overrides_apply_and_defaults_stay_untouched():
    env = registry.load("lift_ball", num_points=128, config={"camera_width": 16})
    assert env.config.num_points == 128 and env.config.camera_width == 16
    assert registry.default_config("lift_ball").num_points == 2048


@pytest.mark.parametrize("name", TASKS)
def test_static_description(name):
    env = registry.load(name)
    assert env.name == name
    assert env.action_shape == (2, 8)
    assert len(env.instructions) >= 1 and all(isinstance(s, str) for s in env.instructions)
    assert 0 <= env.tracked_object < env.n_objects
    assert env.scene.n_objects == env.n_objects
    assert isinstance(env.config, ml_collections.ConfigDict)
    np.testing.assert_allclose(env.substeps * env.mj_model.opt.timestep, env.control_dt)
    assert env.max_episode_steps >= 1


def _expected_shapes(env):
    n, num_points = env.n_objects, env.config.num_points
    obs = {
        "points": ((num_points, 3), jnp.float32),
        "colors": ((num_points, 3), jnp.float32),
        "segment": ((num_points,), jnp.int32),
        "proprio": ((2, 8), jnp.float32),
        "joint_pos": ((18,), jnp.float32),
        "joint_vel": ((18,), jnp.float32),
    }
    info = {
        "object_pose": ((n, 7), jnp.float32),
        "instruction": ((), jnp.int32),
        "step": ((), jnp.int32),
        "grasp": ((2, n), jnp.bool_),
    }
    return obs, info


@pytest.mark.parametrize("name", TASKS)
def test_interface_shapes(name):
    """Shapes and dtypes of reset / step / expert_plan, by abstract evaluation (no compile)."""
    env = registry.load(name)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    nxt = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((2, 8), jnp.float32))
    plan = jax.eval_shape(env.expert_plan, state)
    assert plan.shape == (env.max_episode_steps, 2, 8)
    obs_spec, info_spec = _expected_shapes(env)
    for s in (state, nxt):
        for key, (shape, dtype) in obs_spec.items():
            assert s.obs[key].shape == shape and s.obs[key].dtype == dtype, key
        for key, (shape, dtype) in info_spec.items():
            assert s.info[key].shape == shape and s.info[key].dtype == dtype, key
        assert set(s.metrics) >= {"success", "table_contacts"}
        assert s.reward.shape == () and s.done.shape == ()
    # step keeps the state's structure, so it can be scanned.
    assert jax.tree.structure(state) == jax.tree.structure(nxt)
    with pytest.raises(ValueError, match=r"\(2, 8\)"):
        jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((8,), jnp.float32))


# CI time: one expert rollout (~65 s of CPU compile) in the default run; the other six
# tasks' rollouts (65-80 s each) only under `pytest -m slow tests/envs_mjx/test_tasks.py`,
# to keep CI under 25 minutes. Their success rules and scenes have cheap tests of their own
# (test_free_object_tasks.py, test_articulated_tasks.py), and the experts' success on 256
# seeds is measured through the harness (README, docs/envs.md).
FAST_EXPERT_TASKS = ("lift_ball",)
EXPERT_BATCH = 2
EXPERT_CASES = [
    name if name in FAST_EXPERT_TASKS else pytest.param(name, marks=pytest.mark.slow)
    for name in TASKS
]


@pytest.mark.parametrize("name", EXPERT_CASES)
def test_expert_rollout(name):
    """jit(reset + step) on 2 seeds: shapes, finiteness, no success at reset, expert succeeds."""
    env = registry.load(name)
    steps = env.max_episode_steps
    # lift_ball's rollout is the quickstart notebook's expert cell in tiny mode (same env,
    # key type, batch and steps), so the notebook test finds it in the compilation cache.
    out = rollout(
        env, expert_policy(env), None, jax.random.key(11), EXPERT_BATCH, steps, steps,
        return_trajectory=True,
    )  # fmt: skip
    traj = jax.tree.map(np.asarray, out["trajectory"])
    obs, info = traj["obs"], traj["info"]
    obs_spec, info_spec = _expected_shapes(env)
    for key, (shape, _) in obs_spec.items():
        assert obs[key].shape == (EXPERT_BATCH, steps, *shape), key
        if np.issubdtype(obs[key].dtype, np.floating):
            assert np.all(np.isfinite(obs[key])), key
    for key, (shape, _) in info_spec.items():
        assert info[key].shape == (EXPERT_BATCH, steps, *shape), key
    assert np.all(np.isfinite(info["object_pose"]))
    steps_seen = np.broadcast_to(np.arange(steps), (EXPERT_BATCH, steps))
    np.testing.assert_array_equal(info["step"], steps_seen)

    # Observations are inside the crop box and labelled with valid entity ids.
    lo, hi = np.asarray(env.config.crop_lo), np.asarray(env.config.crop_hi)
    assert np.all(obs["points"] >= lo - 1e-5) and np.all(obs["points"] <= hi + 1e-5)
    assert np.all((obs["colors"] >= 0) & (obs["colors"] <= 1))
    assert obs["segment"].min() >= 0
    assert obs["segment"].max() < scene.OBJECT_SEGMENT_OFFSET + env.n_objects
    # Both arms and the tracked object are seen in the first frame.
    first = obs["segment"][:, 0]
    for entity in (1, 2, 3 + env.tracked_object):
        assert np.all((first == entity).sum(-1) > 0), entity
    # Proprio quaternions are unit, openness in [0, 1].
    np.testing.assert_allclose(np.linalg.norm(obs["proprio"][..., 3:7], axis=-1), 1.0, atol=1e-4)
    assert np.all((obs["proprio"][..., 7] >= 0) & (obs["proprio"][..., 7] <= 1))

    # Not solved at reset, solved by the expert on every seed.
    assert np.all(np.asarray(out["steps_to_success"]) > 0)
    assert np.all(np.asarray(out["success"])), out["steps_to_success"]
    assert np.all(np.asarray(out["final_success"]))
    assert float(np.max(out["metrics"]["table_contacts_max"])) == 0.0
    if env.milestone_names:  # the expert passes every milestone on every seed
        np.testing.assert_array_equal(out["metrics"]["milestones_max"], 1.0)

    grasp = info["grasp"]  # (EXPERT_BATCH, T, 2, n)
    if name == "push_box":
        assert not grasp.any()  # pushing with closed fingers never attaches the box
    elif name == "put_item_in_drawer":
        assert grasp[:, :, 0, 0].any(axis=1).all()  # the left hand carried the cube
        named = 1 + info["instruction"][:, 0] % 3  # drawer object named by the instruction
        pulled = grasp[np.arange(EXPERT_BATCH), :, 1, named]
        assert pulled.any(axis=1).all()  # the right hand pulled it
        assert not grasp[:, -1].any()  # and both let go
    elif name == "handover_item_easy":
        assert grasp[:, :, 1, 0].any(axis=1).all()  # the right hand carried the cube
        assert grasp[:, -1, 0, 0].all() and not grasp[:, -1, 1, 0].any()  # only the left holds it
    elif name == "sweep_to_dustpan":
        assert grasp[:, -1, 1, 0].all() and grasp[:, -1, 0, 1].all()  # right: broom, left: pan
        assert not grasp[..., 2:].any()  # the dirt is never grasped
    else:
        assert grasp[:, -1, :, env.tracked_object].all()  # both hands hold the lifted object


def _fake_env():
    """A physics-free Env whose step only counts, to test the wrappers' logic."""

    def reset(key):
        del key
        return base.State(
            data=jnp.zeros(()),
            obs={},
            reward=jnp.float32(0),
            done=jnp.bool_(False),
            metrics={"success": jnp.float32(0)},
            info={"step": jnp.int32(0)},
        )

    def step(state, action):
        del action
        success = state.info["step"] + 1 == 7
        return state.replace(
            info={"step": state.info["step"] + 1},
            metrics={"success": success.astype(jnp.float32)},
            done=success,
        )

    return base.Env(
        name="fake", config=ml_collections.ConfigDict(), mj_model=None, mjx_model=None,
        scene=None, instructions=("x",), n_objects=1, tracked_object=0, action_shape=(2, 8),
        control_dt=0.1, max_episode_steps=5, substeps=1, cameras=(), reset=reset, step=step,
        expert_plan=lambda s: jnp.zeros((5, 2, 8)),
    )  # fmt: skip


def test_episode_limit_marks_done_and_truncated():
    env = base.episode_limit(_fake_env(), max_steps=3)
    state = env.reset(jax.random.PRNGKey(0))
    assert not state.done and not state.info["truncated"]
    dones = []
    for _ in range(3):
        state = env.step(state, jnp.zeros((2, 8)))
        dones.append(bool(state.done))
    assert dones == [False, False, True]
    assert bool(state.info["truncated"])
    # A success at the limit is done but not truncated.
    env = base.episode_limit(_fake_env(), max_steps=7)
    state = env.reset(jax.random.PRNGKey(0))
    for _ in range(7):
        state = env.step(state, jnp.zeros((2, 8)))
    assert bool(state.done) and not bool(state.info["truncated"])
    with pytest.raises(ValueError):
        base.episode_limit(_fake_env(), max_steps=0)


def test_vmap_env_batches_reset_and_step():
    env = base.vmap_env(_fake_env())
    states = env.reset(jax.random.split(jax.random.PRNGKey(0), 3))
    assert states.info["step"].shape == (3,)
    states = env.step(states, jnp.zeros((3, 2, 8)))
    np.testing.assert_array_equal(states.info["step"], [1, 1, 1])
