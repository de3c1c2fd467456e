"""experiments.bridge.traces: the per-step record of episodes and what it says of a failure.

The summary is checked on hand-made traces whose lifts, holds and gripper commands are known;
the evaluation path (harness and CLI) on the toy env of tests/envs_mjx/test_rollout.py: a
traced evaluation scores exactly as an untraced one, and its trace is the rollout's own log.
"""

from __future__ import annotations

import json
import math
import os
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "envs_mjx"))
from test_rollout import make_toy_env  # noqa: E402

from envs_mjx import metrics as env_metrics  # noqa: E402
from envs_mjx.rollout import episode_keys, expert_policy, rollout_episodes  # noqa: E402
from experiments import bridge, evaluate  # noqa: E402
from experiments.bridge import traces  # noqa: E402

STEPS = 10


def hand_made_trace(heights, left_holds, right_holds, left_open, right_open, n_objects=2):
    """A trace of len(heights) steps; object 1 is the tracked one and follows ``heights``,
    object 0 stays put; holds and commanded openness per hand as given."""
    t = len(heights)
    pose = np.zeros((t, n_objects, 7), np.float32)
    pose[:, 0, 2] = 0.5
    pose[:, 1, 2] = heights
    action = np.zeros((t, 2, 8), np.float32)
    action[:, 0, 7], action[:, 1, 7] = left_open, right_open
    grasp = np.zeros((t, 2, n_objects), bool)
    grasp[:, 0, 1], grasp[:, 1, 1] = left_holds, right_holds
    grasp[:, 0, 0] = True  # a hold on another object is not a hold on the tracked one
    return {"object_pose": pose, "action": action, "grasp": grasp,
            "proprio": np.zeros((t, 2, 8), np.float32), "call_steps": np.array([0, 4]),
            "success": np.array(False), "steps_to_success": np.array(-1)}  # fmt: skip


def test_summary_of_an_object_lifted_too_little_then_sinking():
    heights = [0.10, 0.10, 0.12, 0.20, 0.26, 0.25, 0.22, 0.18]
    left = [0, 0, 1, 1, 1, 1, 1, 1]
    right = [0, 0, 0, 1, 1, 1, 0, 0]
    left_open = [1, 1, 0, 0, 0, 0, 0, 0.7]  # opened at the last step while holding
    right_open = [1, 1, 1, 0, 0, 0, 1, 1]  # open again after letting go: not while holding
    s = traces.trace_summary(hand_made_trace(heights, left, right, left_open, right_open), 1)
    assert s["lift_max"] == pytest.approx(0.16, abs=1e-6)
    assert s["lift_max_step"] == 4
    assert s["lift_final"] == pytest.approx(0.08, abs=1e-6)
    assert s["held_steps"] == [6, 3]
    assert s["both_held_step"] == 3
    assert s["lift_max_both_held"] == pytest.approx(0.16, abs=1e-6)
    assert s["open_while_held"] == [1, 0]
    line = traces.format_trace_summaries([s], "task")
    assert "lift max 160 mm at step 4, final 80 mm" in line
    assert "held 6/3 steps (left/right), both from step 3" in line


def test_summary_when_both_hands_never_hold_and_without_welds():
    trace = hand_made_trace([0.1] * 4, [1, 1, 0, 0], [0, 0, 1, 1], [0] * 4, [0] * 4)
    s = traces.trace_summary(trace, 1)
    assert s["both_held_step"] == -1 and math.isnan(s["lift_max_both_held"])
    assert "lift max while both held n/a" in traces.format_trace_summaries([s], "task")
    del trace["grasp"]  # an env without grasp welds: the lift only
    s = traces.trace_summary(trace, 1)
    assert "held_steps" not in s and s["lift_max"] == 0.0


def test_traced_evaluation_scores_the_same_and_keeps_the_rollouts_log():
    env = make_toy_env(num_points=8, max_episode_steps=STEPS)
    expert = expert_policy(env)
    kwargs = dict(num_episodes=3, max_steps=STEPS, replan_every=5, seed=3, batch_size=2)
    plain = bridge.evaluate_policy(env, expert, None, **kwargs)
    traced = bridge.evaluate_policy(env, expert, None, trace=3, **kwargs)
    for name, values in plain["episodes"].items():
        np.testing.assert_array_equal(traced["episodes"][name], values, err_msg=name)
    assert "traces" not in plain and len(traced["traces"]) == 3
    # the third trace is the first episode of the second batch, as the rollout logged it
    keys = episode_keys(jax.random.PRNGKey(3), 2, 2)
    ref = rollout_episodes(env, expert, None, keys, STEPS, 5,
                           step_log=traces.step_log_for(False, True), carry_log=True)  # fmt: skip
    third = traced["traces"][2]
    for name in ("object_pose", "action", "proprio", "grasp"):
        np.testing.assert_array_equal(third[name], np.asarray(ref["step_log"][name][0]))
    assert bool(third["success"]) == bool(traced["episodes"]["success"][2])
    assert third["grasp"].shape == (STEPS, 2, env.n_objects)
    assert traces.step_log_for(False, False) is env_metrics.ground_truth_step


def test_cli_writes_the_traces_it_summarises(monkeypatch, tmp_path, capsys):
    env = make_toy_env(num_points=8, max_episode_steps=STEPS)
    monkeypatch.setattr(evaluate, "make_env", lambda task, *args, **kwargs: env)
    flags = ["--policy", "expert", "--tasks", "lift_ball", "--num_episodes", "3",
             "--batch_size", "2", "--seed", "3", "--out", str(tmp_path), "--no_progress",
             "--trace", "2"]  # fmt: skip
    assert evaluate.main(flags) == 0
    out = capsys.readouterr().out
    assert "lift_ball: traces of 2 episode(s)" in out
    saved = np.load(tmp_path / "eval" / "lift_ball-trace.npz")
    assert saved["object_pose"].shape == (2, STEPS, env.n_objects, 7)
    with open(tmp_path / "eval" / "lift_ball.json") as f:
        report = json.load(f)
    np.testing.assert_array_equal(saved["success"], report["episodes"]["success"][:2])
    lift = saved["object_pose"][0, :, env.tracked_object, 2]
    assert f"lift max {1e3 * (lift.max() - lift[0]):.0f} mm" in out
    assert (tmp_path / "eval" / "lift_ball-trace.png").stat().st_size > 1000
    assert evaluate.main(flags[:-1] + ["-1"]) == 2
    assert "--trace must be >= 0" in capsys.readouterr().err


def test_traces_keep_each_calls_predictions():
    """A policy that "predicts" the hands' current poses as keyposes: the trace's keyposes
    at each call are the logged hand poses at that call's step."""
    import jax.numpy as jnp

    from envs_mjx.rollout import Policy

    env = make_toy_env(num_points=8, max_episode_steps=STEPS)
    expert = expert_policy(env)

    def init(params, state, key):
        return {"plan": expert.init(params, state, key), "query_points": jnp.zeros((4, 3)),
                "keyposes": jnp.zeros((2, 1, 8))}  # fmt: skip

    def act(params, state, carry, key):
        actions, plan = expert.act(params, state, carry["plan"], key)
        return actions, {**carry, "plan": plan, "keyposes": state.obs["proprio"][:, None]}

    out = bridge.evaluate_policy(env, Policy(init=init, act=act), None, num_episodes=2,
                                 max_steps=STEPS, replan_every=5, seed=4, trace=2)  # fmt: skip
    for trace in out["traces"]:
        assert "pointflow" not in trace  # not predicted: not traced
        steps = trace["call_steps"]
        assert trace["keyposes"].shape == (len(steps), 2, 1, 8)
        np.testing.assert_allclose(trace["keyposes"][:, :, 0], trace["proprio"][steps])
