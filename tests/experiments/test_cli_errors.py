"""The entry points report a user's mistake as one ``error: ...`` line and exit 2.

Bad configs, stores of another task or damaged, run directories without
checkpoints or with a damaged file, bad arguments of ``experiments.evaluate``
and ``experiments.generate_demos``. Plus the evaluation promises: the default
batch size is the trainer's, episode ``i``'s scene does not depend on the batch
size, and non-finite policy inputs are counted. ``experiments.train`` runs as a
subprocess (its flags are absl's, defined at import); the other tools run in
process, on the pure-JAX toy env of tests/envs_mjx/test_rollout.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zarr

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "envs_mjx"))
sys.path.insert(0, os.path.dirname(__file__))
from test_evaluate import tiny_run_config  # noqa: E402
from test_rollout import make_toy_env  # noqa: E402

from envs_mjx.rollout import Policy, expert_policy  # noqa: E402
from experiments import bridge, evaluate, generate_demos  # noqa: E402
from experiments import train as train_main  # noqa: E402
from experiments.configs import ppi  # noqa: E402
from ppi_jax import checkpoint, data, errors, train  # noqa: E402
from ppi_jax import policy as policy_lib  # noqa: E402

NUM_POINTS, EPISODE_STEPS = 48, 12


def train_cli(tmp_path, *flags, timeout=300):
    """``python -m experiments.train FLAGS`` in ``tmp_path``; returns the process."""
    return subprocess.run(
        [sys.executable, "-m", "experiments.train", *flags],
        capture_output=True, text=True, timeout=timeout, cwd=tmp_path,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )  # fmt: skip


def assert_one_error_line(stderr: str, *parts: str) -> str:
    """The ``error:`` line of ``stderr``: exactly one, no traceback, holding every part."""
    lines = [line for line in stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr, stderr
    for part in parts:
        assert part in lines[0], (part, lines[0])
    return lines[0]


def synthetic_store(path, task: str | None = None, num_episodes: int = 4) -> str:
    data.write_synthetic_store(str(path), num_episodes=num_episodes, episode_len=16,
                               num_points=NUM_POINTS)  # fmt: skip
    if task is not None:
        zarr.open_group(str(path), mode="r+").update_attributes({"task": task})
    return str(path)


def truncate(path, size=None) -> None:
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2 if size is None else size)


# ------------------------------------------------------------------ experiments.train
def test_a_misspelt_config_key_is_one_line_with_the_suggestion(tmp_path):
    proc = train_cli(tmp_path, "--config.train.num_stepz=3", f"--workdir={tmp_path / 'run'}",
                     f"--config.data.path={tmp_path / 'never.zarr'}")  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    line = assert_one_error_line(proc.stderr, "'num_stepz'", "--config.train.num_stepz")
    assert line.endswith('Did you mean "num_steps" instead of "num_stepz"?')
    assert not (tmp_path / "run").exists() and not (tmp_path / "never.zarr").exists()


def test_a_store_of_another_task_is_refused_before_training(tmp_path):
    store = synthetic_store(tmp_path / "lift.zarr", task="lift_ball")
    proc = train_cli(tmp_path, f"--config={train_main.CONFIG_FILE}:push_box,cpu",
                     f"--config.data.path={store}", f"--workdir={tmp_path / 'run'}",
                     "--eval=False")  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert_one_error_line(proc.stderr, store, "'lift_ball' demonstrations", "trains 'push_box'")
    assert not (tmp_path / "run").exists()


def test_a_store_with_truncated_metadata_is_named(tmp_path):
    store = synthetic_store(tmp_path / "cut.zarr", task="lift_ball")
    truncate(os.path.join(store, ".zgroup"))
    proc = train_cli(tmp_path, f"--config.data.path={store}", f"--workdir={tmp_path / 'run'}")
    assert proc.returncode == 2, proc.stderr
    assert_one_error_line(proc.stderr, f"{store}: not a readable zarr store", "JSONDecodeError")


@pytest.mark.parametrize("damage", ["truncated .zgroup", "zarr_format 4"])
def test_committed_episodes_names_a_store_it_cannot_read(tmp_path, damage):
    store = synthetic_store(tmp_path / "s.zarr")
    assert train_main.committed_episodes(store) == 4
    meta = os.path.join(store, ".zgroup")
    if damage == "zarr_format 4":
        with open(meta) as f:
            text = f.read().replace('"zarr_format": 2', '"zarr_format": 4')
        with open(meta, "w") as f:
            f.write(text)
    else:
        truncate(meta)
    with pytest.raises(errors.StoreError, match=rf"{store}: not a readable zarr store"):
        train_main.committed_episodes(store)


def smoke_config(tmp_path, store: str):
    c = ppi.get_config("lift_ball,cpu")
    tiny = tiny_run_config(store)
    c.model, c.data = tiny.model, tiny.data
    c.demos.update(num_episodes=4, generate=False, num_points=NUM_POINTS, settle_steps=2)
    c.eval.update(num_episodes=2, max_steps=EPISODE_STEPS, replan_every=4, train_episodes=1)
    c.train.update(batch_size=4, num_steps=4, warmup_steps=1, checkpoint_every=2,
                   progress=False)  # fmt: skip
    return c


def test_the_run_checks_the_store_task_also_without_evaluation(tmp_path):
    store = synthetic_store(tmp_path / "s.zarr")  # task "synthetic_lift"
    config = smoke_config(tmp_path, store)
    with pytest.raises(errors.StoreError, match=r"'synthetic_lift' demonstrations but the run "
                                                r"trains 'lift_ball'"):  # fmt: skip
        train_main.run(config, str(tmp_path / "run"), do_eval=False, log=lambda m: None)
    assert not (tmp_path / "run").exists()
    # The env of the run decides the task: here the toy env's.
    env = make_toy_env(num_points=NUM_POINTS)
    with pytest.raises(errors.StoreError, match="but the run trains 'toy_reach'"):
        train_main.run(config, str(tmp_path / "run"), do_eval=False, env=env, log=lambda m: None)


@pytest.mark.parametrize("state", ["missing", "empty"])
def test_a_missing_or_empty_store_is_a_store_error(tmp_path, state):
    path = tmp_path / "s.zarr"
    if state == "empty":
        synthetic_store(path, task="lift_ball")
        zarr.open_group(str(path), mode="r+").update_attributes({"num_episodes": 0})
    config = smoke_config(tmp_path, str(path))
    with pytest.raises(errors.StoreError, match="s.zarr"):
        train_main.run(config, str(tmp_path / "run"), do_eval=False, log=lambda m: None)


def test_the_changed_config_refusal_is_a_config_error(tmp_path):
    config = train.default_config()
    config.data.path = "x.zarr"
    workdir = str(tmp_path / "run")
    os.makedirs(checkpoint.checkpoint_dir(workdir))
    train.write_config(workdir, config)
    config.train.learning_rate = 1.0
    with pytest.raises(errors.ConfigError, match=r"changed: \['train.learning_rate'\]"):
        train.write_config(workdir, config)


def test_a_key_the_stored_config_lacks_counts_as_its_default(tmp_path):
    """A run written before a config key existed resumes when the key keeps its default,
    and is refused when the new config sets another value."""
    config = train.default_config()
    config.data.path = "x.zarr"
    workdir = str(tmp_path / "run")
    os.makedirs(checkpoint.checkpoint_dir(workdir))
    train.write_config(workdir, config)
    path = os.path.join(workdir, "config.json")
    with open(path) as f:
        stored = json.load(f)
    del stored["model"]["point_features"], stored["train"]["proprio_noise"]
    with open(path, "w") as f:
        json.dump(stored, f)
    train.write_config(workdir, config)  # defaults: resumes
    with open(path, "w") as f:
        json.dump(stored, f)
    config.model.point_features = "none"
    with pytest.raises(errors.ConfigError, match=r"changed: \['model.point_features'\]"):
        train.write_config(workdir, config)


# -------------------------------------------------------------- experiments.evaluate
@pytest.fixture(scope="module")
def toy_env():
    return make_toy_env(num_points=NUM_POINTS, max_episode_steps=EPISODE_STEPS)


@pytest.fixture
def patched_env(monkeypatch, toy_env):
    monkeypatch.setattr(evaluate, "make_env", lambda task, *args, **kwargs: toy_env)
    return toy_env


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """A policy directory as the trainer leaves it (random weights, one checkpoint)."""
    root = tmp_path_factory.mktemp("policy")
    config = tiny_run_config(str(root / "never.zarr"))
    with open(root / "config.json", "w") as f:
        f.write(config.to_json(sort_keys=True))
    normalizer = policy_lib.default_normalizer(config.model)
    policy_lib.save_policy_spec(str(root), config.model, normalizer)
    policy = policy_lib.make_policy(config.model, normalizer)
    params = jax.eval_shape(
        policy.init,
        jax.random.PRNGKey(0),
        policy_lib.example_batch(config.model, 1, with_targets=False),
    )
    params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), params)
    manager = checkpoint.make_manager(str(root), async_save=False)
    checkpoint.save(manager, 1, params, {"unused": np.zeros(1)}, params, {"val_loss": 1.0})
    manager.close()
    return str(root)


def _copy_config_only(policy_dir, tmp_path) -> str:
    workdir = tmp_path / "run"
    workdir.mkdir()
    for name in ("config.json", "model_config.json", "normalizer.json"):
        (workdir / name).write_text(open(os.path.join(policy_dir, name)).read())
    return str(workdir)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--which", "7"], "no checkpoint at step 7; have [1]"),
        (["--which", "newest"], "--which must be best, best_success, latest or a step"),
        (["--max_steps", "-1"], "--max_steps must be >= 1, got -1"),
        (["--replan_every", "0"], "--replan_every must be >= 1, got 0"),
    ],
)
def test_evaluate_names_bad_arguments(policy_dir, patched_env, tmp_path, capsys, extra,
                                      message):  # fmt: skip
    flags = ["--workdir", policy_dir, "--num_episodes", "1", "--out", str(tmp_path),
             "--no_progress", *extra]  # fmt: skip
    assert evaluate.main(flags) == 2
    assert_one_error_line(capsys.readouterr().err, message)


def test_evaluate_names_a_workdir_without_checkpoints(policy_dir, patched_env, tmp_path, capsys):
    workdir = _copy_config_only(policy_dir, tmp_path)
    assert evaluate.main(["--workdir", workdir, "--num_episodes", "1", "--no_progress"]) == 2
    assert_one_error_line(capsys.readouterr().err, "checkpoints: no checkpoints")


def test_evaluate_names_a_truncated_config_json(policy_dir, patched_env, tmp_path, capsys):
    workdir = _copy_config_only(policy_dir, tmp_path)
    truncate(os.path.join(workdir, "config.json"))
    assert evaluate.main(["--workdir", workdir, "--num_episodes", "1", "--no_progress"]) == 2
    assert_one_error_line(capsys.readouterr().err, "config.json: the run's config is not valid")


# ---------------------------------------------------------- experiments.generate_demos
@pytest.mark.parametrize(
    "extra, message",
    [
        (["--task", "lift_bal", "--episodes", "2"], "--task 'lift_bal': unknown task"),
        (["--task", "lift_ball", "--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["--task", "lift_ball", "--episodes", "2", "--batch", "0"], "--batch must be >= 1"),
        (["--task", "lift_ball", "--episodes", "2", "--num_points", "0"], "--num_points must"),
        (["--task", "lift_ball", "--episodes", "2", "--max_attempts", "0"], "--max_attempts"),
    ],
)
def test_generate_demos_names_bad_arguments(tmp_path, capsys, extra, message):
    assert generate_demos.main([*extra, "--out", str(tmp_path / "s.zarr")]) == 2
    assert_one_error_line(capsys.readouterr().err, message)
    assert not (tmp_path / "s.zarr").exists()


def test_generate_demos_names_a_damaged_store_to_extend(tmp_path, capsys):
    store = synthetic_store(tmp_path / "s.zarr", task="lift_ball")
    os.remove(os.path.join(store, "data", "points", "0.0.0"))
    assert generate_demos.main(["--task", "lift_ball", "--episodes", "8", "--out", store]) == 2
    assert_one_error_line(capsys.readouterr().err, store, "data/points lacks chunk file")


# ------------------------------------------------------------ evaluation promises
def test_the_default_batch_size_is_the_fewest_even_batches(patched_env, tmp_path):
    sizes = [bridge.default_batch_size(n) for n in (1, 2, 63, 64, 65, 100, 200, 1000)]
    assert sizes == [1, 2, 63, 64, 33, 50, 50, 63]
    flags = ["--policy", "expert", "--tasks", "lift_ball", "--num_episodes", "70", "--out",
             str(tmp_path), "--no_progress"]  # fmt: skip
    assert evaluate.main(flags) == 0
    with open(tmp_path / "eval" / "lift_ball.json") as f:
        assert json.load(f)["batch_size"] == 35  # two even batches, as the trainer evaluates


def test_episode_scenes_do_not_depend_on_the_batch_size(toy_env):
    """Episode i's keys are fold_in(key(seed), i) at any batch size: the expert, whose
    arithmetic rounds the same at any width here, scores every episode identically; a
    batch size and seed repeat exactly."""
    expert = expert_policy(toy_env)
    runs = {
        size: bridge.evaluate_policy(toy_env, expert, None, num_episodes=3,
                                       max_steps=EPISODE_STEPS, replan_every=4, seed=5,
                                       batch_size=size)["episodes"]
        for size in (1, 2)
    }  # fmt: skip
    for name in ("success", "steps_to_success", "final_success", "table_contacts"):
        np.testing.assert_array_equal(runs[1][name], runs[2][name], err_msg=name)
    again = bridge.evaluate_policy(toy_env, expert, None, num_episodes=3,
                                     max_steps=EPISODE_STEPS, replan_every=4, seed=5,
                                     batch_size=2)["episodes"]  # fmt: skip
    for name, values in runs[2].items():
        np.testing.assert_array_equal(again[name], values, err_msg=name)


def flagging_expert(env, bad_episode_ball_x: float) -> Policy:
    """The expert, with a carry flag like the PPI adapter's: False at every call of an
    episode whose ball lies at x > ``bad_episode_ball_x``."""
    expert = expert_policy(env)

    def init(params, state, key):
        return {"plan": expert.init(params, state, key), "inputs_finite": jnp.asarray(True)}

    def act(params, state, carry, key):
        actions, plan = expert.act(params, state, carry["plan"], key)
        finite = state.data["ball"][0] <= bad_episode_ball_x
        return actions, {"plan": plan, "inputs_finite": finite}

    return Policy(init=init, act=act)


def test_the_harness_counts_policy_calls_with_non_finite_inputs(toy_env):
    with pytest.warns(UserWarning, match=r"policy call\(s\) in \d+ of 6 episode\(s\) had NaN"):
        out = bridge.evaluate_policy(toy_env, flagging_expert(toy_env, 0.0), None,
                                       num_episodes=6, max_steps=EPISODE_STEPS, replan_every=4,
                                       seed=0, batch_size=3)  # fmt: skip
    calls = out["episodes"]["nonfinite_input_calls"]
    # Every call of a flagged episode counts (3 calls of 4 steps), the others none.
    assert set(calls.tolist()) == {0, EPISODE_STEPS // 4}
    assert out["nonfinite_input_calls"] == int(calls.sum())


def test_the_adapter_flags_non_finite_inputs_inside_jit(toy_env):
    cfg = tiny_run_config("never.zarr").model
    cfg.variant = "continuous"  # the cheapest variant to compile
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    params = jax.jit(pol.init)(
        jax.random.PRNGKey(0), policy_lib.example_batch(cfg, 1, with_targets=False)
    )
    adapter = bridge.adapter.make_rollout_policy(pol, toy_env.tracked_object)
    state = toy_env.reset(jax.random.PRNGKey(0))
    carry = adapter.init(params, state, jax.random.PRNGKey(1))
    assert bool(carry["inputs_finite"])
    act = jax.jit(adapter.act)
    _, good = act(params, state, carry, jax.random.PRNGKey(2))
    bad_carry = {**carry, "query_points": carry["query_points"].at[0, 0].set(jnp.nan)}
    _, bad = act(params, state, bad_carry, jax.random.PRNGKey(2))
    assert bool(good["inputs_finite"]) and not bool(bad["inputs_finite"])
