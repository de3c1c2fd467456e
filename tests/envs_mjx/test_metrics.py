"""envs_mjx.metrics and the rollout's step_log / carry_log, on the toy env of test_rollout.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rollout import make_toy_env, random_chunk_policy

from envs_mjx import metrics
from envs_mjx.rollout import rollout


@pytest.fixture(scope="module")
def env():
    return make_toy_env()


def test_table_contact_counts():
    per_step = np.array([[0, 2, 2, 0, 1], [0, 0, 0, 0, 0]], np.float32)
    out = metrics.table_contact_counts(per_step)
    np.testing.assert_array_equal(out["table_contacts"], [5, 0])
    np.testing.assert_array_equal(out["table_contact_steps"], [3, 0])
    with pytest.raises(ValueError, match=r"\(E, T\)"):
        metrics.table_contact_counts(per_step[0])


def test_step_log_and_carry_log_record_the_episode_without_changing_it(env):
    policy = random_chunk_policy(chunk=4)
    params = {"scale": jnp.float32(0.6)}
    key = jax.random.key(7)
    num_envs, max_steps, replan_every = 3, 10, 4  # 3 calls, the last one partly discarded
    plain = rollout(env, policy, params, key, num_envs, max_steps, replan_every)
    logged = rollout(
        env, policy, params, key, num_envs, max_steps, replan_every, return_trajectory=True,
        step_log=metrics.ground_truth_step, carry_log=True,
    )  # fmt: skip
    # Logging is output only: the episodes are the same.
    for name in ("success", "steps_to_success", "final_success", "policy_carry"):
        np.testing.assert_array_equal(logged[name], plain[name])
    for name, value in plain["metrics"].items():
        np.testing.assert_array_equal(logged["metrics"][name], value)
    # The step log is the trajectory's state-before-action fields and the action's outcome.
    log, traj = logged["step_log"], logged["trajectory"]
    np.testing.assert_array_equal(log["proprio"], traj["obs"]["proprio"])
    np.testing.assert_array_equal(log["joint_vel"], traj["obs"]["joint_vel"])
    np.testing.assert_array_equal(log["object_pose"], traj["info"]["object_pose"])
    np.testing.assert_array_equal(log["action"], traj["action"])
    np.testing.assert_array_equal(log["table_contacts"], traj["metrics"]["table_contacts"])
    assert log["proprio"].shape == (num_envs, max_steps, 2, 8)
    counts = metrics.table_contact_counts(np.asarray(log["table_contacts"]))
    np.testing.assert_allclose(
        counts["table_contacts"], plain["metrics"]["table_contacts_mean"] * max_steps, atol=1e-4
    )
    # One carry record per policy call: the step it was made at and the carry it returned
    # (this policy counts its calls).
    np.testing.assert_array_equal(logged["carry_log"]["step"], np.tile([0, 4, 8], (num_envs, 1)))
    np.testing.assert_array_equal(logged["carry_log"]["carry"], np.tile([1, 2, 3], (num_envs, 1)))


def test_step_log_must_be_a_function(env):
    with pytest.raises(ValueError, match="step_log"):
        rollout(env, random_chunk_policy(4), {"scale": 0.1}, jax.random.key(0), 1, 4, 4,
                step_log="proprio")  # fmt: skip
