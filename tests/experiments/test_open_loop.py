"""experiments.open_loop: a run's interface errors on its own training and validation frames."""

import json

import numpy as np
import pytest

from experiments import open_loop


def test_errors_are_per_arm_at_the_next_and_over_all_keyframes():
    rng = np.random.default_rng(0)
    keyposes = rng.normal(size=(6, 2, 3, 8))
    keyposes[..., 3:7] = [0.0, 0.0, 0.0, 1.0]
    flow = rng.normal(size=(6, 3, 5, 3))
    proprio = keyposes[:, :, 0].copy()
    proprio[:4, 1, 2] -= 0.05  # the right hand's next keypose 5 cm above it in 4 frames
    labels = {"keyposes": keyposes, "pointflow": flow, "proprio": proprio}
    shifted = keyposes.copy()
    shifted[:, 0, 0, 0] += 0.010  # the left hand's next keypose 10 mm off along x
    shifted[:, 1, :, 1] += 0.004  # the right hand's keyposes all 4 mm off along y
    shifted[:4, 1, 0, 2] -= 0.003  # and its next keypose 3 mm low where it rises
    out = open_loop.split_errors({"keyposes": shifted, "pointflow": flow + [0, 0, 0.002]},
                                 labels)  # fmt: skip
    assert out["frames"] == 6 and out["pointflow_mm"] == pytest.approx(2.0)
    assert out["left"]["next_keypose_mm"] == pytest.approx(10.0)
    assert out["left"]["all_keyposes_mm"] == pytest.approx(0.0)  # median of 10, 0, 0
    assert out["right"]["next_keypose_mm"] == pytest.approx(5.0)  # 4 frames of (4, 3) mm
    assert out["right"]["all_keyposes_mm"] == pytest.approx(4.0)
    assert out["left"]["next_keypose_dz_mm"] == pytest.approx(0.0)
    assert out["left"]["rising_frames"] == 0 and out["left"]["rising_next_keypose_dz_mm"] is None
    assert out["right"]["rising_frames"] == 4
    assert out["right"]["rising_next_keypose_dz_mm"] == pytest.approx(-3.0)
    assert out["right"]["next_keypose_dz_mm"] == pytest.approx(-3.0)  # median of 4 x -3, 2 x 0
    assert out["left"]["next_keypose_deg"] == pytest.approx(0.0, abs=1e-3)


def test_a_variant_without_an_interface_scores_the_one_it_has():
    rng = np.random.default_rng(1)
    keyposes = rng.normal(size=(4, 2, 3, 8))
    keyposes[..., 3:7] = [0.0, 0.0, 0.0, 1.0]
    labels = {"keyposes": keyposes, "pointflow": rng.normal(size=(4, 3, 5, 3)),
              "proprio": keyposes[:, :, 0] - [0, 0, 0.1, 0, 0, 0, 0, 0]}  # fmt: skip
    shifted = keyposes.copy()
    shifted[:, :, 0, 2] += 0.005
    keyframe_only = open_loop.split_errors({"keyposes": shifted}, labels)  # no pointflow
    assert keyframe_only["pointflow_mm"] is None and keyframe_only["frames"] == 4
    assert keyframe_only["left"]["next_keypose_mm"] == pytest.approx(5.0)
    flow_only = open_loop.split_errors({"pointflow": labels["pointflow"]}, labels)
    assert flow_only["pointflow_mm"] == 0.0 and flow_only["left"] is None
    table = open_loop.format_table({"train": keyframe_only, "val": flow_only})
    assert "| train | 4 | n/a | left | 5 / 0 |" in table
    assert "| 5 / 5 (4 frames) |" in table  # all 4 next keyposes 10 cm above the hand
    assert "| val | 4 | 0 | right | n/a / n/a | n/a / n/a | n/a / n/a (0 frames) |" in table


def test_frames_are_distinct_sorted_and_seeded():
    pool = np.arange(100, 200)
    a = open_loop.pick_frames(pool, 10, seed=3)
    assert len(set(a.tolist())) == 10 and np.all(np.diff(a) > 0) and set(a) <= set(pool)
    assert np.array_equal(a, open_loop.pick_frames(pool, 10, seed=3))
    assert np.array_equal(open_loop.pick_frames(pool[:4], 10, seed=3), pool[:4])


def test_following_is_the_slope_of_prediction_on_label():
    rng = np.random.default_rng(2)
    label = rng.uniform(-0.05, 0.05, size=(40, 2, 3))
    label[:, :, 2] = 0.9  # heights that never vary
    predicted = label.copy()
    predicted[:, 0, 0] = 0.3 * label[:, 0, 0] + 0.2  # the left hand barely follows x
    predicted[:, 1, 1] = label[:, 1, 1] + rng.normal(0, 0.004, 40)  # right: y with noise
    out = open_loop.following(predicted, label)
    assert out["left"]["x"]["slope"] == pytest.approx(0.3)
    assert out["left"]["x"]["residual_mm"] == pytest.approx(0.0, abs=1e-6)
    assert out["left"]["x"]["label_spread_mm"] == pytest.approx(1e3 * label[:, 0, 0].std())
    assert out["left"]["y"]["slope"] == pytest.approx(1.0)
    assert out["right"]["y"]["slope"] == pytest.approx(1.0, abs=0.1)
    assert out["right"]["y"]["residual_mm"] == pytest.approx(4.0, rel=0.3)
    assert out["right"]["z"]["slope"] is None and out["right"]["z"]["label_spread_mm"] == 0.0
    table = open_loop.format_table({
        split: {"frames": 1, "pointflow_mm": None, "left": None, "right": None,
                "first_frames": {"frames": 40, "following": out}}
        for split in ("train", "val")})  # fmt: skip
    assert "| train | 40 | left | 0.30 (0 / " in table and "| n/a (0 / 0) |" in table
    with pytest.raises(ValueError, match="at least 2"):
        open_loop.following(predicted[:1], label[:1])
    with pytest.raises(ValueError, match="expected two"):
        open_loop.following(predicted[:, :, :2], label[:, :, :2])


def test_first_frames_are_the_episodes_starts_within_the_split():
    episode = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])
    assert open_loop.first_frames(episode, np.array([0, 1, 2, 5, 6, 7, 8])).tolist() == [0, 5]
    assert open_loop.first_frames(episode, np.arange(10)).tolist() == [0, 3, 5, 9]


def test_the_cli_scores_both_splits_of_the_runs_store(tiny_run, tmp_path, capsys):
    workdir, ds = tiny_run
    out = tmp_path / "open_loop.json"
    assert open_loop.main(["--workdir", workdir, "--frames", "6", "--batch_size", "4",
                           "--json", str(out)]) == 0  # fmt: skip
    result = json.loads(out.read_text())
    assert result["train"]["frames"] == 6
    assert result["val"]["frames"] == min(6, len(ds.val_frames))
    for split in ("train", "val"):
        assert result[split]["pointflow_mm"] > 0 and result[split]["left"]["next_keypose_mm"] > 0
    first = result["train"]["first_frames"]
    assert first["frames"] == len(ds.train_episodes)
    assert first["following"]["left"]["x"]["label_spread_mm"] > 0
    assert "| val |" in capsys.readouterr().out


def test_a_directory_without_a_run_is_an_error_line(tmp_path, capsys):
    assert open_loop.main(["--workdir", str(tmp_path)]) == 2
    assert "not a training run" in capsys.readouterr().err
