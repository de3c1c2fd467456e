"""experiments.evaluate: the harness on the toy env, the CLI end to end, the expert check.

The PPI runs use a tiny policy directory written the way the trainer writes one
(``config.json``, the policy spec, an Orbax checkpoint) with untrained weights:
the harness is under test, not the policy. Its rollouts go through the pure-JAX
toy env of tests/envs_mjx/test_rollout.py (``make_env`` is patched), so nothing
compiles MJX physics except the lift_ball test marked slow.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "envs_mjx"))
from test_rollout import make_toy_env  # noqa: E402

from envs_mjx import metrics as env_metrics  # noqa: E402
from envs_mjx.rollout import episode_keys, expert_policy, rollout_episodes  # noqa: E402
from experiments import evaluate  # noqa: E402
from experiments.configs import ppi  # noqa: E402
from ppi_jax import checkpoint  # noqa: E402
from ppi_jax import policy as policy_lib  # noqa: E402

NUM_POINTS = 48
EPISODE_STEPS = 12


def tiny_run_config(store: str):
    c = ppi.get_config("lift_ball,cpu")
    m = c.model
    m.width = 24
    m.num_heads = 2
    m.ffn_hidden = 24
    m.state_hidden = 16
    m.num_points = 32
    m.num_query = 8
    m.horizon = 6
    m.sa_levels = [dict(num_centroids=8, radius=0.1, nsample=8, mlp=(16, 24))]
    m.diffusion.num_train_steps = 50
    m.diffusion.num_inference_steps = 3
    c.data.path = store  # never written: the env comes from make_env
    c.data.crop_lo, c.data.crop_hi = (), ()
    c.data.pad_to = 0
    c.demos.update(num_points=NUM_POINTS, settle_steps=2)
    c.eval.update(max_steps=EPISODE_STEPS, replan_every=4)
    return c


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A policy directory as ``train_and_evaluate`` leaves it, with random weights."""
    root = tmp_path_factory.mktemp("run")
    config = tiny_run_config(str(root / "never.zarr"))
    with open(root / "config.json", "w") as f:
        f.write(config.to_json(sort_keys=True))
    normalizer = policy_lib.default_normalizer(config.model)
    policy_lib.save_policy_spec(str(root), config.model, normalizer)
    policy = policy_lib.make_policy(config.model, normalizer)
    obs = policy_lib.example_batch(config.model, 1, with_targets=False)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0), obs)
    manager = checkpoint.make_manager(str(root), async_save=False)
    checkpoint.save(manager, 1, params, {"unused": np.zeros(1)}, params, {"val_loss": 1.0})
    manager.wait_until_finished()
    manager.close()
    return str(root)


@pytest.fixture(scope="module")
def toy_env():
    return make_toy_env(num_points=NUM_POINTS, max_episode_steps=EPISODE_STEPS)


@pytest.fixture
def patched_env(monkeypatch, toy_env):
    calls = []

    def make_env(task, variant=evaluate.DEFAULT_VARIANT, run_config=None):
        calls.append((task, variant))
        return toy_env

    monkeypatch.setattr(evaluate, "make_env", make_env)
    return calls


def read_report(directory, name="lift_ball"):
    with open(os.path.join(directory, "eval", f"{name}.json")) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def ppi_runs(workdir, toy_env, tmp_path_factory):
    """The CLI twice with one seed, once with another (one compilation in all)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(evaluate, "make_env", lambda task, variant="default", run_config=None: toy_env)
    outs = [str(tmp_path_factory.mktemp(f"out{i}")) for i in range(3)]
    try:
        for out, seed in zip(outs, (5, 5, 6), strict=True):
            flags = ["--workdir", workdir, "--num_episodes", "3", "--batch_size", "2",
                     "--seed", str(seed), "--out", out, "--no_progress"]  # fmt: skip
            assert evaluate.main(flags) == 0
    finally:
        mp.undo()
    return [read_report(out) for out in outs]


def test_ppi_cli_report_is_complete_and_scored(ppi_runs, workdir):
    report = ppi_runs[0]
    assert report["task"] == "lift_ball" and report["variant"] == "default"
    assert report["policy"] == "ppi" and report["workdir"] == os.path.abspath(workdir)
    # Settings come from the run's config unless flags override them.
    assert (report["replan_every"], report["max_steps"], report["settle_steps"]) == (4, 12, 2)
    assert report["keyframe_rule"]["pad_to"] == 0 and report["batch_size"] == 2
    episodes, summary = report["episodes"], report["summary"]
    for name in ("success", "steps_to_success", "pointflow_error", "keypose_pos_error",
                 "keypose_rot_error", "table_contacts", "scored_calls"):  # fmt: skip
        assert len(episodes[name]) == 3, name
    # The full variant predicts both interfaces: every episode has scored calls and errors.
    assert all(n >= 1 for n in episodes["scored_calls"])
    for name in ("pointflow_error", "keypose_pos_error", "keypose_rot_error"):
        values = np.asarray(episodes[name], float)
        assert np.all(np.isfinite(values) & (values >= 0)), name
        assert summary[name] == pytest.approx(values.mean()), name
    assert np.all(np.asarray(episodes["keypose_rot_error"]) <= np.pi)
    lo, hi = summary["success_ci95"]
    assert lo <= summary["success_rate"] <= hi
    assert summary["successes"] == sum(episodes["success"])


def test_same_seed_same_episodes_other_seed_others(ppi_runs):
    first, again, other = ppi_runs
    assert first["episodes"] == again["episodes"]
    assert first["summary"] == again["summary"]
    assert first["episodes"]["pointflow_error"] != other["episodes"]["pointflow_error"]


def test_expert_through_the_harness_matches_rollout_episodes(toy_env):
    """Padding the last batch and slicing keys on the host change nothing."""
    expert = expert_policy(toy_env)
    out = evaluate.evaluate_policy(
        toy_env, expert, None, num_episodes=5, max_steps=EPISODE_STEPS, replan_every=5,
        seed=3, batch_size=2,
    )  # fmt: skip
    ref = rollout_episodes(toy_env, expert, None, episode_keys(jax.random.PRNGKey(3), 5),
                           EPISODE_STEPS, 5)  # fmt: skip
    for name in ("success", "steps_to_success", "final_success"):
        np.testing.assert_array_equal(out["episodes"][name], ref[name], err_msg=name)
    np.testing.assert_allclose(
        out["episodes"]["table_contacts"],
        np.asarray(ref["metrics"]["table_contacts_mean"]) * EPISODE_STEPS,
        atol=1e-4,
    )
    assert out["summary"]["successes"] == int(np.sum(ref["success"]))
    assert out["summary"]["pointflow_error"] is None  # the expert predicts no interfaces
    assert out["batch_size"] == 2


def test_expert_cli_needs_no_workdir(patched_env, tmp_path, capsys):
    flags = ["--policy", "expert", "--tasks", "lift_ball", "--num_episodes", "4",
             "--out", str(tmp_path), "--no_progress", "--seed", "3"]  # fmt: skip
    assert evaluate.main(flags) == 0
    assert patched_env == [("lift_ball", "default")]
    report = read_report(tmp_path)
    assert report["policy"] == "expert" and report["checkpoint"] is None
    assert report["replan_every"] == evaluate.DEFAULT_REPLAN_EVERY
    assert report["summary"]["num_episodes"] == 4
    table = capsys.readouterr().out
    assert "success % [95% CI]" in table and "lift_ball" in table and "n/a" in table


def test_variants_are_env_config_overrides(monkeypatch):
    from envs_mjx import registry

    seen = []
    monkeypatch.setattr(registry, "load", lambda name, config=None, **kw: seen.append(kw))
    evaluate.make_env("lift_ball")
    evaluate.make_env("lift_ball", "unseen_colours")
    assert seen == [{}, {"variant": "unseen_colours"}]
    assert evaluate.report_name("lift_ball", "default") == "lift_ball"
    assert evaluate.report_name("lift_ball", "unseen_colours") == "lift_ball-unseen_colours"


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--tasks", "lift_ball", "--out", "x"], "--policy ppi needs --workdir"),
        (["--policy", "expert", "--tasks", "lift_ball"], "pass --out or --workdir"),
        (["--policy", "expert", "--out", "x"], "no task"),
        (
            ["--policy", "expert", "--tasks", "lift_ball", "--out", "x", "--variants", "hard"],
            "variant",
        ),  # fmt: skip
    ],
)
def test_bad_flags_stop_before_any_rollout(flags, message, capsys):
    assert evaluate.main(flags) == 2
    assert message in capsys.readouterr().err


def test_workdir_without_config_is_refused(tmp_path, capsys):
    assert evaluate.main(["--workdir", str(tmp_path)]) == 2
    assert "no config.json" in capsys.readouterr().err


@pytest.mark.slow
def test_expert_through_the_harness_reproduces_rollout_on_lift_ball():
    """The real task: harness and rollout_episodes agree, and the expert succeeds cleanly."""
    from envs_mjx import registry

    env = registry.load("lift_ball", num_points=64)
    expert, steps = expert_policy(env), env.max_episode_steps
    out = evaluate.evaluate_policy(
        env, expert, None, num_episodes=3, max_steps=steps, replan_every=10, seed=2024,
        batch_size=2,
    )  # fmt: skip
    keys = episode_keys(jax.random.PRNGKey(2024), 4)
    # Same logging options as the harness, so the compiled program is shared (logging
    # is output only: tests/envs_mjx/test_metrics.py).
    ref = [
        rollout_episodes(env, expert, None, keys[i : i + 2], steps, 10,
                         step_log=env_metrics.ground_truth_step, carry_log=True)
        for i in (0, 2)
    ]  # fmt: skip
    for name in ("success", "steps_to_success", "final_success"):
        expected = np.concatenate([np.asarray(r[name]) for r in ref])[:3]
        np.testing.assert_array_equal(out["episodes"][name], expected, err_msg=name)
    assert out["summary"]["successes"] == 3
    assert out["summary"]["table_contacts_per_episode"] == 0.0
