"""One frame, two paths: the training batch and the closed-loop input agree.

For every registered task, reset frames (the demonstrations' episode keys, the ``cpu``
config's cloud size and crop box) go both ways:

- training: written by envs_mjx.demos' store writer, read back by ``ppi_jax.data``, with
  query points from its labels and inputs from ``make_batch`` (numpy generator);
- rollout: the env state itself through ``experiments.bridge.adapter`` (``init`` for the
  query points, ``act`` for the observation, both jitted, with the crop box ``evaluate``
  passes; jax keys).

Compared: the points kept by the crop (drawing as many points as the cloud has, every
kept point appears) against an independent closed-box test, the features of the same
point (bit for bit, and equal to the stored byte / 255), the instruction one-hot, the
hand poses, the query-point candidates (many draws cover them) against the tracked
object's points found from the env's geoms. Further tests: the draw rules (equal in
distribution: candidates, distinct counts with few and many candidates), the numpy and
jnp forms of the contract's functions (bit for bit) and the conventions envs_mjx and
ppi_jax each define (segment ids, store format).
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import demos, registry, scene
from experiments.bridge import adapter
from experiments.configs import ppi
from ppi_jax import data, labels, observation, presets
from ppi_jax import policy as policy_lib

SEED = 0
NUM_FRAMES = 3  # resets per task
# Query draws per frame: many times any object's visible points, so draws cover them.
MANY_QUERIES = 16384
# Tasks checked in the default run; the others (about 35 s each, mostly the reset's
# compile) run under `pytest -m slow`.
FAST_TASKS = ("handover_item_easy",)
TASKS = [t if t in FAST_TASKS else pytest.param(t, marks=pytest.mark.slow)
         for t in registry.ALL_TASKS]  # fmt: skip


def demo_reset_states(env, num: int):
    """The reset states of the first ``num`` demonstration attempts of seed ``SEED``."""
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(
        jax.random.key(SEED), jnp.arange(num, dtype=jnp.uint32)
    )
    reset_keys = jax.vmap(lambda k: jax.random.split(k, 3)[0])(keys)
    return jax.device_get(jax.jit(jax.vmap(env.reset))(reset_keys))


def write_still_episodes(path: str, env, states) -> None:
    """One 2-frame episode per state (its reset frame twice, hands held) via demos' writer."""

    def twice(tree):
        return {k: np.stack([np.asarray(v)] * 2, 1) for k, v in tree.items()}

    info = {k: v for k, v in states.info.items() if k not in ("key", "obs_key")}
    obs = twice(states.obs)
    # Joint velocities (not a policy input) are zero at reset; zarr writes no chunk of zeros
    # and the reader refuses a store lacking it.
    obs["joint_vel"] = np.ones_like(obs["joint_vel"])
    trajectory = {"obs": obs, "action": obs["proprio"], "info": twice(info)}
    num = obs["points"].shape[0]
    result = {"trajectory": trajectory, "steps_to_success": np.ones(num, np.int32)}
    root = demos._create_store(path, env, demos._generation_attrs(env, SEED, num, 1))
    lengths = np.full(num, 2)
    frames, meta = demos._select_episodes(result, lengths, np.arange(num), 0, 0)
    demos._append_batch(root, frames, meta)
    demos._commit(root, {"attempts": num, "dropped": 0, "num_episodes": num})


def rows(x: np.ndarray) -> set:
    """(M, 3) float32 -> the set of its rows as bytes."""
    return {r.tobytes() for r in np.ascontiguousarray(x, np.float32)}


def tracked_segment_ids(env) -> set:
    """Segment ids the env gives the geoms of the tracked object's body."""
    body = env.scene.object_body[env.tracked_object]
    geoms = np.flatnonzero(env.mj_model.geom_bodyid == body)
    return set(np.asarray(env.scene.geom_segment)[geoms].tolist())


def stub_policy(cfg, seen: dict):
    """A policy with config ``cfg`` whose ``sample`` hands its observation to ``seen``."""

    def sample(params, obs, key, sampler=None, steps=None):
        jax.debug.callback(lambda o: seen.update(jax.tree.map(np.asarray, o)), obs)
        k, nq = int(cfg.num_keyposes), int(cfg.num_query)
        return {
            "actions": jnp.zeros((1, 2, int(cfg.horizon), 8)),
            "keyposes": jnp.zeros((1, 2, k, 8)),
            "pointflow": jnp.zeros((1, k, nq, 3)),
            "inputs_finite": jnp.ones((1,), bool),
        }

    return types.SimpleNamespace(config=cfg, sample=sample)


def adapter_inputs(env, config, state, key):
    """What the rollout path gives the policy for ``state``: (query points, observation)."""
    cfg = config.model.copy_and_resolve_references()
    cfg.num_points = int(state.obs["points"].shape[0])
    cfg.num_query = MANY_QUERIES
    seen = {}
    crop = data.input_crop(config.data)
    rollout_policy = adapter.make_rollout_policy(
        stub_policy(cfg, seen), env.tracked_object, crop=crop
    )
    init_key, act_key = jax.random.split(key)
    carry = jax.jit(rollout_policy.init)(None, state, init_key)
    jax.block_until_ready(jax.jit(rollout_policy.act)(None, state, carry, act_key))
    jax.effects_barrier()
    return np.asarray(carry["query_points"]), {k: v[0] for k, v in seen.items()}


@pytest.mark.parametrize("task", TASKS)
def test_training_and_rollout_see_the_same_frame(task, tmp_path):
    config = ppi.get_config(f"{task},cpu")
    env = registry.load(task, num_points=int(config.demos.num_points))
    states = demo_reset_states(env, NUM_FRAMES)
    path = str(tmp_path / f"{task}.zarr")
    write_still_episodes(path, env, states)
    n = int(states.obs["points"].shape[1])
    model_cfg = config.model.copy_and_resolve_references()
    model_cfg.num_points, model_cfg.num_query = n, MANY_QUERIES
    ds = data.load_dataset(path, model_cfg, config.data, SEED)
    store = data.read_store(path)
    crop = data.input_crop(config.data)
    segment_ids = tracked_segment_ids(env)
    assert segment_ids == {observation.object_segment_id(env.tracked_object)}, (
        f"{task}: the tracked object's geoms have ids {segment_ids}"
    )
    problems, report = [], []
    for e in range(NUM_FRAMES):
        frame = 2 * e
        state = jax.tree.map(lambda x, e=e: x[e], states)
        points = np.asarray(state.obs["points"])
        segment = np.asarray(state.obs["segment"])
        np.testing.assert_array_equal(store["data"]["points"][frame], points)
        np.testing.assert_array_equal(store["data"]["segment"][frame], segment)
        batch = data.make_batch(ds, np.array([frame]), np.random.default_rng(e))
        batch = {k: v[0] for k, v in batch.items()}
        queries, obs = adapter_inputs(env, config, state, jax.random.PRNGKey(100 + e))
        where = f"{task} frame {e}"

        # Crop: the kept points, against an independent closed-box test.
        kept = np.ones(n, bool)
        if crop is not None:
            kept = np.all((points >= crop[0]) & (points <= crop[1]), -1)
        expected = rows(points[kept])
        for name, got in (("training", rows(batch["points"])), ("rollout", rows(obs["points"]))):
            if got != expected:
                problems.append(
                    f"{where}: {name} keeps {len(got & expected)} of the {len(expected)} points "
                    f"in the crop box and {len(got - expected)} outside it"
                )

        # Features of the same point: the stored byte / 255 (the training features of every
        # stored result), whichever path.
        # (A cloud with fewer valid pixels than points repeats some, colours included.)
        stored_feat = store["data"]["colors"][frame].astype(np.float32) / np.float32(255.0)
        feature_of = {}
        for r, f in zip(points, stored_feat, strict=True):
            seen = feature_of.setdefault(r.tobytes(), f)
            assert np.array_equal(seen, f), f"{where}: a repeated point with two colours"
        for name, got in (("training", batch), ("rollout", obs)):
            if not rows(got["points"]) <= set(feature_of):
                continue  # reported by the crop check
            expected_feat = np.stack([feature_of[r.tobytes()] for r in got["points"]])
            diff = np.abs(got["features"] - expected_feat)
            if diff.max() > 0:
                problems.append(
                    f"{where}: {name} features differ from the stored bytes / 255 by up to "
                    f"{diff.max():.3g} ({int((diff > 0).sum())} of {diff.size} values)"
                )

        # Instruction, hands.
        instruction = int(state.info["instruction"])
        assert int(store["meta"]["instruction"][e]) == instruction, where
        assert batch["lang"].argmax() == instruction and batch["lang"].sum() == 1, where
        if not np.array_equal(batch["lang"], obs["lang"]):
            problems.append(f"{where}: instruction one-hots differ")
        if not np.array_equal(batch["proprio"], obs["proprio"]):
            problems.append(f"{where}: hand poses differ")

        # Query points: both paths' candidates against the env's tracked-object points.
        on_object = np.isin(segment, list(segment_ids))
        object_points = points[on_object]
        assert on_object.any(), f"{where}: no point of the tracked object"
        got = rows(queries)
        if got != rows(object_points):
            problems.append(
                f"{where}: rollout queries come from {len(got)} points, "
                f"{len(got & rows(object_points))} of the object's {len(rows(object_points))}"
            )
        if not np.array_equal(obs["query_points"], queries):
            problems.append(f"{where}: the observation's query points are not init's")
        dist = np.linalg.norm(batch["query_points"][:, None] - object_points[None], axis=-1)
        offset = float(dist.min(1).max())
        drawn = len(rows(object_points[dist.argmin(1)]))
        if offset > 1e-6 or drawn != len(rows(object_points)):
            problems.append(
                f"{where}: training queries come from {drawn} of the object's "
                f"{len(rows(object_points))} distinct points, up to {offset:.3g} m off them"
            )
        report.append(
            f"frame {e}: {int(kept.sum())} of {n} points kept, {len(rows(object_points))} "
            f"distinct object points, training queries up to {offset:.2g} m off them"
        )
    print(f"\n{task}: " + "; ".join(report))
    assert not problems, "\n".join(problems)


def test_colour_features_agree_for_every_colour():
    """Env colours in [0, 1] -> store bytes -> training features == rollout features."""
    rng = np.random.default_rng(0)
    levels = np.arange(256, dtype=np.float32) / np.float32(255.0)
    halves = (np.arange(255, dtype=np.float32) + np.float32(0.5)) / np.float32(255.0)
    colors = np.concatenate(
        [levels, halves, rng.random(20000, dtype=np.float32), [-0.1, 1.2]]
    ).astype(np.float32)
    colors = np.stack([colors] * 3, -1)
    stored = demos._to_storage("colors", colors)
    np.testing.assert_array_equal(np.asarray(observation.quantize_colors(colors)), stored)
    train = observation.color_features(stored, xp=np)  # what make_batch computes
    # The training features of every stored result: the byte / 255 in numpy.
    np.testing.assert_array_equal(train, stored.astype(np.float32) / np.float32(255.0))
    rollout = np.asarray(jax.jit(adapter.quantise_colors)(jnp.asarray(colors)))
    diff = np.abs(train - rollout)
    assert diff.max() == 0.0, (
        f"features differ by up to {diff.max():.3g} ({int((diff > 0).sum())} of {diff.size}); "
        f"levels that differ: {sorted(set(stored[diff > 0].tolist()))[:10]}"
    )


def _distinct_counts(draws: np.ndarray, most: int) -> np.ndarray:
    """(R, k) indices -> (most + 1,) fraction of rows with 0..most distinct indices."""
    distinct = [len(set(r.tolist())) for r in draws]
    return np.bincount(distinct, minlength=most + 1) / len(draws)


def _assert_same_draw_statistics(train, rollout, candidates, k, what):
    """Two (R, k) index draws from the same candidates follow the same rule."""
    for name, draws in (("training", train), ("rollout", rollout)):
        assert set(np.unique(draws).tolist()) <= set(candidates), f"{what}: {name} support"
    if len(candidates) >= k:  # a k-subset: never a repeat
        for name, draws in (("training", train), ("rollout", rollout)):
            assert all(len(set(r.tolist())) == k for r in draws), f"{what}: {name} repeats"
    got = [_distinct_counts(d, k) for d in (train, rollout)]
    gap = 0.5 * float(np.abs(got[0] - got[1]).sum())  # total variation distance
    assert gap < 0.06, f"{what}: distinct-index counts {got[0]} (training), {got[1]} (rollout)"
    freq = [np.bincount(d.ravel(), minlength=max(candidates) + 1)[candidates] / d.size
            for d in (train, rollout)]  # fmt: skip
    np.testing.assert_allclose(freq[0], freq[1], atol=0.02, err_msg=f"{what}: frequencies")


@pytest.mark.parametrize("visible,nq", [(3, 4), (8, 4), (4, 4)])
def test_query_point_draw_rules_agree(visible, nq):
    """Fewer visible points than queries (3 for 4), more (8 for 4), as many: same rule."""
    reps = 2000
    points = np.zeros((20, 3), np.float32)
    points[:, 0] = np.arange(20)
    segment = np.zeros(20, np.int32)
    tracked = 4
    segment[5 : 5 + visible] = observation.object_segment_id(tracked)
    pose = np.array([0, 0, 0, 0, 0, 0, 1.0])
    rng = np.random.default_rng(0)
    train = np.stack([
        labels.object_points_in_object_frame(
            points, segment, pose, observation.object_segment_id(tracked), nq, rng
        )[:, 0]
        for _ in range(reps)
    ]).astype(int)  # fmt: skip
    cfg = presets.model_config("cpu")
    cfg.num_query = nq
    init = adapter.make_rollout_policy(stub_policy(cfg, {}), tracked).init
    state = types.SimpleNamespace(obs={"points": jnp.asarray(points), "segment": segment})
    keys = jax.random.split(jax.random.PRNGKey(0), reps)
    queries = jax.jit(jax.vmap(lambda k: init(None, state, k)["query_points"]))(keys)
    rollout = np.asarray(queries)[..., 0].astype(int)
    candidates = list(range(5, 5 + visible))
    _assert_same_draw_statistics(train, rollout, candidates, nq, f"{visible} visible, {nq} queries")


@pytest.mark.parametrize("num_valid,k", [(3, 5), (12, 5), (5, 5)])
def test_point_subsample_rules_agree(num_valid, k):
    """Few points in the crop box (3 for 5 slots), many (12 for 5), as many: same rule."""
    reps = 2000
    points = np.zeros((20, 3), np.float32)
    points[:, 0] = np.arange(20)
    crop = (np.array([2, -1, -1], np.float32), np.array([1 + num_valid, 1, 1], np.float32))
    valid = observation.crop_mask(np.tile(points, (reps, 1, 1)), crop, xp=np)
    train = data.subsample_indices(np.random.default_rng(0), valid, k)  # make_batch's draw
    obs = {"points": points, "colors": np.zeros_like(points), "proprio": np.zeros((2, 8))}
    state = types.SimpleNamespace(obs=obs, info={"instruction": jnp.int32(0)})
    queries = np.zeros((4, 3), np.float32)
    cfg = presets.model_config("cpu")
    cfg.num_points = k
    keys = jax.random.split(jax.random.PRNGKey(0), reps)
    drawn = jax.jit(jax.vmap(lambda key: adapter.observation(state, queries, cfg, key, crop)[
        "points"][0, :, 0]))(keys)  # fmt: skip
    rollout = np.asarray(drawn).astype(int)
    candidates = list(range(2, 2 + num_valid))
    _assert_same_draw_statistics(train, rollout, candidates, k, f"{num_valid} valid, {k} slots")
    # Every candidate drawn at least once when fewer than the slots.
    present = min(num_valid, k)
    for name, draws in (("training", train), ("rollout", rollout)):
        assert all(len(set(r.tolist())) == present for r in draws), name


def test_no_point_in_the_crop_box_gives_index_zero():
    """Both paths: index 0 in every slot when the crop box holds no point."""
    valid = np.zeros((3, 10), bool)
    train = data.subsample_indices(np.random.default_rng(0), valid, 4)
    rollout = np.asarray(observation.sample_points(jax.random.PRNGKey(0), valid[0], 4))
    np.testing.assert_array_equal(train, 0)
    np.testing.assert_array_equal(rollout, 0)


def test_numpy_and_jnp_forms_agree_bit_for_bit():
    """Host batches use the contract's functions with numpy; inference with jnp in jit."""
    rng = np.random.default_rng(1)
    b, n, k, lang_dim = 4, 300, 64, 6
    points = rng.uniform(-1, 1, (b, n, 3)).astype(np.float32)
    crop = (np.array([-0.5, -0.25, -0.9], np.float32), np.array([0.5, 0.7, 0.1], np.float32))
    points[:, :10] = crop[0]  # on the box's faces: inside (closed box)
    points[:, 10:20] = crop[1]
    points[:, 20:30] = np.nextafter(crop[1], np.float32(2))  # just outside
    colors = rng.random((b, n, 3), dtype=np.float32) * 1.2 - 0.1
    colors[0, :256, 0] = np.arange(256, dtype=np.float32) / np.float32(255.0)
    obs = {
        "points": points,
        "colors": demos._to_storage("colors", colors),
        "proprio": rng.normal(size=(b, 2, 8)).astype(np.float32),
        "instruction": np.array([0, 5, 6, -1], np.int32),  # the last two out of range
    }
    idx = rng.integers(0, n, (b, k))
    queries = rng.normal(size=(b, 5, 3)).astype(np.float32)
    cases = {
        "crop_mask": lambda xp: observation.crop_mask(points, crop, xp=xp),
        "crop_mask(None)": lambda xp: observation.crop_mask(points, None, xp=xp),
        "quantize_colors": lambda xp: observation.quantize_colors(colors, xp=xp),
        "color_features(float)": lambda xp: observation.color_features(colors, xp=xp),
        "color_features(uint8)": lambda xp: observation.color_features(obs["colors"], xp=xp),
        "instruction_one_hot": lambda xp: observation.instruction_one_hot(
            obs["instruction"], lang_dim, xp=xp),
        "query_candidates": lambda xp: observation.query_candidates(idx % 7, 2, xp=xp),
        "gather": lambda xp: observation.gather(points, idx, xp=xp),
        **{f"policy_inputs/{key}": (lambda xp, key=key: observation.policy_inputs(
            obs, idx, queries, lang_dim, xp=xp)[key]) for key in policy_lib.OBS_KEYS},
    }  # fmt: skip
    for name, fn in cases.items():
        host = fn(np)
        assert isinstance(host, np.ndarray), name
        jitted = np.asarray(jax.jit(lambda fn=fn: fn(jnp))())
        assert host.dtype == jitted.dtype and host.shape == jitted.shape, name
        np.testing.assert_array_equal(host, jitted, err_msg=name)
    kept = observation.crop_mask(points, crop, xp=np)
    assert kept[:, :20].all() and not kept[:, 20:30].any()
    one_hot = observation.instruction_one_hot(obs["instruction"], lang_dim, xp=np)
    np.testing.assert_array_equal(one_hot.sum(-1), [1, 1, 0, 0])


def test_envs_mjx_and_ppi_jax_share_the_store_conventions():
    """envs_mjx writes the stores ppi_jax reads; each defines the conventions once."""
    assert scene.OBJECT_SEGMENT_OFFSET == observation.OBJECT_SEGMENT_OFFSET
    assert scene.SEGMENT_BACKGROUND == observation.SEGMENT_BACKGROUND
    assert scene.SEGMENT_LEFT_ARM == observation.SEGMENT_LEFT_ARM
    assert scene.SEGMENT_RIGHT_ARM == observation.SEGMENT_RIGHT_ARM
    assert demos.FORMAT_NAME == data.FORMAT_NAME
    assert demos.FORMAT_VERSION == data.FORMAT_VERSION
