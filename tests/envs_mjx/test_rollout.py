"""Tests of envs_mjx.rollout on a toy env with known dynamics.

The toy env (also used by test_demos.py) implements the envs_mjx env protocol
in a few lines of pure JAX: each hand moves half-way to its clamped target per
step, a ball sits at a random spot, success is "left hand within 0.1 of the
ball". That makes every rollout quantity computable by hand.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from envs_mjx.rollout import Policy, expert_policy, rollout, rollout_episodes

try:  # the real State once envs_mjx.base exists; the same fields otherwise
    from envs_mjx.base import State
except ImportError:  # pragma: no cover - only before base.py lands
    import flax.struct

    @flax.struct.dataclass
    class State:
        data: Any
        obs: dict
        reward: jax.Array
        done: jax.Array
        metrics: dict
        info: dict


REACH = 0.8  # workspace clamp of the toy hands
SUCCESS_RADIUS = 0.1
HOME = np.array([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0]], np.float32)
IDENTITY_XYZW = np.array([0.0, 0.0, 0.0, 1.0], np.float32)


class ToyEnv(NamedTuple):
    """A pure-JAX env with the envs_mjx protocol and hand-checkable dynamics."""

    config: ml_collections.ConfigDict
    name: str = "toy_reach"
    mj_model: Any = None
    mjx_model: Any = None
    instructions: tuple = ("reach the ball", "touch the ball")
    n_objects: int = 1
    tracked_object: int = 0
    action_shape: tuple = (2, 8)
    control_dt: float = 0.1
    max_episode_steps: int = 12
    milestone_names: tuple = ()

    @property
    def num_points(self) -> int:
        return self.config.num_points

    def _observe(self, hands, opening, previous_hands, ball, key, step):
        """Observation dict of the toy scene; points are resampled per step."""
        noise_key, color_key = jax.random.split(jax.random.fold_in(key, step))
        n = self.num_points
        quats = jnp.broadcast_to(jnp.asarray(IDENTITY_XYZW), (2, 4))
        joint_pos = jnp.concatenate([hands.reshape(-1), opening, jnp.zeros(10)])
        joint_vel = jnp.concatenate([(hands - previous_hands).reshape(-1), jnp.zeros(12)])
        return {
            "points": ball + 0.05 * jax.random.normal(noise_key, (n, 3)),
            "colors": jax.random.uniform(color_key, (n, 3)),
            "segment": jnp.arange(n, dtype=jnp.int32) % 4,
            "proprio": jnp.concatenate([hands, quats, opening[:, None]], axis=-1),
            "joint_pos": joint_pos.astype(jnp.float32),
            "joint_vel": joint_vel.astype(jnp.float32),
        }

    def _state(self, data, previous_hands, key, step, instruction):
        hands, opening, ball = data["hands"], data["opening"], data["ball"]
        distance = jnp.linalg.norm(hands[0] - ball)
        success = (distance < SUCCESS_RADIUS).astype(jnp.float32)
        below_table = jnp.sum(hands[:, 2] < -0.5).astype(jnp.float32)
        object_pose = jnp.concatenate([ball, jnp.asarray(IDENTITY_XYZW)])[None]
        return State(
            data=data,
            obs=self._observe(hands, opening, previous_hands, ball, key, step),
            reward=success,
            done=success > 0,
            metrics={"success": success, "table_contacts": below_table},
            info={
                "object_pose": object_pose,
                "instruction": instruction,
                "step": step,
                "grasp": (opening < 0.5)[:, None] & (distance < SUCCESS_RADIUS),
                "key": key,
            },
        )

    def reset(self, key):
        ball_key, instruction_key, state_key = jax.random.split(key, 3)
        data = {
            "hands": jnp.asarray(HOME),
            "opening": jnp.ones(2),
            "ball": jax.random.uniform(ball_key, (3,), minval=-1.0, maxval=1.0),
        }
        instruction = jax.random.randint(instruction_key, (), 0, len(self.instructions))
        return self._state(data, data["hands"], state_key, jnp.int32(0), instruction)

    def step(self, state, action):
        target = jnp.clip(action[:, :3], -REACH, REACH)
        hands = state.data["hands"]
        data = {
            "hands": hands + 0.5 * (target - hands),
            "opening": jnp.clip(action[:, 7], 0.0, 1.0),
            "ball": state.data["ball"],
        }
        return self._state(
            data, hands, state.info["key"], state.info["step"] + 1, state.info["instruction"]
        )

    def expert_plan(self, state):
        """Left hand: 4 steps of linear approach to the ball, then hold and close."""
        num_steps = self.max_episode_steps
        start = state.data["hands"][0]
        ball = state.data["ball"]
        fraction = jnp.clip(jnp.arange(1, num_steps + 1) / 4.0, 0.0, 1.0)[:, None]
        left_xyz = start + fraction * (ball - start)
        right_xyz = jnp.broadcast_to(state.data["hands"][1], (num_steps, 3))
        opening = (jnp.arange(num_steps) < 6).astype(jnp.float32)[:, None]
        quats = jnp.broadcast_to(jnp.asarray(IDENTITY_XYZW), (num_steps, 4))
        left = jnp.concatenate([left_xyz, quats, opening], axis=-1)
        right = jnp.concatenate([right_xyz, quats, opening], axis=-1)
        return jnp.stack([left, right], axis=1)


def make_toy_env(num_points: int = 8, max_episode_steps: int = 12) -> ToyEnv:
    config = ml_collections.ConfigDict({"num_points": num_points})
    return ToyEnv(config=config, max_episode_steps=max_episode_steps)


def hold_action(hands_xyz):
    """(2, 8) action holding the hands at ``hands_xyz (2, 3)``, grippers open."""
    quats = jnp.broadcast_to(jnp.asarray(IDENTITY_XYZW), (2, 4))
    return jnp.concatenate([hands_xyz, quats, jnp.ones((2, 1))], axis=-1)


def random_chunk_policy(chunk: int):
    """Policy whose chunk is random (from its key) and tagged with call indices.

    actions[j, 0, 7] = number of earlier calls (the carry), actions[j, 1, 7] = j,
    so a trajectory shows which call produced each executed action.
    """

    def init(params, state, key):
        del params, state, key
        return jnp.int32(0)

    def act(params, state, calls, key):
        xyz = params["scale"] * jax.random.normal(key, (chunk, 2, 3))
        actions = jax.vmap(hold_action)(xyz)
        actions = actions.at[:, 0, 7].set(calls.astype(jnp.float32))
        actions = actions.at[:, 1, 7].set(jnp.arange(chunk, dtype=jnp.float32))
        return actions, calls + 1

    return Policy(init=init, act=act)


def python_loop_reference(env, policy, params, key, num_envs, max_steps, replan_every):
    """The closed loop written step by step, eagerly, with the documented keys."""
    per_episode = []
    for i in range(num_envs):
        reset_key, init_key, act_key = jax.random.split(jax.random.fold_in(key, i), 3)
        state = env.reset(reset_key)
        carry = policy.init(params, state, init_key)
        records = {"action": [], "points": [], "success": [], "table_contacts": []}
        chunk = None
        for t in range(max_steps):
            if t % replan_every == 0:
                chunk, carry = policy.act(params, state, carry, jax.random.fold_in(act_key, t))
            action = chunk[t % replan_every]
            records["action"].append(np.asarray(action))
            records["points"].append(np.asarray(state.obs["points"]))
            state = env.step(state, action)
            records["success"].append(float(state.metrics["success"]))
            records["table_contacts"].append(float(state.metrics["table_contacts"]))
        records = {k: np.stack(v) for k, v in records.items()}
        records["calls"] = int(carry)
        per_episode.append(records)
    return {k: np.stack([r[k] for r in per_episode]) for k in per_episode[0]}


@pytest.fixture(scope="module")
def env():
    return make_toy_env()


def test_trajectory_matches_step_by_step_loop(env):
    policy = random_chunk_policy(chunk=5)
    params = {"scale": jnp.float32(0.7)}
    key = jax.random.key(3)
    num_envs, max_steps, replan_every = 3, 8, 3  # 8 = 2 full periods + a remainder of 2
    out = rollout(
        env, policy, params, key, num_envs, max_steps, replan_every, return_trajectory=True
    )
    ref = python_loop_reference(env, policy, params, key, num_envs, max_steps, replan_every)
    traj = out["trajectory"]
    np.testing.assert_allclose(traj["action"], ref["action"], atol=1e-6)
    np.testing.assert_allclose(traj["obs"]["points"], ref["points"], atol=1e-5)
    np.testing.assert_array_equal(traj["metrics"]["success"], ref["success"])
    np.testing.assert_allclose(
        out["metrics"]["table_contacts_mean"], ref["table_contacts"].mean(1), atol=1e-6
    )
    np.testing.assert_allclose(out["metrics"]["table_contacts_max"], ref["table_contacts"].max(1))
    np.testing.assert_array_equal(out["policy_carry"], ref["calls"])
    # The 9th step of the last period is computed but discarded: latch and final
    # value must come from the first 8 steps only.
    np.testing.assert_array_equal(out["success"], ref["success"].max(1) > 0)
    np.testing.assert_array_equal(out["final_success"], ref["success"][:, -1] > 0)
    assert traj["obs"]["points"].shape == (num_envs, max_steps, env.num_points, 3)
    assert traj["info"]["object_pose"].shape == (num_envs, max_steps, 1, 7)
    assert "key" not in traj["info"]
    np.testing.assert_array_equal(traj["info"]["step"], np.broadcast_to(np.arange(8), (3, 8)))


@pytest.mark.parametrize("max_steps,replan_every", [(10, 4), (3, 5)])
def test_replan_every_is_respected(env, max_steps, replan_every):
    policy = random_chunk_policy(chunk=max(replan_every, 5))
    out = rollout(
        env,
        policy,
        {"scale": jnp.float32(0.1)},
        jax.random.key(0),
        2,
        max_steps,
        replan_every,
        return_trajectory=True,
    )
    expected_calls = -(-max_steps // replan_every)
    np.testing.assert_array_equal(out["policy_carry"], [expected_calls] * 2)
    t = np.arange(max_steps)
    actions = out["trajectory"]["action"]
    np.testing.assert_array_equal(
        actions[:, :, 0, 7], np.broadcast_to(t // replan_every, (2, t.size))
    )
    np.testing.assert_array_equal(
        actions[:, :, 1, 7], np.broadcast_to(t % replan_every, (2, t.size))
    )


def reach_then_leave_policy(params, state, key):
    """Plain act: chase the ball until step 6, then go to the far corner."""
    del params, key
    steps = state.info["step"] + jnp.arange(4)
    ball = state.info["object_pose"][0, :3]
    left = jnp.where((steps < 6)[:, None], ball, jnp.array([-REACH, -REACH, REACH]))
    right = jnp.broadcast_to(jnp.asarray(HOME[1]), (4, 3))
    return jax.vmap(hold_action)(jnp.stack([left, right], axis=1))


def test_success_latch_and_steps_to_success(env):
    num_envs, max_steps = 16, 10
    key = jax.random.key(11)
    out = rollout(env, reach_then_leave_policy, None, key, num_envs, max_steps, 4)
    # Closed form: the left hand goes to the clamped ball c with h_t = c + (h_0 - c) / 2^t.
    success = np.zeros(num_envs, bool)
    steps_to_success = np.full(num_envs, -1)
    final = np.zeros(num_envs, bool)
    for i in range(num_envs):
        reset_key = jax.random.split(jax.random.fold_in(key, i), 3)[0]
        ball = np.asarray(env.reset(reset_key).data["ball"], np.float64)
        hand = HOME[0].astype(np.float64)
        for t in range(1, max_steps + 1):
            target = ball if t - 1 < 6 else np.array([-REACH, -REACH, REACH])
            hand = hand + 0.5 * (np.clip(target, -REACH, REACH) - hand)
            hit = np.linalg.norm(hand - ball) < SUCCESS_RADIUS
            if hit and not success[i]:
                steps_to_success[i] = t
            success[i] |= hit
            final[i] = hit
    np.testing.assert_array_equal(out["success"], success)
    np.testing.assert_array_equal(out["steps_to_success"], steps_to_success)
    np.testing.assert_array_equal(out["final_success"], final)
    # The latch matters here: some episodes succeed and then leave the ball.
    assert success.any() and not final.any() and not success.all()


def test_deterministic_and_independent_of_batch_size(env):
    policy = random_chunk_policy(chunk=4)
    params = {"scale": jnp.float32(0.5)}
    key = jax.random.key(5)
    run = lambda k, n: rollout(  # noqa: E731
        env, policy, params, k, n, 6, 4, return_trajectory=True
    )
    first, second, larger = run(key, 2), run(key, 2), run(key, 3)
    other = run(jax.random.key(6), 2)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(larger), strict=True):
        np.testing.assert_array_equal(a, b[:2])
    assert not np.array_equal(first["trajectory"]["action"], other["trajectory"]["action"])


def test_raw_and_typed_keys_are_both_accepted(env):
    policy = random_chunk_policy(chunk=4)
    params = {"scale": jnp.float32(0.5)}
    typed = rollout(env, policy, params, jax.random.key(1), 2, 4, 4)
    raw = rollout(env, policy, params, jax.random.PRNGKey(1), 2, 4, 4)
    np.testing.assert_array_equal(typed["success"], raw["success"])
    np.testing.assert_array_equal(typed["metrics"]["success_mean"], raw["metrics"]["success_mean"])


def test_expert_executes_its_plan(env):
    key = jax.random.key(2)
    num_envs = 8
    expert = expert_policy(env)
    assert expert_policy(env) is expert  # cached per env
    out = rollout(
        env, expert, None, key, num_envs, env.max_episode_steps, 5, return_trajectory=True
    )
    for i in range(num_envs):
        reset_key = jax.random.split(jax.random.fold_in(key, i), 3)[0]
        plan = env.expert_plan(env.reset(reset_key))
        np.testing.assert_allclose(out["trajectory"]["action"][i], plan, atol=1e-6)
        np.testing.assert_allclose(out["policy_carry"][i], plan, atol=1e-6)
    # The expert reaches every ball inside the clamp (|coordinate| < REACH) and none beyond.
    balls = out["trajectory"]["info"]["object_pose"][:, 0, 0, :3]
    reachable = np.all(np.abs(balls) < REACH, axis=-1)
    np.testing.assert_array_equal(out["success"][reachable], True)


def test_repeated_calls_do_not_retrace(env):
    traces = []

    def act(params, state, key):
        traces.append(1)  # runs only while tracing
        return jnp.broadcast_to(hold_action(jnp.asarray(HOME)), (3, 2, 8))

    for seed in range(3):
        rollout(env, act, None, jax.random.key(seed), 2, 6, 3)
    assert len(traces) == 1
    rollout(env, act, None, jax.random.key(0), 4, 6, 3)  # new batch: one retrace
    assert len(traces) == 2


def test_bad_inputs_raise_clear_errors(env):
    def short(params, state, key):
        return jnp.zeros((2, 2, 8))

    def wrong_shape(params, state, key):
        return jnp.zeros((5, 8))

    key = jax.random.key(0)
    with pytest.raises(ValueError, match="H >= 3"):
        rollout(env, short, None, key, 1, 6, 3)
    with pytest.raises(ValueError, match=r"shape \(H, 2, 8\)"):
        rollout(env, wrong_shape, None, key, 1, 6, 3)
    with pytest.raises(ValueError, match="replan_every"):
        rollout(env, short, None, key, 1, 6, 0)
    with pytest.raises(ValueError, match="num_envs"):
        rollout(env, short, None, key, 0, 6, 1)
    with pytest.raises(ValueError, match="PRNG keys"):
        rollout_episodes(env, short, None, jax.random.PRNGKey(0), 6, 1)
    with pytest.raises(ValueError, match="policy must be"):
        rollout(env, "not a policy", None, key, 1, 6, 1)


@pytest.mark.slow
def test_expert_rollout_on_lift_ball():
    """The real env through the rollout: the expert's plan runs, tallies match the steps."""
    from envs_mjx import registry

    env = registry.load("lift_ball", num_points=64)
    key, num_envs, steps = jax.random.key(0), 2, env.max_episode_steps
    out = rollout(env, expert_policy(env), None, key, num_envs, steps, 10, return_trajectory=True)
    traj = out["trajectory"]
    assert traj["obs"]["points"].shape == (num_envs, steps, 64, 3)
    assert traj["obs"]["proprio"].shape == (num_envs, steps, 2, 8)
    assert traj["info"]["object_pose"].shape == (num_envs, steps, env.n_objects, 7)
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(traj) if x.dtype.kind == "f")
    np.testing.assert_array_equal(
        traj["info"]["step"], np.broadcast_to(np.arange(steps), (2, steps))
    )
    for i in range(num_envs):
        reset_key = jax.random.split(jax.random.fold_in(key, i), 3)[0]
        plan = np.asarray(env.expert_plan(env.reset(reset_key)))
        action = traj["action"][i]
        np.testing.assert_allclose(action[..., [0, 1, 2, 7]], plan[..., [0, 1, 2, 7]], atol=1e-5)
        # Quaternions up to sign: near a half turn the eager and jitted reset can
        # pick opposite signs of the same rotation.
        sign = np.sign(np.sum(action[..., 3:7] * plan[..., 3:7], axis=-1, keepdims=True))
        np.testing.assert_allclose(action[..., 3:7], sign * plan[..., 3:7], atol=1e-5)
    hits = np.asarray(traj["metrics"]["success"]) > 0.5
    np.testing.assert_array_equal(out["success"], hits.any(1))
    np.testing.assert_array_equal(
        out["steps_to_success"], np.where(hits.any(1), hits.argmax(1) + 1, -1)
    )
    np.testing.assert_array_equal(out["final_success"], hits[:, -1])
    np.testing.assert_allclose(
        out["metrics"]["table_contacts_mean"],
        np.mean(traj["metrics"]["table_contacts"], 1),
        rtol=1e-5,
    )
