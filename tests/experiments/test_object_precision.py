"""experiments.object_precision: how precisely the policy's points place the tracked object."""

import json

import numpy as np
import pytest

from experiments import object_precision as op
from ppi_jax import data, labels


def test_midpoints_of_a_box_in_its_own_frame():
    corners = np.array([[-0.1, -0.2, 0.0], [0.3, 0.4, 0.1], [0.0, 0.0, 0.05]])
    np.testing.assert_allclose(op.midpoints(corners), [0.1, 0.1])
    # a point turned with its frame lands where it was: world_to_object undoes the pose
    yaw = 0.7
    pose = np.array([0.5, -0.2, 0.8, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    local = np.array([[0.1, 0.0, 0.0]])
    world = pose[:3] + np.array([[0.1 * np.cos(yaw), 0.1 * np.sin(yaw), 0.0]])
    np.testing.assert_allclose(labels.world_to_object(world, pose), local, atol=1e-12)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("stores") / "syn.zarr")
    data.write_synthetic_store(path, num_episodes=6, episode_len=8, num_points=96, seed=2)
    return data.read_store(path), path


def test_more_points_place_the_object_better_and_all_of_them_exactly(store):
    s, _ = store
    out = op.object_precision(s, None, [8, 48, 0], draws=8)
    rows = out["budgets"]
    assert rows["0"]["error_mm"] == {"x": 0.0, "y": 0.0}  # every point: the reference itself
    for axis in ("x", "y"):
        assert rows["8"]["error_mm"][axis] > rows["48"]["error_mm"][axis] > 0
    share = rows["0"]["object_points"] / 96
    assert abs(rows["48"]["object_points"] / 48 - share) < 0.1  # a random share of the points
    poses = s["data"]["object_pose"][np.concatenate([[0], s["episode_ends"][:-1]]), 0]
    assert out["spread_mm"]["x"] == pytest.approx(1000 * poses[:, 0].std(), rel=1e-6)


def test_the_cli_prints_writes_and_refuses_bad_input(store, tmp_path, capsys):
    _, path = store
    out = tmp_path / "p.json"
    no_crop = ["--set", "data.crop_lo=[]", "--set", "data.crop_hi=[]"]
    argv = ["--task", "lift_ball", "--store", path, "--points", "16", "0", "--json", str(out)]
    assert op.main(argv + no_crop) == 0
    assert "| 16 |" in capsys.readouterr().out
    assert json.loads(out.read_text())["budgets"]["0"]["error_mm"]["x"] == 0.0
    assert op.main(["--store", path, "--draws", "0"]) == 2
    assert "--draws must be >= 1" in capsys.readouterr().err
    assert op.main(["--store", str(tmp_path / "none.zarr")]) == 2
    assert "none.zarr" in capsys.readouterr().err
