"""End to end on a tiny config: demos -> train -> crash -> resume -> load_policy -> rollout.

The env is the pure-JAX toy env of tests/envs_mjx/test_rollout.py (same protocol
as the MJX tasks, no physics compile), so the whole pipeline of
``experiments.train.run`` runs in well under a minute.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "envs_mjx"))
from test_rollout import make_toy_env  # noqa: E402

from experiments import train as train_main  # noqa: E402
from experiments.bridge import adapter  # noqa: E402
from experiments.configs import ppi  # noqa: E402
from ppi_jax import presets, train  # noqa: E402

NUM_POINTS = 48


class Crash(RuntimeError):
    pass


def smoke_config(tmp_path):
    c = ppi.get_config("lift_ball,cpu")
    c.model = presets.model_config("tiny", c.model.variant)
    c.data.path = str(tmp_path / "toy.zarr")
    c.data.crop_lo, c.data.crop_hi = (), ()  # the lift_ball crop box means nothing here
    c.demos.update(num_episodes=6, batch=4, settle_steps=2, num_points=NUM_POINTS)
    c.train.update(
        batch_size=4, num_steps=8, warmup_steps=1, log_every=2, checkpoint_every=4,
        val_batches=1, progress=False, eval_every=4,
    )  # fmt: skip
    c.eval.update(num_episodes=3, max_steps=12, replan_every=4, train_episodes=2)
    return c


def test_demos_train_crash_resume_load_and_evaluate(tmp_path):
    env = make_toy_env(num_points=NUM_POINTS, max_episode_steps=12)
    config = smoke_config(tmp_path)
    workdir = str(tmp_path / "run")
    logs = []

    # 1. demos, then a training run that dies after its step-4 checkpoint.
    train_main.ensure_demos(config, env=env, log=logs.append)
    assert train_main.committed_episodes(config.data.path) == 6

    def crash(step, record):
        if step == 6:
            raise Crash("simulated crash")

    with pytest.raises(Crash):
        train.train_and_evaluate(config, workdir, callback=crash)

    # 2. The same command resumes from step 4, finishes and evaluates closed loop.
    out = train_main.run(config, workdir, env=env, log=logs.append)
    assert out["train"]["start_step"] == 4 and out["train"]["step"] == 8
    steps = [(r["step"], r["split"]) for r in train.read_metrics(workdir)]
    # The crashed run had no evaluate function; the resumed one evaluates at step 8.
    assert steps == [(2, "train"), (4, "train"), (4, "val"), (6, "train"), (8, "train"),
                     (8, "val"), (8, "eval")]  # fmt: skip
    evals = [r for r in train.read_metrics(workdir) if r["split"] == "eval"]
    assert evals[0]["episodes"] == 2 and 0.0 <= evals[0]["success_rate"] <= 1.0
    assert out["train"]["best_success_step"] == 8
    assert os.path.getsize(os.path.join(workdir, "training.png")) > 1000
    report = out["eval"]
    assert report["num_episodes"] == 3 and 0.0 <= report["success_rate"] <= 1.0
    lo, hi = report["success_ci95"]
    assert lo <= report["success_rate"] <= hi
    with open(os.path.join(workdir, "eval.json")) as f:
        assert json.load(f) == report
    assert any("success" in line for line in logs)


def test_adapter_builds_training_shaped_observations():
    import jax

    from ppi_jax import observation
    from ppi_jax import policy as policy_lib

    env = make_toy_env(num_points=NUM_POINTS)
    state = env.reset(jax.random.PRNGKey(0))
    cfg = presets.model_config("tiny")  # 32 points, 8 query points, a 6-step chunk
    segment = np.asarray(state.obs["segment"])
    points = np.asarray(state.obs["points"])
    q = observation.first_frame_queries(jax.random.PRNGKey(1), state.obs, env.tracked_object, 8)
    object_points = points[observation.query_candidates(segment, env.tracked_object, xp=np)]
    for p in np.asarray(q):  # every query point is a point of the tracked object
        assert np.min(np.linalg.norm(object_points - p, axis=-1)) < 1e-7
    assert len({tuple(p) for p in np.asarray(q).round(6)}) == 8  # distinct (12 available)
    obs = adapter.observation(state, q, cfg, jax.random.PRNGKey(2))
    assert policy_lib.check_batch(cfg, obs, with_targets=False) == 1
    lang = np.zeros(cfg.lang_dim)
    lang[int(state.info["instruction"])] = 1
    np.testing.assert_array_equal(obs["lang"][0], lang)
    feats = np.asarray(obs["features"][0])
    np.testing.assert_allclose(feats * 255, np.round(feats * 255), atol=1e-4)  # 8-bit colours
    # With a crop box every observed point lies inside it.
    lo, hi = points.min(0), np.median(points, 0)
    cropped = adapter.observation(state, q, cfg, jax.random.PRNGKey(3), crop=(lo, hi))
    assert np.all((cropped["points"][0] >= lo) & (cropped["points"][0] <= hi))
    chunk = np.arange(2 * 6 * 8, dtype=np.float32).reshape(1, 2, 6, 8)
    actions = np.asarray(adapter.chunk_to_env_actions(chunk))
    assert actions.shape == (5, 2, 8)
    np.testing.assert_array_equal(actions[0], chunk[0, :, 1])  # index 0 (current pose) dropped


def test_config_argument_and_overrides_are_checked():
    assert ppi.parse_arg(None) == ("lift_ball", "cpu", "ppi")
    assert ppi.parse_arg("continuous,push_box") == ("push_box", "paper", "continuous")
    with pytest.raises(ValueError, match="unknown part 'gpu'"):
        ppi.get_config("lift_ball,gpu")
    with pytest.raises(ValueError, match="two presets"):
        ppi.get_config("cpu,paper")
    c = ppi.get_config("lift_ball,cpu")
    train_main.validate(c)
    c.eval.replan_every = c.model.horizon
    with pytest.raises(ValueError, match="replan_every=16 must be < model.horizon=16"):
        train_main.validate(c)
    c = ppi.get_config("lift_ball,cpu")
    c.unlock()
    c.evaluation = {}
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['evaluation'\]"):
        train_main.validate(c)
    c = ppi.get_config("lift_ball,cpu")
    c.demos.num_points = 100
    with pytest.raises(ValueError, match="demos.num_points=100 < model.num_points=256"):
        train_main.validate(c)


def test_paper_long_trains_the_authors_epochs_of_the_training_split(tmp_path):
    from ppi_jax import data

    c = ppi.get_config("push_box,paper_long")
    assert c.model.preset == "paper" and c.train_epochs == 1000 and c.train.batch_size == 64
    assert c.eval.replan_every == 10 and ppi.get_config("lift_ball,paper").eval.replan_every == 5
    assert ppi.get_config("lift_tray,paper_long").train.batch_size == 16
    data.write_synthetic_store(str(tmp_path / "s.zarr"), num_episodes=5, episode_len=20)
    c.data.path = str(tmp_path / "s.zarr")
    c.data.val_fraction = 0.2  # one of the 5 episodes: 4 x 20 training frames
    out = train_main.with_epoch_budget(c)
    assert out.train.num_steps == -(-1000 * 80 // 64)  # ceil(1000 epochs * 80 frames / 64)
    assert train_main.with_epoch_budget(ppi.get_config("lift_ball,cpu")).train.num_steps == 2400
    c.train_epochs = -1
    with pytest.raises(ValueError, match="train_epochs"):
        train_main.validate(c)


def test_cpu_long_is_the_cpu_recipe_with_only_its_training_length_changed():
    short, long = (
        ppi.get_config("handover_item_easy,cpu"),
        ppi.get_config("handover_item_easy,cpu_long"),
    )
    assert long.train.num_steps == ppi.CPU_LONG_STEPS > short.train.num_steps == 2400
    a, b = short.to_dict(), long.to_dict()
    for d in (a, b):
        d["train"].pop("num_steps"), d["train"].pop("checkpoint_every"), d.pop("run_name")
    assert a == b  # same model, data, demos and evaluation


def test_cpu_configs_train_the_cpu_preset_and_tiny_is_it_shrunk():
    for arg in ("lift_ball,cpu", "handover_item_easy,cpu_long,keyframe"):
        m = ppi.get_config(arg).model
        assert m.to_dict() == presets.model_config("cpu", m.variant).to_dict(), arg
    cpu = presets.model_config("cpu")
    assert (cpu.width, cpu.num_heads, cpu.ffn_hidden, cpu.state_hidden) == (48, 4, 48, 48)
    assert (cpu.num_points, cpu.num_query, cpu.num_keyposes, cpu.horizon) == (256, 32, 4, 16)
    assert [(lvl["num_centroids"], lvl["mlp"][-1]) for lvl in cpu.sa_levels] == [(64, 64), (16, 48)]
    d = cpu.diffusion
    assert (d.num_train_steps, d.beta_start, d.beta_end) == (100, 1e-3, 0.2)
    assert (d.sampler, d.num_inference_steps) == ("ddim", 10)
    tiny, cpu = presets.model_config("tiny").to_dict(), cpu.to_dict()
    assert {k for k in cpu if tiny[k] != cpu[k]} == {
        "preset", "width", "num_heads", "ffn_hidden", "state_hidden", "num_points", "num_query",
        "horizon", "sa_levels", "diffusion",
    }  # fmt: skip
    assert {k for k in cpu["diffusion"] if tiny["diffusion"][k] != cpu["diffusion"][k]} == {
        "num_train_steps", "num_inference_steps",
    }  # fmt: skip
    with pytest.raises(ValueError, match="unknown part 'tiny'"):
        ppi.get_config("lift_ball,tiny")  # a test model, without a training recipe


@pytest.mark.parametrize(
    "flag, message",
    [
        ("--config.train.batch_sise=8", "batch_sise"),
        ("--config.train.batch_size=0", "train.batch_size=0 must be >= 1"),
    ],
)
def test_command_line_rejects_bad_configs_before_any_work(tmp_path, flag, message):
    import subprocess

    workdir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.train", flag, f"--workdir={workdir}",
         f"--config.data.path={tmp_path / 'never.zarr'}"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )  # fmt: skip
    assert proc.returncode != 0
    assert message in proc.stderr
    assert not workdir.exists() and not (tmp_path / "never.zarr").exists()
