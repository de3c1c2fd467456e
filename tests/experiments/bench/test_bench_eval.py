"""experiments.bench.eval: the report's fields and arithmetic, through ``main([...])``.

The fast test runs the ``cpu`` preset through the real harness (trainer config,
policy adapter, ``bridge.evaluate_policy``, component timings) on the pure-JAX
toy env of tests/envs_mjx/test_rollout.py: ``bridge.make_env`` is patched, and so
is ``bench_eval.env_components`` (the toy env has no MJX model to ray-cast), so
nothing compiles MJX physics; the ``tiny`` model stands in for the preset's to keep
its two compilations (rollout, policy component) short. The same command
on the real lift_tray env with the real ``cpu`` model is marked slow (about 5
minutes on 2 CPU cores, 3 of them compiling the rollout).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import jax
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "envs_mjx"))
from test_rollout import make_toy_env  # noqa: E402

from experiments import bridge  # noqa: E402
from experiments.bench import eval as bench_eval  # noqa: E402
from ppi_jax import presets  # noqa: E402

REAL_PRESET_CONFIG = bench_eval.preset_config
BATCH, EPISODES, MAX_STEPS = 2, 4, 12  # 2 batches; 2 policy calls, 20 executed steps
# lift_tray: its trainer config has no input crop box (the toy cloud lies anywhere)


def tiny_preset_config(task, preset, dtype, attention):
    """The benchmark's config with the ``tiny`` model in place of the preset's (compile
    time), its chunk long enough for the benchmark's replanning every 10 steps."""
    config = REAL_PRESET_CONFIG(task, preset, dtype, attention)
    real = config.model
    config.model = presets.model_config("tiny", real.variant)
    config.model.update(dtype=real.dtype, attention_implementation=real.attention_implementation,
                        horizon=11)  # fmt: skip
    return config


def toy_components(env):
    """Physics and rendering of the toy env, split like ``env_components``."""

    def physics(data):
        return {**data, "hands": 0.5 * data["hands"]}

    def render(data, key):
        hands = data["hands"]
        return env._observe(hands, data["opening"], hands, data["ball"], key, 0)

    return physics, render


def check_report(results: dict, num_episodes: int, max_steps: int, batch: int,
                 lazy: bool = False) -> dict:  # fmt: skip
    """Fields present and consistent with each other; returns the row. ``lazy``: the env
    renders only at reset and before policy calls (``step_without_cloud``)."""
    env = results["environment"]
    assert env["backend"] == "cpu" and env["jax"] == jax.__version__
    (row,) = results["rows"]
    assert row["preset"] == "cpu" and row["sampler"] == "ddim" and row["replan_every"] == 10
    assert (row["batch_size"], row["num_episodes"], row["max_steps"]) == (
        batch,
        num_episodes,
        max_steps,
    )
    n = row["per_episode"]
    assert n["policy_calls"] == math.ceil(max_steps / 10)
    assert n["env_steps"] == min(10, max_steps) * n["policy_calls"]
    assert n["observations"] == (1 + n["policy_calls"] if lazy else n["env_steps"])
    assert row["num_batches"] == math.ceil(num_episodes / batch)
    # The throughput is the measured wall time, not something else.
    assert row["wall_s"] > 0 and row["compile_s"] >= 0
    assert row["batch_s"] == pytest.approx(row["wall_s"] / row["num_batches"])
    assert row["episodes_per_min"] == pytest.approx(60 * num_episodes / row["wall_s"])
    assert row["minutes_per_1000_episodes"] == pytest.approx(
        1000 * row["wall_s"] / (60 * num_episodes)
    )
    assert row["minutes_per_1000_episodes_with_compile"] == pytest.approx(
        row["minutes_per_1000_episodes"] + row["compile_s"] / 60
    )
    assert row["compile_s"] == pytest.approx(max(row["first_batch_s"] - row["batch_s"], 0))
    # Component shares: positive, each its time over the end-to-end time of one batch.
    parts = row["components"]
    calls = {"physics": n["env_steps"], "rendering": n["observations"],
             "policy": n["policy_calls"], "env_step": n["env_steps"]}  # fmt: skip
    for name, count in calls.items():
        part = parts[name]
        assert part["calls"] == count, name
        assert part["seconds"] > 0 and part["share"] > 0 and part["compile_s"] > 0, name
        assert part["share"] == pytest.approx(part["seconds"] / row["batch_s"]), name
    total = sum(parts[k]["seconds"] for k in ("physics", "rendering", "policy"))
    assert row["components_s"] == pytest.approx(total)
    assert row["components_over_end_to_end"] == pytest.approx(total / row["batch_s"])
    assert "component" in row["shares_note"]
    return row


def use_toy_env() -> None:
    """Patches ``bench_eval`` to run on the toy env with the shrunk model (a process's life)."""
    toy = make_toy_env(num_points=48, max_episode_steps=MAX_STEPS)
    bridge.make_env = lambda task, variant="default", run_config=None: toy
    bench_eval.env_components = toy_components
    bench_eval.preset_config = tiny_preset_config


# A child process, so that XLA's CPU backend can skip most of its LLVM optimisation
# (jax_disable_most_optimizations: two thirds of the compile time, which is nearly
# all of this test) without changing the compilations of the rest of the test run.
DRIVER = """
import sys
sys.path[:0] = {paths!r}
from test_bench_eval import use_toy_env
use_toy_env()
from experiments.bench import eval as bench_eval
sys.exit(bench_eval.main(sys.argv[1:]))
"""


@pytest.mark.slow  # ~50 s of compile; slow to keep CI under 25 minutes
def test_main_cpu_preset_report(tmp_path):
    out = tmp_path / "bench.json"
    flags = ["--presets", "cpu", "--task", "lift_tray", "--batch_size", str(BATCH),
             "--num_episodes", str(EPISODES), "--out", str(out)]  # fmt: skip
    here = os.path.dirname(os.path.abspath(__file__))
    paths = [here, os.path.join(here, "..", "..", "envs_mjx")]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", DRIVER.format(paths=paths), *flags],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out) as f:
        results = json.load(f)
    check_report(results, EPISODES, MAX_STEPS, BATCH)
    assert "episodes/min" in proc.stdout and "1000 episodes" in proc.stdout
    assert "measured end to end" in proc.stdout


def test_bad_flags_stop_before_work():
    with pytest.raises(SystemExit, match="unknown presets"):
        bench_eval.main(["--presets", "huge"])
    with pytest.raises(SystemExit, match="needs --dtype bfloat16"):
        bench_eval.main(["--attention", "cudnn"])


@pytest.mark.slow
def test_main_cpu_preset_on_lift_tray(tmp_path):
    out = tmp_path / "bench.json"
    flags = ["--presets", "cpu", "--task", "lift_tray", "--batch_size", "2",
             "--num_episodes", "2", "--max_steps", "4", "--out", str(out)]  # fmt: skip
    assert bench_eval.main(flags) == 0
    with open(out) as f:
        results = json.load(f)
    row = check_report(results, 2, 4, 2, lazy=True)
    assert row["per_episode"]["physics_steps"] == 4 * 20  # 20 substeps per control step


def test_renders_are_counted_per_policy_call_for_lazy_envs():
    """An env with ``step_without_cloud`` renders at reset and before each policy call."""
    from types import SimpleNamespace

    every = SimpleNamespace(substeps=20)
    lazy = SimpleNamespace(substeps=20, step_without_cloud=lambda s, a: s)
    assert bench_eval.episode_counts(every, 90, 10)["observations"] == 90
    n = bench_eval.episode_counts(lazy, 90, 10)
    assert (n["observations"], n["policy_calls"], n["physics_steps"]) == (10, 9, 1800)
