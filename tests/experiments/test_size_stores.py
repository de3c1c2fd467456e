"""Demonstrations of several object sizes: the stores ``demos.size_scales`` names and makes."""

from __future__ import annotations

import pytest

from experiments import train as train_main
from experiments.configs import ppi
from ppi_jax import data


def size_config(tmp_path, scales=(0.9, 1.0, 1.1), per_store=0):
    c = ppi.get_config("lift_ball,cpu")
    c.data.path = str(tmp_path / "lift_ball.zarr")
    c.demos.size_scales = scales
    c.data.episodes_per_store = per_store
    return c


def test_size_stores_sit_beside_the_store_and_join_the_config(tmp_path):
    c = size_config(tmp_path)
    assert train_main.size_stores(c) == [
        (str(tmp_path / "lift_ball.zarr"), 1.0),
        (str(tmp_path / "lift_ball_size0.9.zarr"), 0.9),
        (str(tmp_path / "lift_ball_size1.1.zarr"), 1.1),
    ]
    out = train_main.with_size_stores(c)
    assert out.data.extra_paths == (
        str(tmp_path / "lift_ball_size0.9.zarr"), str(tmp_path / "lift_ball_size1.1.zarr"),
    )  # fmt: skip
    assert train_main.with_size_stores(ppi.get_config("lift_ball,cpu")).data.extra_paths == ()
    c.data.extra_paths = ("elsewhere.zarr",)
    with pytest.raises(ValueError, match="size_scales makes the extra stores"):
        train_main.with_size_stores(c)


@pytest.mark.parametrize("scales", [(0.0,), (-1.0,), ("big",), (True,)])
def test_bad_size_scales_are_refused(tmp_path, scales):
    with pytest.raises(ValueError, match="demos.size_scales"):
        train_main.validate(size_config(tmp_path, scales=scales))


def test_each_store_is_made_with_its_object_size(tmp_path, monkeypatch):
    """The expert runs in an env whose ball radius is the store's scale times the task's."""
    from envs_mjx import demos, registry

    made = []

    def fake_generate(env, path, num_episodes, **kw):
        made.append((path, env.config.ball_radius, num_episodes, env.config.num_points))
        return {"complete": True, "num_episodes": num_episodes}

    monkeypatch.setattr(demos, "generate_demos", fake_generate)
    radius = registry.default_config("lift_ball").ball_radius
    c = size_config(tmp_path, per_store=22)
    train_main.ensure_demos(c, log=lambda _: None)
    assert [(p, round(r / radius, 6), n, k) for p, r, n, k in made] == [
        (str(tmp_path / "lift_ball.zarr"), 1.0, 64, 2048),  # the shared store keeps its size
        (str(tmp_path / "lift_ball_size0.9.zarr"), 0.9, 22, 2048),
        (str(tmp_path / "lift_ball_size1.1.zarr"), 1.1, 22, 2048),
    ]


def test_epoch_budget_counts_the_frames_the_trainer_reads(tmp_path):
    c = size_config(tmp_path, scales=(1.0, 0.9), per_store=3)
    for path, _ in train_main.size_stores(c):
        data.write_synthetic_store(path, num_episodes=5, episode_len=20, num_points=32)
    c.train_epochs, c.data.val_fraction, c.train.batch_size = 10, 0.2, 8
    c = train_main.with_size_stores(c)
    # 3 episodes of each store: 6 episodes, 5 of them in training, 100 frames.
    assert train_main.with_epoch_budget(c).train.num_steps == -(-10 * 100 // 8)
