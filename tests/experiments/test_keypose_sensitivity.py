"""experiments.keypose_sensitivity: which input a run's keyposes follow."""

import json

import numpy as np
import pytest

from experiments import keypose_sensitivity as ks


def _obs():
    rng = np.random.default_rng(0)
    return {"points": rng.normal(size=(3, 10, 3)), "features": rng.normal(size=(3, 10, 3)),
            "proprio": rng.normal(size=(3, 2, 8)), "query_points": rng.normal(size=(3, 4, 3)),
            "lang": np.zeros((3, 2))}  # fmt: skip


def test_a_shift_moves_only_the_inputs_it_names():
    obs, shift = _obs(), np.array([0.02, 0.0, 0.0])
    moved = ks.shifted(obs, "proprio", shift)
    np.testing.assert_allclose(moved["proprio"][..., 0] - obs["proprio"][..., 0], 0.02)
    np.testing.assert_array_equal(moved["proprio"][..., 1:], obs["proprio"][..., 1:])
    assert moved["points"] is obs["points"] and moved["query_points"] is obs["query_points"]
    cloud = ks.shifted(obs, "cloud", shift)
    np.testing.assert_allclose(cloud["points"] - obs["points"], np.broadcast_to(shift, (3, 10, 3)))
    np.testing.assert_allclose(cloud["query_points"][..., 0] - obs["query_points"][..., 0], 0.02)
    assert cloud["proprio"] is obs["proprio"] and cloud["features"] is obs["features"]
    both = ks.shifted(obs, "both", shift)
    np.testing.assert_allclose(both["proprio"][..., 0], moved["proprio"][..., 0])
    np.testing.assert_allclose(both["points"], cloud["points"])
    mask = np.zeros((3, 10), bool)
    mask[:, :4] = True  # the tracked object's points
    obj = ks.shifted(obs, "object", shift, mask)
    np.testing.assert_allclose(obj["points"][:, :4] - obs["points"][:, :4], np.broadcast_to(
        shift, (3, 4, 3)))  # fmt: skip
    np.testing.assert_array_equal(obj["points"][:, 4:], obs["points"][:, 4:])
    np.testing.assert_allclose(obj["query_points"], cloud["query_points"])
    assert obj["proprio"] is obs["proprio"]
    with pytest.raises(ValueError, match="mask"):
        ks.shifted(obs, "object", shift)
    assert np.all(obs["proprio"] == _obs()["proprio"])  # the input is left as it was


def test_sensitivity_is_the_keyposes_move_per_unit_shift():
    base = np.zeros((2, 2, 3, 8))
    moved = base.copy()
    moved[:, 0, :, 1] = 0.02  # the left hand's keyposes follow a 2 cm shift along y
    moved[:, 1, :, 1] = 0.005  # the right hand's a quarter of it
    s = ks.sensitivities(base, moved, 0.02, axis=1)
    np.testing.assert_allclose(s[:, 0], 1.0)
    np.testing.assert_allclose(s[:, 1], 0.25)
    np.testing.assert_allclose(ks.sensitivities(base, moved, 0.02, axis=0), 0.0)


def test_summary_splits_frames_by_the_hands_gripper_state():
    sens = {(name, axis): np.zeros((4, 2, 3)) for name in ks.INPUTS for axis in ks.AXES}
    sens[("cloud", "x")][:, 0, 0] = [1.0, 0.9, 0.1, 0.0]  # left, next keypose
    sens[("cloud", "x")][:, 0, -1] = [0.8, 0.8, 0.2, 0.2]  # left, farthest keypose
    is_open = np.array([[True, True], [True, True], [False, True], [False, True]])
    out = ks.summarise(sens, is_open)
    left = out["left"]
    assert left["open"]["frames"] == 2 and left["closed"]["frames"] == 2
    assert left["open"]["cloud"]["x"] == {"next": pytest.approx(0.95), "farthest": 0.8}
    assert left["closed"]["cloud"]["x"] == {"next": pytest.approx(0.05), "farthest": 0.2}
    assert out["right"]["closed"]["frames"] == 0 and out["right"]["closed"]["cloud"]["x"] is None
    table = ks.format_table({"shift_mm": 20.0, "frames": 4, "split": "val", "arms": out,
                             "object_points": 12.0})  # fmt: skip
    assert "| left | open | 2 | 0.00 / 0.00 | 0.00 / 0.00 | 0.95 / 0.80 |" in table
    assert "a median 12 of the policy's points" in table
    assert "| right | closed | 0 | n/a |" in table


def test_the_cli_measures_a_run(tiny_run, tmp_path, capsys):
    workdir, _ = tiny_run
    out = tmp_path / "sens.json"
    assert ks.main(["--workdir", workdir, "--frames", "6", "--batch_size", "4", "--split",
                    "train", "--json", str(out)]) == 0  # fmt: skip
    result = json.loads(out.read_text())
    assert result["frames"] == 6 and result["split"] == "train" and result["object_points"] >= 0
    for arm in ("left", "right"):
        phases = result["arms"][arm]
        assert phases["open"]["frames"] + phases["closed"]["frames"] == 6
        for phase in phases.values():
            for name in ks.INPUTS:
                for value in phase[name].values():
                    assert value is None or np.isfinite(value["next"])
    assert "| left | open |" in capsys.readouterr().out
    assert ks.main(["--workdir", str(tmp_path)]) == 2
    assert "not a training run" in capsys.readouterr().err
