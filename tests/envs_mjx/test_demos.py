"""Tests of envs_mjx.demos (zarr demonstrations) on the toy env of test_rollout."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest
import zarr
from test_rollout import make_toy_env

from envs_mjx import demos, scene
from envs_mjx.rollout import episode_keys, expert_policy, rollout_episodes

SETTLE = 2
BATCH = 4


@pytest.fixture(scope="module")
def env():
    # One env object for the module: the compiled rollout is cached per env.
    return make_toy_env(num_points=8, max_episode_steps=12)


def generate(env, path, num_episodes=5, seed=0, **kwargs):
    kwargs = {"batch": BATCH, "settle_steps": SETTLE, "progress": False, "log": None, **kwargs}
    return demos.generate_demos(env, str(path), num_episodes, seed=seed, **kwargs)


def all_arrays(path) -> dict[str, np.ndarray]:
    root = zarr.open_group(str(path), mode="r")
    return {
        f"{group}/{name}": array[:]
        for group in ("data", "meta")
        for name, array in root[group].arrays()
    }


def assert_same_arrays(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_stores_are_written_in_zarr_format_2(env, tmp_path):
    """The on-disk format zarr-python 2 reads (Diffusion Policy's and DP3's readers):
    ``.zgroup`` / ``.zarray`` / ``.zattrs`` JSON, numpy dtype strings, blosc chunks."""
    path = tmp_path / "toy.zarr"
    generate(env, path, num_episodes=2)
    assert demos.ZARR_FORMAT == 2 and demos.is_zarr_group(str(path))
    files = {os.path.relpath(os.path.join(d, f), path) for d, _, fs in os.walk(path) for f in fs}
    assert not [f for f in files if f.endswith("zarr.json")]
    for group in ("", "data", "meta"):
        with open(os.path.join(path, group, ".zgroup")) as f:
            assert json.load(f) == {"zarr_format": 2}
    with open(os.path.join(path, ".zattrs")) as f:
        assert json.load(f)["format"] == demos.FORMAT_NAME
    arrays = all_arrays(path)
    for name, values in arrays.items():
        with open(os.path.join(path, name, ".zarray")) as f:
            meta = json.load(f)
        assert meta["zarr_format"] == 2 and meta["compressor"]["id"] == "blosc", name
        assert np.dtype(meta["dtype"]) == values.dtype, name
        assert tuple(meta["shape"]) == values.shape, name
        # Chunk files named the format-2 way: row-chunk indices joined by dots.
        assert os.path.isfile(os.path.join(path, name, ".".join(["0"] * values.ndim))), name


def test_demo_lengths_closed_form():
    lengths = demos.demo_lengths(np.array([-1, 0, 1, 5, 11]), settle_steps=3, max_steps=12)
    np.testing.assert_array_equal(lengths, [0, 0, 4, 8, 12])


def test_store_holds_the_successful_expert_episodes(env, tmp_path):
    path = tmp_path / "toy.zarr"
    summary = generate(env, path, num_episodes=5, seed=7)
    demo = demos.read_demos(str(path))
    assert summary["complete"] and demo["num_episodes"] == 5 == summary["num_episodes"]

    # Redo the attempts by hand and keep the successful ones, in attempt order.
    keys = episode_keys(jax.random.key(7), summary["attempts"])
    ref = jax.device_get(
        rollout_episodes(env, expert_policy(env), None, keys, 12, 12, return_trajectory=True)
    )
    successful = np.flatnonzero(ref["steps_to_success"] > 0)
    assert summary["dropped"] == summary["attempts"] - successful.size > 0
    assert summary["attempts"] % BATCH == 0
    kept = successful[:5]
    np.testing.assert_array_equal(demo["meta"]["episode_seed"], kept)
    np.testing.assert_array_equal(demo["meta"]["steps_to_success"], ref["steps_to_success"][kept])
    expected_lengths = np.minimum(ref["steps_to_success"][kept] + SETTLE, 12)
    np.testing.assert_array_equal(
        np.diff(demo["meta"]["episode_ends"], prepend=0), expected_lengths
    )
    traj = ref["trajectory"]
    for episode, (i, frames) in enumerate(zip(kept, demo["episode_slices"], strict=True)):
        length = expected_lengths[episode]
        data = {name: values[frames] for name, values in demo["data"].items()}
        np.testing.assert_array_equal(data["points"], traj["obs"]["points"][i, :length])
        np.testing.assert_array_equal(data["action"], traj["action"][i, :length])
        np.testing.assert_array_equal(data["joint_vel"], traj["obs"]["joint_vel"][i, :length])
        np.testing.assert_array_equal(data["object_pose"], traj["info"]["object_pose"][i, :length])
        np.testing.assert_array_equal(data["grasp"], traj["info"]["grasp"][i, :length])
        colors = traj["obs"]["colors"][i, :length]
        assert np.abs(data["colors"] / 255.0 - colors).max() <= 0.5 / 255 + 1e-6
        np.testing.assert_array_equal(data["segment"], traj["obs"]["segment"][i, :length])
        assert demo["meta"]["instruction"][episode] == traj["info"]["instruction"][i, 0]
        # The stored frames end SETTLE frames after the first successful one.
        success = traj["metrics"]["success"][i, :length]
        assert success[length - SETTLE - 1] == 1 and not success[: length - SETTLE - 1].any()

    dtypes = {name: values.dtype for name, values in demo["data"].items()}
    assert dtypes["points"] == np.float32 and dtypes["colors"] == np.uint8
    assert dtypes["segment"] == np.int16 and dtypes["grasp"] == np.bool_
    assert demo["data"]["proprio"].shape[1:] == (2, 8)
    assert demo["meta"]["episode_ends"].dtype == np.int64
    attrs = demo["attrs"]
    assert attrs["format_version"] == demos.FORMAT_VERSION and attrs["task"] == "toy_reach"
    assert attrs["instructions"] == list(env.instructions) and attrs["seed"] == 7
    assert attrs["env_config"] == json.loads(env.config.to_json())
    assert attrs["tracked_object"] == 0 and attrs["control_dt"] == pytest.approx(0.1)


def test_same_seed_gives_bit_identical_arrays(env, tmp_path):
    generate(env, tmp_path / "a.zarr", seed=3)
    generate(env, tmp_path / "b.zarr", seed=3)
    generate(env, tmp_path / "c.zarr", seed=4)
    first, second = all_arrays(tmp_path / "a.zarr"), all_arrays(tmp_path / "b.zarr")
    assert_same_arrays(first, second)
    other = all_arrays(tmp_path / "c.zarr")
    assert not np.array_equal(first["data/points"][:10], other["data/points"][:10])


def test_refuses_to_overwrite_unless_asked(env, tmp_path):
    path = tmp_path / "s.zarr"
    generate(env, path, num_episodes=2, seed=0)
    with pytest.raises(FileExistsError, match="seed"):
        generate(env, path, num_episodes=2, seed=1)
    generate(env, path, num_episodes=2, seed=1, overwrite=True)
    assert demos.read_demos(str(path))["attrs"]["seed"] == 1

    other = tmp_path / "not_a_store"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="not a"):
            generate(env, other, num_episodes=1, overwrite=overwrite)
    assert (other / "notes.txt").read_text() == "keep me"


def test_complete_store_is_left_as_is(env, tmp_path):
    path = tmp_path / "done.zarr"
    generate(env, path, num_episodes=3, seed=2)
    before = all_arrays(path)
    summary = generate(env, path, num_episodes=3, seed=2)
    assert summary["complete"] and summary["num_episodes"] == 3
    assert_same_arrays(before, all_arrays(path))


@pytest.mark.parametrize(
    "interrupted_step", ["_append_episodes_meta", "_append_episode_ends", "_commit"]
)
def test_interrupted_run_resumes_to_the_same_arrays(env, tmp_path, monkeypatch, interrupted_step):
    reference = tmp_path / "uninterrupted.zarr"
    generate(env, reference, num_episodes=7, seed=5)

    path = tmp_path / "interrupted.zarr"
    original = getattr(demos, interrupted_step)
    calls = []

    def interrupt_on_second_batch(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if Ctrl-C hit in the middle of batch 2
        return original(*args, **kwargs)

    monkeypatch.setattr(demos, interrupted_step, interrupt_on_second_batch)
    with pytest.raises(KeyboardInterrupt):
        generate(env, path, num_episodes=7, seed=5)
    monkeypatch.setattr(demos, interrupted_step, original)

    # The partial store is readable and holds exactly the first committed batch.
    partial = demos.read_demos(str(path))
    first_batch = demos.read_demos(str(reference))["meta"]["episode_seed"] < BATCH
    assert partial["num_episodes"] == first_batch.sum()
    assert partial["num_frames"] == partial["data"]["points"].shape[0]

    summary = generate(env, path, num_episodes=7, seed=5)
    assert summary["complete"]
    assert_same_arrays(all_arrays(reference), all_arrays(path))
    assert demos.read_demos(str(path))["attrs"]["attempts"] == summary["attempts"]


def test_read_demos_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no demo store"):
        demos.read_demos(str(tmp_path / "missing.zarr"))
    foreign = zarr.open_group(str(tmp_path / "foreign.zarr"), mode="w")
    foreign.create_array("x", shape=(3,), dtype="f4")
    with pytest.raises(ValueError, match="is not a"):
        demos.read_demos(str(tmp_path / "foreign.zarr"))
    (tmp_path / "plain_dir").mkdir()
    with pytest.raises(ValueError, match="is not a"):
        demos.read_demos(str(tmp_path / "plain_dir"))


def test_read_demos_rejects_other_format_versions(env, tmp_path):
    path = tmp_path / "v.zarr"
    generate(env, path, num_episodes=1)
    zarr.open_group(str(path), mode="r+").update_attributes({"format_version": 99})
    with pytest.raises(ValueError, match="format_version 99"):
        demos.read_demos(str(path))


def test_lazy_read_matches_loaded_read(env, tmp_path):
    path = tmp_path / "lazy.zarr"
    generate(env, path, num_episodes=2)
    loaded, lazy = demos.read_demos(str(path)), demos.read_demos(str(path), load=False)
    frames = loaded["episode_slices"][1]
    np.testing.assert_array_equal(lazy["data"]["points"][frames], loaded["data"]["points"][frames])


def test_bad_arguments_raise(env, tmp_path):
    with pytest.raises(ValueError, match="settle_steps"):
        generate(env, tmp_path / "x.zarr", settle_steps=0)
    with pytest.raises(ValueError, match="batch"):
        generate(env, tmp_path / "x.zarr", batch=0)
    assert not os.path.exists(tmp_path / "x.zarr")


def test_max_attempts_stops_short(env, tmp_path):
    summary = generate(env, tmp_path / "short.zarr", num_episodes=50, max_attempts=BATCH)
    assert not summary["complete"] and summary["attempts"] == BATCH
    assert demos.read_demos(str(tmp_path / "short.zarr"))["num_episodes"] == summary["num_episodes"]


def test_command_line_entry_point(env, tmp_path, monkeypatch, capsys):
    from envs_mjx import registry
    from experiments import generate_demos as cli

    loaded = []

    def fake_load(name, **overrides):
        loaded.append((name, overrides))
        return env

    monkeypatch.setattr(registry, "load", fake_load)
    monkeypatch.setattr(registry, "ALL_TASKS", (*registry.ALL_TASKS, "toy_reach"))
    path = str(tmp_path / "cli.zarr")
    argv = ["--task", "toy_reach", "--episodes", "3", "--out", path, "--batch", str(BATCH)]
    argv += ["--settle_steps", str(SETTLE), "--no_progress"]
    assert cli.main(argv + ["--num_points", "8"]) == 0
    assert loaded[-1] == ("toy_reach", {"num_points": 8})
    assert "stored 3/3 episodes" in capsys.readouterr().out
    assert demos.read_demos(path)["num_episodes"] == 3
    assert cli.main(argv + ["--seed", "1"]) == 2  # other settings: refused, not overwritten
    assert "--overwrite" in capsys.readouterr().err
    assert cli.main(argv + ["--seed", "1", "--overwrite"]) == 0
    assert cli.main(argv + ["--episodes", "40", "--seed", "1", "--max_attempts", "4"]) == 1


@pytest.mark.slow
def test_lift_ball_demos_are_deterministic(tmp_path):
    """Real env: the stored layout, and the same seed gives the same bits."""
    from envs_mjx import registry

    env = registry.load("lift_ball", num_points=64)
    kwargs = {"batch": 2, "settle_steps": 3, "max_attempts": 4}
    first = generate(env, tmp_path / "a.zarr", num_episodes=2, seed=0, **kwargs)
    generate(env, tmp_path / "b.zarr", num_episodes=2, seed=0, **kwargs)
    assert first["num_episodes"] >= 1, "the lift_ball expert failed every attempt"
    assert_same_arrays(all_arrays(tmp_path / "a.zarr"), all_arrays(tmp_path / "b.zarr"))
    demo = demos.read_demos(str(tmp_path / "a.zarr"))
    frames = demo["num_frames"]
    assert demo["data"]["points"].shape == (frames, 64, 3)
    assert demo["data"]["colors"].dtype == np.uint8
    assert demo["data"]["segment"].dtype == np.int16
    assert demo["data"]["segment"].max() < scene.OBJECT_SEGMENT_OFFSET + env.n_objects
    assert demo["data"]["joint_pos"].shape == demo["data"]["joint_vel"].shape == (frames, 18)
    assert demo["data"]["object_pose"].shape == (frames, env.n_objects, 7)
    assert demo["attrs"]["task"] == "lift_ball" and demo["attrs"]["env_config"]["num_points"] == 64
