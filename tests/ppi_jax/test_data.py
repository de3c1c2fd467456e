"""ppi_jax.data on small synthetic stores: reading, labels, cache, split, normaliser, batches."""

from __future__ import annotations

import json
import os
import threading
import time

import ml_collections
import numpy as np
import pytest
import zarr

from ppi_jax import data, labels, normalize, observation, presets

T_EP = 16  # frames per synthetic episode
N_PTS = 48  # stored points per frame


def model_config(num_points=32, num_query=8, horizon=6):
    m = presets.model_config("tiny")
    m.num_points = num_points
    m.num_query = num_query
    m.horizon = horizon
    return m


def data_config(**overrides):
    d = dict(
        val_fraction=0.2, cooldown=10, pad_to=10, vel_threshold=0.1, arm_joints=7,
        normalizer="data", prefetch=2,
    )  # fmt: skip
    d.update(overrides)
    return ml_collections.ConfigDict(d)


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("stores") / "syn.zarr")
    data.write_synthetic_store(path, num_episodes=5, episode_len=T_EP, num_points=N_PTS, seed=3)
    return path


@pytest.fixture(scope="module")
def dataset(store_path):
    return data.load_dataset(store_path, model_config(), data_config(), seed=0, with_follow=True)


# ------------------------------------------------------------------------ reading
def test_reader_matches_envs_mjx_read_demos(store_path):
    from envs_mjx.demos import read_demos

    ours = data.read_store(store_path)
    ref = read_demos(store_path)
    np.testing.assert_array_equal(ours["episode_ends"], ref["meta"]["episode_ends"])
    for name in data.REQUIRED_DATA:
        np.testing.assert_array_equal(ours["data"][name], ref["data"][name], err_msg=name)
    assert [s for s in data.episode_slices(ours["episode_ends"])] == ref["episode_slices"]


def test_missing_store_names_the_path(tmp_path):
    path = str(tmp_path / "nope.zarr")
    with pytest.raises(FileNotFoundError, match="nope.zarr"):
        data.read_store(path)


def test_directory_that_is_not_a_store(tmp_path):
    path = tmp_path / "plain"
    path.mkdir()
    (path / "x.txt").write_text("hello")
    with pytest.raises(ValueError, match="plain"):
        data.read_store(str(path))


def _copy_store(src, dst, **attrs):
    data.write_synthetic_store(dst, num_episodes=2, episode_len=T_EP, num_points=N_PTS)
    if attrs:
        zarr.open_group(dst, mode="r+").update_attributes(attrs)
    return dst


def test_wrong_format_version(tmp_path, store_path):
    path = _copy_store(store_path, str(tmp_path / "v2.zarr"), format_version=2)
    with pytest.raises(ValueError, match=r"v2\.zarr.*format_version 2"):
        data.read_store(path)


def test_foreign_format(tmp_path, store_path):
    path = _copy_store(store_path, str(tmp_path / "other.zarr"), format="someone.else")
    with pytest.raises(ValueError, match="other.zarr.*not a"):
        data.read_store(path)


def test_empty_store(tmp_path, store_path):
    path = _copy_store(store_path, str(tmp_path / "empty.zarr"), num_episodes=0)
    with pytest.raises(ValueError, match="empty.zarr.*no episodes"):
        data.read_store(path)


def test_missing_array_is_corrupt(tmp_path):
    path = str(tmp_path / "partial.zarr")
    data.write_synthetic_store(path, num_episodes=2, episode_len=T_EP, num_points=N_PTS)
    root = zarr.open_group(path, mode="r+")
    del root["data/segment"]
    with pytest.raises(ValueError, match=r"partial.zarr.*missing arrays \['segment'\]"):
        data.read_store(path)


def test_short_array_is_corrupt(tmp_path):
    path = str(tmp_path / "short.zarr")
    data.write_synthetic_store(path, num_episodes=2, episode_len=T_EP, num_points=N_PTS)
    zarr.open_group(path, mode="r+")["data/action"].resize((T_EP, 2, 8))
    with pytest.raises(ValueError, match=r"short.zarr.*data/action has 16 frames"):
        data.read_store(path)


def test_garbled_chunk_is_corrupt(tmp_path):
    path = str(tmp_path / "garbled.zarr")
    data.write_synthetic_store(path, num_episodes=2, episode_len=T_EP, num_points=N_PTS)
    chunk_dir = os.path.join(path, "data", "points")
    chunks = [os.path.join(chunk_dir, f) for f in os.listdir(chunk_dir) if not f.startswith(".")]
    assert chunks
    with open(chunks[0], "wb") as f:
        f.write(b"not a compressed chunk")
    with pytest.raises(ValueError, match="garbled.zarr.*corrupt"):
        data.read_store(path)


def test_more_model_points_than_stored(store_path):
    with pytest.raises(ValueError, match=r"48 points but model.num_points=64"):
        data.load_dataset(store_path, model_config(num_points=64), data_config(), 0)


def test_invisible_object_names_the_episode(tmp_path):
    path = str(tmp_path / "hidden.zarr")
    data.write_synthetic_store(path, num_episodes=2, episode_len=T_EP, num_points=N_PTS)
    seg = zarr.open_group(path, mode="r+")["data/segment"]
    values = seg[:]
    values[T_EP][values[T_EP] == 3] = 0  # episode 1, frame 0: no object point
    seg[:] = values
    with pytest.raises(ValueError, match="hidden.zarr: episode 1: no point of segment 3"):
        data.load_dataset(path, model_config(), data_config(), 0)


# ------------------------------------------------------------------ several stores
@pytest.fixture(scope="module")
def second_store(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("stores") / "other.zarr")
    data.write_synthetic_store(path, num_episodes=4, episode_len=T_EP + 4, num_points=N_PTS,
                               seed=11)  # fmt: skip
    return path


def _episode_arrays(ds, e):
    frames = np.flatnonzero(ds.episode == e)
    return {
        "points": ds.points[frames], "colors": ds.colors[frames], "actions": ds.actions[frames],
        "keyposes": ds.keyposes[frames], "pointflow": ds.pointflow[frames],
        "query_points": ds.query_points[e], "keyframes": ds.keyframes[e],
    }  # fmt: skip


def test_extra_stores_append_their_episodes_with_their_own_labels(
    store_path, second_store, dataset
):
    """Episode k of the joined dataset is episode k of its store, labels included."""
    other = data.load_dataset(second_store, model_config(), data_config(), 0)
    joined = data.load_dataset(
        store_path, model_config(), data_config(extra_paths=(second_store,)), 0
    )
    assert len(joined.keyframes) == 5 + 4 and len(joined.points) == 5 * T_EP + 4 * (T_EP + 4)
    for e, (source, k) in enumerate([(dataset, i) for i in range(5)] +
                                    [(other, i) for i in range(4)]):  # fmt: skip
        ours, theirs = _episode_arrays(joined, e), _episode_arrays(source, k)
        for name, value in theirs.items():
            np.testing.assert_array_equal(ours[name], value, err_msg=f"episode {e} {name}")
    # One split and one normaliser over all nine episodes.
    assert sorted([*joined.train_episodes, *joined.val_episodes]) == list(range(9))
    assert joined.identity["extra_stores"][0]["num_episodes"] == 4
    assert "extra_stores" not in dataset.identity


def test_episodes_per_store_keeps_the_first_episodes_of_each(store_path, second_store):
    full = data.load_dataset(store_path, model_config(), data_config(), 0)
    other = data.load_dataset(second_store, model_config(), data_config(), 0)
    cut = data.load_dataset(
        store_path, model_config(),
        data_config(extra_paths=[second_store], episodes_per_store=2), 0,
    )  # fmt: skip
    assert len(cut.keyframes) == 4 and len(cut.points) == 2 * T_EP + 2 * (T_EP + 4)
    for e, (source, k) in enumerate([(full, 0), (full, 1), (other, 0), (other, 1)]):
        for name, value in _episode_arrays(source, k).items():
            np.testing.assert_array_equal(_episode_arrays(cut, e)[name], value, err_msg=name)
    assert cut.identity["num_episodes"] == 2


def test_stores_of_other_clouds_or_tasks_are_refused(tmp_path, store_path):
    small = str(tmp_path / "small.zarr")
    data.write_synthetic_store(small, num_episodes=2, episode_len=T_EP, num_points=N_PTS - 8)
    with pytest.raises(ValueError, match=r"small.zarr: frames of 40 points.*same cloud size"):
        data.load_dataset(store_path, model_config(), data_config(extra_paths=[small]), 0)
    other_task = str(tmp_path / "task.zarr")
    data.write_synthetic_store(other_task, num_episodes=2, episode_len=T_EP, num_points=N_PTS)
    zarr.open_group(other_task, mode="r+").attrs["task"] = "push_box"
    with pytest.raises(ValueError, match=r"task.zarr: its task 'push_box' differs"):
        data.load_dataset(store_path, model_config(), data_config(extra_paths=[other_task]), 0)


# ------------------------------------------------------------------------- labels
def test_labels_match_labels_module_per_episode(store_path, dataset):
    store = data.read_store(store_path)
    d = store["data"]
    settings = data.label_settings(model_config(), data_config())
    for e, sl in enumerate(data.episode_slices(store["episode_ends"])):
        vel = d["joint_vel"][sl].reshape(T_EP, 2, -1)[:, :, :7]
        kf = labels.keyframe_indices(vel, d["action"][sl][:, :, 7], cooldown=10, pad_to=10)
        np.testing.assert_array_equal(dataset.keyframes[e], kf)
        chunks = labels.action_chunks(d["proprio"][sl], d["action"][sl], settings.horizon)
        np.testing.assert_allclose(dataset.actions[sl], chunks)


def test_action_chunks_stay_inside_their_episode(store_path, dataset):
    d = data.read_store(store_path)["data"]
    last = T_EP - 1  # last frame of episode 0
    # Index 0 is the current pose; later entries never reach into episode 1.
    np.testing.assert_allclose(dataset.actions[last, :, 0], d["proprio"][last])
    for j in range(1, dataset.actions.shape[2]):
        np.testing.assert_allclose(dataset.actions[last, :, j], d["action"][last])
    np.testing.assert_allclose(dataset.actions[3, :, 2], d["action"][4])


def test_pointflow_follows_the_rigid_object(store_path, dataset):
    """Query points lie on the ball at frame 0; pointflow keeps them at the same
    object-frame coordinates at every next keyframe (the object moves rigidly)."""
    d = data.read_store(store_path)["data"]
    pose = d["object_pose"][:, 0].astype(np.float64)
    for e, sl in enumerate(data.episode_slices(data.read_store(store_path)["episode_ends"])):
        q = dataset.query_points[e]
        dist = np.linalg.norm(q - pose[sl.start, :3], axis=-1)
        np.testing.assert_allclose(dist, 0.05, atol=1e-5)  # on the sphere of radius 0.05
        frame0 = d["points"][sl.start][d["segment"][sl.start] == observation.object_segment_id(0)]
        assert all(np.min(np.linalg.norm(frame0 - p, axis=-1)) < 1e-6 for p in q)
        local = labels.object_points_in_object_frame(
            d["points"][sl.start], d["segment"][sl.start], pose[sl.start], 3, 8,
            np.random.default_rng([3, e]),
        )  # fmt: skip
        nk = labels.next_keyframes(dataset.keyframes[e], T_EP, 4)
        for t in (0, 5, T_EP - 1):
            for k in range(4):
                frame = sl.start + nk[t, k]
                rot = labels._quat_to_matrix(pose[frame, 3:7])
                expected = local @ rot.T + pose[frame, :3]
                np.testing.assert_allclose(dataset.pointflow[sl.start + t, k], expected, atol=1e-5)
                np.testing.assert_allclose(
                    dataset.keyposes[sl.start + t, :, k], d["action"][frame], atol=1e-6
                )


# -------------------------------------------------------------------------- cache
def test_cache_is_reused_and_recomputed_when_stale(tmp_path, monkeypatch):
    path = str(tmp_path / "cache.zarr")
    data.write_synthetic_store(path, num_episodes=3, episode_len=T_EP, num_points=N_PTS)
    first = data.load_dataset(path, model_config(), data_config(), 0)
    settings = data.label_settings(model_config(), data_config())
    cache = data.cache_path(path, settings)
    assert os.path.exists(cache)
    with np.load(cache, allow_pickle=False) as z:  # plain arrays, no pickle
        assert "fingerprint" in z.files

    calls = []
    original = data.compute_labels

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(data, "compute_labels", counting)
    again = data.load_dataset(path, model_config(), data_config(), 0)
    assert calls == []  # served from the cache
    np.testing.assert_array_equal(first.pointflow, again.pointflow)

    # Another store in the same place (other seed): stale fingerprint -> recomputed.
    data.write_synthetic_store(path, num_episodes=3, episode_len=T_EP, num_points=N_PTS, seed=9)
    fresh = data.load_dataset(path, model_config(), data_config(), 0)
    assert calls == [1]
    assert not np.allclose(first.pointflow, fresh.pointflow)

    # Other label settings live in another file.
    other = data.label_settings(model_config(horizon=4), data_config())
    assert data.cache_path(path, other) != cache


def test_garbage_cache_is_recomputed(tmp_path):
    path = str(tmp_path / "g.zarr")
    data.write_synthetic_store(path, num_episodes=2, episode_len=T_EP, num_points=N_PTS)
    cache = data.cache_path(path, data.label_settings(model_config(), data_config()))
    with open(cache, "wb") as f:
        f.write(b"garbage")
    with pytest.warns(UserWarning, match="unreadable label cache"):
        ds = data.load_dataset(path, model_config(), data_config(), 0)
    assert ds.actions.shape == (2 * T_EP, 2, 6, 8)


def test_labels_are_deterministic(store_path):
    store = data.read_store(store_path)
    settings = data.label_settings(model_config(), data_config())
    a, b = data.compute_labels(store, settings), data.compute_labels(store, settings)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# --------------------------------------------------------------- split, normaliser
def test_split_is_seeded_disjoint_and_80_20():
    train, val = data.split_episodes(10, 0.2, seed=4)
    assert len(val) == 2 and len(train) == 8
    assert sorted(np.concatenate([train, val]).tolist()) == list(range(10))
    again = data.split_episodes(10, 0.2, seed=4)
    np.testing.assert_array_equal(train, again[0])
    others = {tuple(data.split_episodes(10, 0.2, seed=s)[1]) for s in range(6)}
    assert len(others) > 1
    assert len(data.split_episodes(2, 0.2, 0)[1]) == 1  # at least one held out
    assert len(data.split_episodes(5, 0.0, 0)[1]) == 0
    with pytest.raises(ValueError, match="val_fraction"):
        data.split_episodes(5, 1.0, 0)


def test_split_seed_fixes_the_split_across_training_seeds():
    from ppi_jax import train

    config = train.default_config()
    assert train.split_seed(config) == 0  # < 0: the run's seed
    config.seed = 3
    assert train.split_seed(config) == 3
    config.data.split_seed = 0
    assert train.split_seed(config) == 0
    # Run directories written before the key existed split by their seed.
    del config.data["split_seed"]
    assert train.split_seed(config) == 3


def test_frames_follow_the_episode_split(dataset):
    assert set(dataset.episode[dataset.train_frames]) == set(dataset.train_episodes.tolist())
    assert set(dataset.episode[dataset.val_frames]) == set(dataset.val_episodes.tolist())
    assert len(dataset.train_frames) + len(dataset.val_frames) == 5 * T_EP


def test_normalizer_equals_fit_on_all_training_positions(store_path, dataset):
    d = data.read_store(store_path)["data"]
    frames = dataset.train_frames
    positions = np.concatenate(
        [
            d["points"][frames].reshape(-1, 3),
            d["proprio"][frames][..., :3].reshape(-1, 3),
            d["action"][frames][..., :3].reshape(-1, 3),
            dataset.pointflow[frames].reshape(-1, 3),
        ]
    )
    ref = normalize.fit(positions, d["colors"][frames].astype(np.float32) / 255.0)
    for field in ("pos_center", "pos_scale", "feat_lo", "feat_hi"):
        np.testing.assert_allclose(
            getattr(dataset.normalizer, field), getattr(ref, field), rtol=1e-6, atol=1e-7
        )


def test_crop_normalizer_uses_the_env_crop_box(store_path):
    ds = data.load_dataset(store_path, model_config(), data_config(normalizer="crop"), 0)
    np.testing.assert_allclose(ds.normalizer.pos_center, [0.5, 0.0, 1.1], atol=1e-6)
    np.testing.assert_allclose(ds.normalizer.pos_scale, 0.6, atol=1e-6)


# ------------------------------------------------------------------------ batches
def test_batches_have_static_shapes_and_drop_the_partial_batch(dataset):
    b = 5
    per_epoch = len(dataset.train_frames) // b
    assert len(dataset.train_frames) % b  # there is a partial batch to drop
    seen = np.concatenate([data.train_frames_at(dataset, s, b, 0) for s in range(per_epoch)])
    assert len(set(seen.tolist())) == per_epoch * b  # no frame twice in an epoch
    assert set(seen.tolist()) <= set(dataset.train_frames.tolist())
    batch = data.train_batch(dataset, 0, b, 0)
    cfg = model_config()
    assert batch["points"].shape == (b, cfg.num_points, 3)
    assert batch["features"].shape == (b, cfg.num_points, 3)
    assert batch["actions"].shape == (b, 2, cfg.horizon, 8)
    assert batch["pointflow"].shape == (b, 4, cfg.num_query, 3)
    assert batch["lang"].shape == (b, cfg.lang_dim)


def test_batches_are_a_pure_function_of_seed_and_step(dataset):
    a = data.train_batch(dataset, 7, 4, seed=1)
    b = data.train_batch(dataset, 7, 4, seed=1)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    per_epoch = len(dataset.train_frames) // 4
    e0 = [data.train_frames_at(dataset, s, 4, 1) for s in range(per_epoch)]
    e1 = [data.train_frames_at(dataset, s + per_epoch, 4, 1) for s in range(per_epoch)]
    assert not all(np.array_equal(x, y) for x, y in zip(e0, e1, strict=True))  # reshuffled
    assert not np.array_equal(data.train_frames_at(dataset, 0, 4, 2), e0[0])


def test_batch_contents_match_the_frames(store_path, dataset):
    d = data.read_store(store_path)["data"]
    frames = data.train_frames_at(dataset, 3, 4, 0)
    batch = data.train_batch(dataset, 3, 4, 0)
    for i, f in enumerate(frames):
        stored = d["points"][f]
        # Every sampled point is one of the frame's points, and no point twice.
        dists = np.linalg.norm(batch["points"][i][:, None] - stored[None], axis=-1)
        nearest = dists.argmin(1)
        assert dists.min(1).max() < 1e-7 and len(set(nearest.tolist())) == len(nearest)
        np.testing.assert_allclose(batch["features"][i], d["colors"][f][nearest] / 255.0)
        np.testing.assert_array_equal(batch["proprio"][i], d["proprio"][f])
        np.testing.assert_array_equal(batch["actions"][i], dataset.actions[f])
        np.testing.assert_array_equal(
            batch["query_points"][i], dataset.query_points[dataset.episode[f]]
        )
        one_hot = np.zeros(model_config().lang_dim)
        one_hot[dataset.instruction[f]] = 1
        np.testing.assert_array_equal(batch["lang"][i], one_hot)
        # the training-only entries: each point's group from its segment id
        np.testing.assert_array_equal(
            batch["point_group"][i], np.minimum(d["segment"][f][nearest], 3)
        )
        np.testing.assert_array_equal(batch["object_mask"][i], batch["point_group"][i] == 3)
        for name in ("proprio", "actions", "keyposes"):
            np.testing.assert_array_equal(batch[f"follow_{name}"][i], dataset.follow[name][f])


def test_batches_carry_the_shift_inputs_only_when_loaded(store_path, dataset):
    """Without ``with_follow`` (the default run: no object shift) the batches carry no
    ``point_group`` or ``follow_*`` entries, and everything else is the same batch."""
    plain = data.load_dataset(store_path, model_config(), data_config(), seed=0)
    assert plain.point_group is None and plain.follow is None
    a, b = data.train_batch(plain, 3, 4, 0), data.train_batch(dataset, 3, 4, 0)
    shift_only = {"point_group", "follow_proprio", "follow_actions", "follow_keyposes"}
    assert set(b) - set(a) == shift_only and shift_only <= set(data.TRAINING_ONLY)
    for name, value in a.items():
        np.testing.assert_array_equal(value, b[name], err_msg=name)


def test_follow_weights_are_zero_at_each_start_and_per_episode(store_path, dataset):
    d = data.read_store(store_path)
    starts = np.concatenate([[0], d["episode_ends"][:-1]])
    assert np.all(dataset.follow["proprio"][starts] == 0)
    w = dataset.follow["proprio"]
    assert w.min() >= 0 and w.max() <= 1 and w.max() == 1  # the carrying hands follow fully
    assert dataset.follow["actions"].shape == dataset.actions.shape[:3]
    assert dataset.follow["keyposes"].shape == dataset.keyposes.shape[:3]
    # every episode's weights are its own: labels.follow_weights of that episode alone
    sl = data.episode_slices(d["episode_ends"])[2]
    own = data.follow_labels(
        {k: v[sl] for k, v in d["data"].items()},
        np.array([sl.stop - sl.start]),
        [dataset.keyframes[2]],
        data.label_settings(model_config(), data_config()),
    )
    for name, value in own.items():
        np.testing.assert_array_equal(value, dataset.follow[name][sl])


def test_val_batches_are_fixed(dataset):
    a = data.val_batches(dataset, 4, 10, seed=0)
    b = data.val_batches(dataset, 4, 10, seed=0)
    assert len(a) == len(dataset.val_frames) // 4
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x["points"], y["points"])
    assert len(data.val_batches(dataset, 4, 1, seed=0)) == 1


def test_too_few_training_frames_for_a_batch(dataset):
    with pytest.raises(ValueError, match="fewer than one batch"):
        data.train_frames_at(dataset, 0, 10_000, 0)


# ----------------------------------------------------------------------- prefetch
def test_prefetcher_yields_in_order_and_hides_producer_time():
    def make(i):
        time.sleep(0.01)
        return i * i

    items = data.Prefetcher(make, start=3, stop=13, size=4)
    out = []
    for x in items:
        time.sleep(0.03)  # a consumer slower than the producer never waits
        out.append(x)
    assert out == [i * i for i in range(3, 13)]
    assert items.wait_s < 0.1

    slow = data.Prefetcher(lambda i: time.sleep(0.05) or i, start=0, stop=4, size=1)
    assert list(slow) == [0, 1, 2, 3]
    assert slow.wait_s > 0.1  # a slow producer shows up as waiting


def test_prefetcher_applies_put_on_its_thread_and_forwards_errors():
    threads = set()

    def put(x):
        threads.add(threading.current_thread().name)
        return -x

    assert list(data.Prefetcher(lambda i: i, 0, 3, put=put)) == [0, -1, -2]
    assert threads == {"ppi-prefetch"}

    def failing(i):
        if i == 2:
            raise RuntimeError("broken sample 2")
        return i

    items = data.Prefetcher(failing, 0, 5)
    assert next(items) == 0 and next(items) == 1
    with pytest.raises(RuntimeError, match="broken sample 2"):
        next(items)


def test_prefetcher_close_stops_an_endless_producer():
    items = data.Prefetcher(lambda i: i, 0, None, size=2)
    assert next(items) == 0
    items.close()
    assert not items._thread.is_alive()


def test_synthetic_store_is_deterministic(tmp_path):
    a, b = str(tmp_path / "a.zarr"), str(tmp_path / "b.zarr")
    for p in (a, b):
        data.write_synthetic_store(p, num_episodes=2, episode_len=8, num_points=12, seed=5)
    ra, rb = data.read_store(a), data.read_store(b)
    for name in data.REQUIRED_DATA:
        np.testing.assert_array_equal(ra["data"][name], rb["data"][name])
    assert json.dumps(ra["attrs"], sort_keys=True) == json.dumps(rb["attrs"], sort_keys=True)


def test_subsample_indices_follow_the_sample_valid_rule():
    rng = np.random.default_rng(0)
    valid = np.zeros((4, 10), bool)
    valid[0] = True  # plenty
    valid[1, [1, 4, 7, 8, 9]] = True  # exactly k
    valid[2, [2, 6]] = True  # too few: both once, the rest repeats of them
    idx = data.subsample_indices(rng, valid, 5)
    assert idx.shape == (4, 5)
    assert len(set(idx[0].tolist())) == 5
    assert sorted(idx[1].tolist()) == [1, 4, 7, 8, 9]
    assert {2, 6} == set(idx[2].tolist())
    assert idx[3].tolist() == [0] * 5  # nothing valid
    # Uniform over the valid points: every one of 10 is drawn about equally often.
    counts = np.bincount(data.subsample_indices(rng, np.ones((4000, 10), bool), 3).ravel())
    assert counts.min() > 0.9 * 1200 and counts.max() < 1.1 * 1200


def test_input_crop_selects_the_points_of_a_sample(store_path):
    crop = dict(crop_lo=(0.1, -0.6, 0.76), crop_hi=(0.9, 0.6, 1.5))  # drops the table plane
    ds = data.load_dataset(store_path, model_config(num_points=16), data_config(**crop), 0)
    batch = data.train_batch(ds, 0, 4, 0)
    assert np.all(batch["points"][..., 2] >= 0.76)
    # The ball is all that is left above the table: every point is red.
    np.testing.assert_allclose(batch["features"], np.broadcast_to([220, 40, 30], (4, 16, 3)) / 255)
    with pytest.raises(ValueError, match="crop_lo"):
        data.input_crop(data_config(crop_lo=(0.0, 0.0), crop_hi=(1.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="lo < hi"):
        data.input_crop(data_config(crop_lo=(0.0, 0.0, 2.0), crop_hi=(1.0, 1.0, 1.0)))
    assert data.input_crop(data_config()) is None


def test_object_mask_marks_exactly_the_tracked_objects_points(dataset):
    # The synthetic store paints the ball (the tracked object) red and everything else grey,
    # so the mask must be the red points of every sample and nothing else.
    batch = data.train_batch(dataset, 0, 8, 0)
    red = np.all(np.abs(batch["features"] - np.array([220, 40, 30]) / 255) < 1e-6, axis=-1)
    assert batch["object_mask"].dtype == bool and batch["object_mask"].shape == red.shape
    np.testing.assert_array_equal(batch["object_mask"], red)
    assert 0 < red.sum() < red.size
