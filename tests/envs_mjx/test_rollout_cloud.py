"""Rendering the cloud only before policy calls gives the policy the observations,
and the episodes the outcomes, of rendering it at every step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import registry
from envs_mjx.rollout import Policy, expert_policy, rollout

MAX_STEPS, REPLAN = 40, 8


def cloud_reading_expert(env) -> Policy:
    """The expert's plan, nudged by the cloud it sees, with a checksum of that cloud.

    The carry keeps (sum of points, sum of colours, sum of segment ids) of the
    cloud at each call, so ``carry_log`` shows exactly which observations the
    policy was given; the nudge makes the actions, and so the episode, depend on them.
    """
    expert = expert_policy(env)

    def init(params, state, key):
        return {"plan": expert.init(params, state, key), "cloud_sum": jnp.zeros(3)}

    def act(params, state, carry, key):
        actions, plan = expert.act(params, state, carry["plan"], key)
        obs = state.obs
        cloud_sum = jnp.stack(
            [obs["points"].sum(), obs["colors"].sum(), obs["segment"].sum().astype(jnp.float32)]
        )
        nudge = 0.01 * jnp.tanh(obs["points"].mean(axis=0))  # (3,) up to 1 cm
        actions = actions.at[:, :, :3].add(nudge)
        return actions, {"plan": plan, "cloud_sum": cloud_sum}

    return Policy(init, act)


# handover's case adds ~2 min of compile to CI: it runs with `pytest -m slow`.
@pytest.mark.parametrize(
    "task", ["lift_ball", pytest.param("handover_item_easy", marks=pytest.mark.slow)]
)
def test_replan_rendering_matches_every_step_rendering(task):
    env = registry.load(task)
    policy = cloud_reading_expert(env)
    key = jax.random.PRNGKey(11)
    runs = {
        mode: jax.device_get(
            rollout(env, policy, None, key, 3, MAX_STEPS, REPLAN, carry_log=True, cloud=mode)
        )
        for mode in ("every_step", "replan")
    }
    every, lazy = runs["every_step"], runs["replan"]
    sums = every["carry_log"]["carry"]["cloud_sum"]
    # The policy saw a different cloud at every call (a stale cloud would repeat).
    assert np.all(np.abs(np.diff(sums[..., 0], axis=1)) > 0)
    np.testing.assert_array_equal(lazy["carry_log"]["carry"]["cloud_sum"], sums)
    np.testing.assert_array_equal(lazy["success"], every["success"])
    np.testing.assert_array_equal(lazy["steps_to_success"], every["steps_to_success"])
    np.testing.assert_array_equal(lazy["final_success"], every["final_success"])
    for name, value in every["metrics"].items():
        np.testing.assert_array_equal(lazy["metrics"][name], value, err_msg=name)


def test_unknown_cloud_mode_is_refused():
    env = registry.load("lift_ball")
    with pytest.raises(ValueError, match="cloud must be one of"):
        rollout(env, expert_policy(env), None, jax.random.PRNGKey(0), 1, 8, 8, cloud="sometimes")
