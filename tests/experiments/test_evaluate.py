"""experiments.evaluate: the harness on the toy env, the CLI end to end, the expert check.

The PPI runs use a tiny policy directory written the way the trainer writes one
(``config.json``, the policy spec, an Orbax checkpoint) with untrained weights:
the harness is under test, not the policy. Its rollouts go through the pure-JAX
toy env of tests/envs_mjx/test_rollout.py (``make_env`` is patched), so nothing
compiles MJX physics except the lift_ball test marked slow. The video tests film the toy
env through a small MJX scene whose mocap bodies follow its hands and ball (kinematics only).
"""

from __future__ import annotations

import json
import os
import sys

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "envs_mjx"))
from test_rollout import make_toy_env  # noqa: E402

from envs_mjx import video  # noqa: E402
from envs_mjx.camera import CameraSpec  # noqa: E402
from envs_mjx.rollout import Policy, episode_keys, expert_policy, rollout_episodes  # noqa: E402
from experiments import bridge, evaluate  # noqa: E402
from experiments.configs import ppi  # noqa: E402
from ppi_jax import checkpoint, presets  # noqa: E402
from ppi_jax import policy as policy_lib  # noqa: E402

NUM_POINTS = 48
EPISODE_STEPS = 12


def tiny_run_config(store: str):
    c = ppi.get_config("lift_ball,cpu")
    c.model = presets.model_config("tiny", c.model.variant)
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

    def make_env(task, variant=bridge.DEFAULT_VARIANT, run_config=None, overrides=None):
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
    mp.setattr(evaluate, "make_env", lambda task, *args, **kwargs: toy_env)
    outs = [str(tmp_path_factory.mktemp(f"out{i}")) for i in range(3)]
    try:
        for out, seed in zip(outs, (5, 5, 6), strict=True):
            flags = ["--workdir", workdir, "--num_episodes", "3", "--batch_size", "2",
                     "--seed", str(seed), "--out", out, "--no_progress"]  # fmt: skip
            assert evaluate.main(flags) == 0
    finally:
        mp.undo()
    return [read_report(out) for out in outs]


def test_loads_of_one_run_share_its_policy_and_rollout_policy(workdir, toy_env):
    """Repeated evaluations in one process reuse the compiled rollout: the same spec gives
    the same policy functions, the same (policy, env, settings) the same rollout policy."""
    config = bridge.load_run_config(workdir)
    (a, params_a), (b, params_b) = bridge.load_ppi_policy(workdir), bridge.load_ppi_policy(workdir)
    assert a is b and params_a is not params_b  # weights are read afresh
    first, _ = bridge.ppi_policy(workdir, toy_env, config, loaded=(a, params_a))
    again, _ = bridge.ppi_policy(workdir, toy_env, config, loaded=(b, params_b))
    assert first is again
    other, _ = bridge.ppi_policy(workdir, toy_env, config, loaded=(a, params_a), steps=1)
    assert other is not first
    # The trainer's in-training evaluation asks the same cache (no crop in this run).
    assert bridge.rollout_policy(a, toy_env) is first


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
    out = bridge.evaluate_policy(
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
    assert report["replan_every"] == bridge.DEFAULT_REPLAN_EVERY
    assert report["summary"]["num_episodes"] == 4
    table = capsys.readouterr().out
    assert "success % [95% CI]" in table and "lift_ball" in table and "n/a" in table


def test_variants_are_env_config_overrides(monkeypatch):
    from envs_mjx import registry

    seen = []
    monkeypatch.setattr(registry, "load", lambda name, config=None, **kw: seen.append(kw))
    bridge.make_env("lift_ball")
    bridge.make_env("lift_ball", "unseen_colours")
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


# ------------------------------------------------------------------------ videos
FILMED_XML = """
<mujoco>
  <asset><material name="dummy"/></asset>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 -1" size="3 3 0.1" rgba="0.6 0.5 0.4 1"/>
    <body name="ball" mocap="true"><geom type="sphere" size="0.1" rgba="0.9 0.2 0.2 1"/></body>
    <body name="left" mocap="true"><geom type="box" size="0.06 0.06 0.06" rgba="0.2 0.3 0.9 1"/>
    </body>
    <body name="right" mocap="true"><geom type="box" size="0.06 0.06 0.06" rgba="0.2 0.8 0.3 1"/>
    </body>
    <body name="spare">  <!-- MJX kinematics needs a degree of freedom -->
      <joint type="slide"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
    </body>
  </worldbody>
</mujoco>
"""


class FilmedToyEnv:
    """The toy env in an MJX scene: ``state.data`` is an ``mjx.Data`` whose mocap bodies sit
    at the ball and the hands (the toy's own data rides along in ``info["toy"]``)."""

    def __init__(self, toy):
        self.toy = toy
        self.mj_model = mujoco.MjModel.from_xml_string(FILMED_XML)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.cameras = (CameraSpec("front", (0.0, -3.5, 1.2), (0.0, 0.0, 0.0), fovy=50.0),)

    def __getattr__(self, name):  # config, name, tracked_object, max_episode_steps, ...
        if name == "toy":
            raise AttributeError(name)
        return getattr(self.toy, name)

    def _filmed(self, state):
        toy_data = state.data
        pos = jnp.stack([toy_data["ball"], toy_data["hands"][0], toy_data["hands"][1]])
        data = mjx.make_data(self.mjx_model).replace(mocap_pos=pos)
        data = mjx.kinematics(self.mjx_model, data)
        return state.replace(data=data, info={**state.info, "toy": toy_data})

    def _toy(self, state):
        return state.replace(data=state.info["toy"])

    def reset(self, key):
        return self._filmed(self.toy.reset(key))

    def step(self, state, action):
        return self._filmed(self.toy.step(self._toy(state), action))

    def expert_plan(self, state):
        return self.toy.expert_plan(self._toy(state))


@pytest.fixture(scope="module")
def filmed_env(toy_env):
    return FilmedToyEnv(toy_env)


def expert_flags(out, *extra):
    return ["--policy", "expert", "--tasks", "lift_ball", "--num_episodes", "3",
            "--batch_size", "2", "--seed", "3", "--out", str(out), "--no_progress",
            *extra]  # fmt: skip


def test_expert_cli_writes_videos_and_the_same_report(filmed_env, monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(evaluate, "make_env", lambda task, *args, **kwargs: filmed_env)
    assert evaluate.main(expert_flags(tmp_path / "plain")) == 0
    assert not (tmp_path / "plain" / "videos").exists()  # no video unless asked
    flags = expert_flags(tmp_path / "filmed", "--videos", "2", "--video_size", "32x24")
    assert evaluate.main(flags) == 0
    assert "rendering 2 video(s), camera front, 32x24" in capsys.readouterr().out
    plain, filmed = read_report(tmp_path / "plain"), read_report(tmp_path / "filmed")
    for report in (plain, filmed):
        report.pop("wall_s"), report.pop("first_batch_s")
    assert filmed == plain  # recording is output only
    videos = tmp_path / "filmed" / "videos"
    assert sorted(p.name for p in videos.iterdir()) == ["lift_ball_0.gif", "lift_ball_1.gif"]
    frames = iio.imread(videos / "lift_ball_0.gif", index=None, plugin="pillow")
    # One frame per step, less the still ones Pillow merges (the hand stops after 4 steps).
    assert frames.ndim == 4 and frames.shape[1:] == (24, 32, 3)
    assert 4 <= frames.shape[0] <= EPISODE_STEPS
    assert len({f.tobytes() for f in frames}) == frames.shape[0]
    assert iio.immeta(videos / "lift_ball_0.gif", plugin="pillow")["duration"] == 100  # 10 Hz


def predicting_expert(env) -> Policy:
    """The expert with a carry shaped like the PPI adapter's: each call "predicts" a
    pointflow (1, 4, 3) on the ball and keyposes (2, 1, 8) at the hands' current poses."""
    expert = expert_policy(env)

    def init(params, state, key):
        return {"plan": expert.init(params, state, key), "query_points": jnp.zeros((4, 3)),
                "pointflow": jnp.zeros((1, 4, 3)), "keyposes": jnp.zeros((2, 1, 8))}  # fmt: skip

    def act(params, state, carry, key):
        actions, plan = expert.act(params, state, carry["plan"], key)
        ball = state.info["toy"]["ball"]
        return actions, {**carry, "plan": plan, "pointflow": jnp.broadcast_to(ball, (1, 4, 3)),
                         "keyposes": state.obs["proprio"][:, None]}  # fmt: skip

    return Policy(init=init, act=act)


def test_recordings_carry_the_first_episodes_and_their_predictions(filmed_env, monkeypatch):
    steps = 6
    out = bridge.evaluate_policy(
        filmed_env, predicting_expert(filmed_env), None, num_episodes=3, max_steps=steps,
        replan_every=3, seed=1, batch_size=2, record=3,
    )  # fmt: skip
    recordings = out["recordings"]
    assert len(recordings) == 3  # two from the first batch, one from the second
    ngeom = filmed_env.mj_model.ngeom
    keys = episode_keys(jax.random.PRNGKey(1), 3)
    for i, rec in enumerate(recordings):
        assert rec["geom_xpos"].shape == (steps, ngeom, 3)
        assert rec["geom_xmat"].shape == (steps, ngeom, 3, 3)
        np.testing.assert_array_equal(rec["call_steps"], [0, 3])
        # Geom 1 is the ball, where the reset of episode i put it (episode key -> reset key).
        ball = filmed_env.toy.reset(jax.random.split(keys[i], 3)[0]).data["ball"]
        np.testing.assert_allclose(rec["geom_xpos"][:, 1], np.broadcast_to(ball, (steps, 3)),
                                   atol=1e-6)  # fmt: skip
        np.testing.assert_allclose(rec["pointflow"], np.broadcast_to(ball, (2, 1, 4, 3)),
                                   atol=1e-6)  # fmt: skip
        # Keyposes were the hands (geoms 2, 3) at the step of each call.
        np.testing.assert_allclose(rec["keyposes"][:, :, 0, :3],
                                   rec["geom_xpos"][rec["call_steps"], 2:4], atol=1e-6)  # fmt: skip

    written = {}
    monkeypatch.setattr(video, "write_video", lambda path, frames, fps: written.update(
        {path: (np.array(frames), fps)}))  # fmt: skip
    bridge.write_videos(filmed_env, recordings[:1], ["v.gif"], size=(40, 30), log=lambda m: 0)
    frames, fps = written["v.gif"]
    assert frames.shape == (steps, 30, 40, 3) and fps == pytest.approx(10.0)
    # Frame 0: the pointflow (first keyframe: yellow) on the ball; every frame: both arms'
    # keypose discs (keyframe 0 colours of ARM_COLORS).
    spec = video.video_camera(filmed_env.cameras, "front", 40, 30)
    row, col = np.rint(video.to_pixels(spec, recordings[0]["geom_xpos"][0, 1][None])[0])
    yellow = np.round(np.asarray(video.POINTFLOW_COLORS[0]) * 255)
    np.testing.assert_array_equal(frames[0, int(row), int(col)], yellow)
    for frame in frames:
        for colours in video.ARM_COLORS:
            assert np.all(frame == np.round(np.asarray(colours[0]) * 255), axis=-1).any()


def test_bad_video_flags_stop_before_any_rollout(patched_env, filmed_env, monkeypatch, capsys):
    # The plain toy env has no cameras.
    assert evaluate.main(expert_flags("x", "--videos", "1")) == 2
    assert "--video_camera: lift_ball: no camera 'front'" in capsys.readouterr().err
    monkeypatch.setattr(evaluate, "make_env", lambda *a, **k: filmed_env)
    assert evaluate.main(expert_flags("x", "--videos", "1", "--video_camera", "top")) == 2
    assert "this env's cameras: front" in capsys.readouterr().err
    assert evaluate.main(expert_flags("x", "--videos", "-1")) == 2
    assert "--videos must be >= 0" in capsys.readouterr().err
    assert evaluate.main(expert_flags("x", "--videos", "1", "--video_size", "32")) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    monkeypatch.setattr(video, "_has_ffmpeg", lambda: False)
    assert evaluate.main(expert_flags("x", "--videos", "1", "--video_format", "mp4")) == 2
    assert "imageio-ffmpeg" in capsys.readouterr().err
    assert not os.path.exists("x")


@pytest.mark.slow
def test_expert_through_the_harness_reproduces_rollout_on_lift_ball():
    """The real task: harness and rollout_episodes agree, and the expert succeeds cleanly."""
    from envs_mjx import registry

    env = registry.load("lift_ball", num_points=64)
    expert, steps = expert_policy(env), env.max_episode_steps
    out = bridge.evaluate_policy(
        env, expert, None, num_episodes=3, max_steps=steps, replan_every=10, seed=2024,
        batch_size=2, trace=3,
    )  # fmt: skip
    keys = episode_keys(jax.random.PRNGKey(2024), 4)
    # Same logging options as the harness, so the compiled program is shared (logging
    # is output only: tests/envs_mjx/test_metrics.py).
    ref = [
        rollout_episodes(env, expert, None, keys[i : i + 2], steps, 10,
                         step_log=bridge.traces.step_log_for(False, True), carry_log=True)
        for i in (0, 2)
    ]  # fmt: skip
    for trace in out["traces"]:  # the expert lifts the ball past the line with both hands
        summary = bridge.traces.trace_summary(trace, int(env.tracked_object))
        assert summary["both_held_step"] >= 0
        assert summary["lift_max_both_held"] >= env.config.lift_height
        assert summary["open_while_held"] == [0, 0]
    for name in ("success", "steps_to_success", "final_success"):
        expected = np.concatenate([np.asarray(r[name]) for r in ref])[:3]
        np.testing.assert_array_equal(out["episodes"][name], expected, err_msg=name)
    assert out["summary"]["successes"] == 3
    assert out["summary"]["table_contacts_per_episode"] == 0.0
