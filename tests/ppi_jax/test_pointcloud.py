"""Tests for ppi_jax.pointcloud against brute-force numpy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import pointcloud as pc

# ---------------------------------------------------------------------------
# Brute-force numpy references (written from the definitions, not the code).


def sq_dist_np(points: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(N,) float32 squared distances of points (N, 3) to one centre (3,)."""
    return ((points - center) ** 2).sum(-1, dtype=np.float32)


def fps_ref(xyz: np.ndarray, num: int, start: int, valid: np.ndarray) -> list[int]:
    """FPS on one cloud: min distance to the chosen set recomputed from scratch."""
    chosen = [start]
    for _ in range(1, num):
        dmin = np.min(np.stack([sq_dist_np(xyz, xyz[c]) for c in chosen]), axis=0)
        candidate = valid.copy()
        candidate[chosen] = False
        if candidate.any():
            chosen.append(int(np.argmax(np.where(candidate, dmin, -1.0))))
        elif valid.any():
            chosen.append(int(np.argmax(valid)))  # exhausted: lowest valid index
        else:
            chosen.append(0)
    return chosen


def ball_query_ref(xyz, centers, radius, nsample, center_idx=None, valid=None):
    """(M, nsample) for one cloud, straight from the PointNet++ definition."""
    valid = np.ones(len(xyz), bool) if valid is None else valid
    r2 = np.float32(radius) ** 2
    out = np.zeros((len(centers), nsample), np.int64)
    for m, c in enumerate(centers):
        d2 = sq_dist_np(xyz, c)
        inside = [n for n in range(len(xyz)) if d2[n] < r2 and valid[n]]
        if center_idx is None:
            if not inside:
                nearest = int(np.argmin(np.where(valid, d2, np.inf)))
                out[m] = nearest
                continue
            row = inside[:nsample]
            out[m] = row + [row[0]] * (nsample - len(row))
        else:
            ci = int(center_idx[m])
            row = [ci] + [n for n in inside if n != ci][: nsample - 1]
            out[m] = row + [ci] * (nsample - len(row))
    return out


def random_cloud(seed: int, batch: int, n: int, scale: float = 1.0) -> np.ndarray:
    return (np.random.default_rng(seed).uniform(-1, 1, size=(batch, n, 3)) * scale).astype(
        np.float32
    )


# ---------------------------------------------------------------------------
# crop_mask, sample_valid, gather_points


def test_crop_mask_matches_numpy_and_is_inclusive():
    pts = random_cloud(0, 2, 50)
    lo, hi = np.array([-0.5, -0.2, -1.0]), np.array([0.5, 0.8, 0.3])
    expected = np.all((pts >= lo) & (pts <= hi), axis=-1)
    np.testing.assert_array_equal(pc.crop_mask(jnp.asarray(pts), lo, hi), expected)
    corners = jnp.asarray(np.stack([lo, hi, hi + 1e-3]).astype(np.float32))
    np.testing.assert_array_equal(pc.crop_mask(corners, lo, hi), [True, True, False])


def _sample_many(valid: np.ndarray, num: int, count: int) -> np.ndarray:
    keys = jax.random.split(jax.random.key(0), count)
    fn = jax.jit(jax.vmap(lambda k: pc.sample_valid(k, jnp.asarray(valid), num)))
    return np.asarray(fn(keys))


def test_sample_valid_enough_valid_gives_distinct_valid_indices():
    valid = np.zeros(40, bool)
    valid[np.random.default_rng(1).choice(40, 15, replace=False)] = True
    draws = _sample_many(valid, 10, 64)
    assert draws.dtype == np.int32 and draws.shape == (64, 10)
    assert valid[draws].all()
    assert all(len(set(row)) == 10 for row in draws)
    # Uniform over the valid ones: every valid index is drawn, with similar counts
    # (expected 64 * 10 / 15 ~ 43 each).
    counts = np.bincount(draws.ravel(), minlength=40)[valid]
    assert counts.min() > 15 and counts.max() < 80


def test_sample_valid_few_valid_repeats_and_covers_all():
    valid = np.zeros(20, bool)
    valid[[3, 7, 11]] = True
    draws = _sample_many(valid, 8, 16)
    assert valid[draws].all()
    assert all(set(row) == {3, 7, 11} for row in draws)


def test_sample_valid_none_valid_returns_zeros_and_num_above_n():
    np.testing.assert_array_equal(_sample_many(np.zeros(5, bool), 4, 2), 0)
    draws = _sample_many(np.ones(5, bool), 9, 4)  # num > N: all 5 appear, then repeats
    assert all(set(row) == set(range(5)) for row in draws)


def test_gather_points_matches_fancy_indexing():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(2, 10, 4)).astype(np.float32)
    idx = rng.integers(0, 10, size=(2, 3, 5))
    out = pc.gather_points(jnp.asarray(x), jnp.asarray(idx))
    assert out.shape == (2, 3, 5, 4)
    np.testing.assert_array_equal(out, np.stack([x[b][idx[b]] for b in range(2)]))


def _gather_grad(gather, x, idx, ct):
    return jax.grad(lambda x: jnp.sum(gather(x, idx).astype(jnp.float32) * ct))(x)


def test_gather_f32_grad_forward_is_gather_and_gradient_is_the_float32_scatter():
    rng = np.random.default_rng(3)
    x16 = jnp.asarray(rng.normal(size=(2, 30, 5)), jnp.bfloat16)
    idx = jnp.asarray(rng.integers(0, 30, size=(2, 8, 6)))
    ct = jnp.asarray(rng.normal(size=(2, 8, 6, 5)), jnp.float32)
    np.testing.assert_array_equal(pc.gather_points_f32_grad(x16, idx), pc.gather_points(x16, idx))
    got = _gather_grad(pc.gather_points_f32_grad, x16, idx, ct)
    assert got.dtype == jnp.bfloat16 and got.shape == x16.shape
    # The cotangent reaching the gather is rounded to the gather's dtype, then summed in f32.
    g = np.asarray(ct.astype(jnp.bfloat16), np.float32)
    expected = np.zeros((2, 30, 5), np.float32)
    for b in range(2):
        np.add.at(expected[b], np.asarray(idx[b]).reshape(-1), g[b].reshape(-1, 5))
    np.testing.assert_allclose(np.asarray(got, np.float32), expected, rtol=2**-8, atol=1e-6)
    # float32 inputs: the same gradient as JAX's own gather.
    x32 = x16.astype(jnp.float32)
    np.testing.assert_allclose(
        _gather_grad(pc.gather_points_f32_grad, x32, idx, ct),
        _gather_grad(pc.gather_points, x32, idx, ct),
        rtol=1e-6, atol=1e-6,
    )  # fmt: skip


def test_gather_f32_grad_keeps_many_small_contributions():
    # 4096 neighbourhoods share one point, each adding 1e-3: a bfloat16 running sum stalls
    # once the increment falls below half an ulp; the float32 accumulator does not.
    x = jnp.zeros((1, 2, 1), jnp.bfloat16)
    idx = jnp.zeros((1, 4096), jnp.int32)
    ct = jnp.full((1, 4096, 1), 1e-3, jnp.float32)
    got = float(_gather_grad(pc.gather_points_f32_grad, x, idx, ct)[0, 0, 0])
    exact = 4096 * float(jnp.asarray(1e-3, jnp.bfloat16))
    assert abs(got - exact) <= exact * 2**-8  # (jax's own bfloat16 gather gives 0.5 on CPU)


# ---------------------------------------------------------------------------
# farthest_point_sample


def test_fps_matches_bruteforce_from_index_zero():
    xyz = random_cloud(3, 3, 48)
    out = np.asarray(pc.farthest_point_sample(jnp.asarray(xyz), 20))
    assert out.dtype == np.int32 and out.shape == (3, 20)
    for b in range(3):
        assert out[b].tolist() == fps_ref(xyz[b], 20, 0, np.ones(48, bool))


def test_fps_ties_go_to_lowest_index():
    # Integer grid: distances are exact, so ties are real and frequent.
    grid = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    xyz = grid[np.random.default_rng(4).permutation(len(grid))].astype(np.float32)[None]
    out = np.asarray(pc.farthest_point_sample(jnp.asarray(xyz), 27))
    assert out[0].tolist() == fps_ref(xyz[0], 27, 0, np.ones(27, bool))
    assert sorted(out[0].tolist()) == list(range(27))


def test_fps_random_start_is_valid_random_and_then_farthest():
    xyz = random_cloud(5, 2, 32)
    valid = np.ones((2, 32), bool)
    valid[1, :20] = False
    fps = jax.jit(lambda k: pc.farthest_point_sample(jnp.asarray(xyz), 8, key=k, valid=valid))
    starts = set()
    for seed in range(6):
        out = np.asarray(fps(jax.random.key(seed)))
        for b in range(2):
            assert valid[b, out[b, 0]]
            assert out[b].tolist() == fps_ref(xyz[b], 8, int(out[b, 0]), valid[b])
        starts.add(tuple(out[:, 0]))
    assert len(starts) > 1


def test_fps_respects_valid_and_duplicates_only_when_exhausted():
    xyz = random_cloud(6, 2, 24)
    xyz[0, 5:9] = xyz[0, 4]  # duplicate coordinates must still give distinct indices
    valid = np.ones((2, 24), bool)
    valid[0, [0, 1, 2]] = False  # index 0 invalid: the deterministic start moves to 3
    valid[1, 6:] = False  # only 6 valid points but 10 samples
    out = np.asarray(pc.farthest_point_sample(jnp.asarray(xyz), 10, valid=jnp.asarray(valid)))
    assert valid[0, out[0]].all() and len(set(out[0])) == 10
    assert out[0, 0] == 3
    assert valid[1, out[1]].all() and set(out[1]) == set(range(6))
    for b in range(2):
        assert out[b].tolist() == fps_ref(xyz[b], 10, int(out[b, 0]), valid[b])
    none_valid = pc.farthest_point_sample(jnp.asarray(xyz), 4, valid=jnp.zeros((2, 24), bool))
    assert np.all((np.asarray(none_valid) >= 0) & (np.asarray(none_valid) < 24))


def test_fps_pallas_kernel_matches_reference_and_xla():
    # The GPU kernel (ppi_jax.fps_pallas) through the Pallas interpreter on CPU: same
    # indices as the brute-force reference and the XLA loop, with and without a valid
    # mask, sizes that are not powers of two (padding), ties on a grid, and exhaustion.
    xyz = random_cloud(11, 2, 37)
    valid = np.ones((2, 37), bool)
    valid[0, :4] = False
    valid[1, 9:] = False  # 9 valid points, 12 samples
    grid = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    grid = grid[np.random.default_rng(2).permutation(27)].astype(np.float32)[None]
    cases = [(xyz, None, 12), (xyz, valid, 12), (grid, None, 27)]
    for cloud, mask, m in cases:
        kw = {} if mask is None else {"valid": jnp.asarray(mask)}
        got = np.asarray(
            pc.farthest_point_sample(jnp.asarray(cloud), m, implementation="pallas", **kw)
        )
        np.testing.assert_array_equal(got, pc.farthest_point_sample(jnp.asarray(cloud), m, **kw))
        for b in range(cloud.shape[0]):
            ok = np.ones(cloud.shape[1], bool) if mask is None else mask[b]
            assert got[b].tolist() == fps_ref(cloud[b], m, int(got[b, 0]), ok)
        # Both ways the kernel writes its indices give the same ones.
        from ppi_jax.fps_pallas import farthest_point_sample_pallas

        ok = jnp.ones(cloud.shape[:2], bool) if mask is None else jnp.asarray(mask)
        start = jnp.asarray(got[:, 0])
        for store in ("select", "scalar"):
            fps = farthest_point_sample_pallas(
                jnp.asarray(cloud), m, start, ok, interpret=True, store=store
            )
            np.testing.assert_array_equal(np.asarray(fps), got, err_msg=store)
    assert set(got[0].tolist()) == set(range(27))
    with pytest.raises(ValueError, match="store must be"):
        farthest_point_sample_pallas(jnp.asarray(xyz), 4, start, ok, interpret=True, store="x")
    with pytest.raises(ValueError, match="implementation must be"):
        pc.farthest_point_sample(jnp.asarray(xyz), 4, implementation="cuda")


def test_fps_vmap_over_extra_axis():
    xyz = jnp.asarray(random_cloud(7, 4, 16).reshape(2, 2, 16, 3))
    out = jax.jit(jax.vmap(lambda x: pc.farthest_point_sample(x, 5)))(xyz)
    np.testing.assert_array_equal(out[1], pc.farthest_point_sample(xyz[1], 5))


# ---------------------------------------------------------------------------
# ball_query, group_points, knn


@pytest.mark.parametrize(
    "n,k,density", [(40, 5, 0.3), (64, 31, 0.5), (97, 120, 0.9), (200, 7, 0.02), (33, 33, 1.0)]
)
def test_first_true_indices_matches_numpy(n, k, density):
    # Rows of many densities (incl. empty and full), N not a multiple of 32, k > N.
    rng = np.random.default_rng(n + k)
    mask = rng.uniform(size=(3, 11, n)) < rng.uniform(0, 2 * density, size=(3, 11, 1))
    mask[0, 0] = False
    mask[0, 1] = True
    idx, count = jax.jit(pc.first_true_indices, static_argnums=1)(jnp.asarray(mask), k)
    idx, count = np.asarray(idx), np.asarray(count)
    assert idx.shape == (3, 11, k) and idx.dtype == np.int32
    for row in np.ndindex(3, 11):
        where = np.flatnonzero(mask[row])
        assert count[row] == len(where)
        expected = np.zeros(k, np.int32)
        expected[: min(k, len(where))] = where[:k]
        np.testing.assert_array_equal(idx[row], expected)


def _ball_case():
    xyz = random_cloud(8, 2, 40)
    centers = np.concatenate([xyz[:, :6], random_cloud(9, 2, 3, scale=3.0)], axis=1)
    return xyz, centers


@pytest.mark.parametrize("nsample", [1, 5, 50])  # 50 > N exercises the top_k clamp
def test_ball_query_matches_reference_without_center_idx(nsample):
    xyz, centers = _ball_case()  # far centres (scale 3) have empty balls -> nearest
    out = np.asarray(pc.ball_query(jnp.asarray(xyz), jnp.asarray(centers), 0.6, nsample))
    assert out.dtype == np.int32 and out.shape == (2, 9, nsample)
    for b in range(2):
        np.testing.assert_array_equal(out[b], ball_query_ref(xyz[b], centers[b], 0.6, nsample))


@pytest.mark.parametrize("nsample", [1, 4, 50])
def test_ball_query_matches_reference_with_center_idx(nsample):
    xyz = random_cloud(10, 2, 40)
    cidx = np.stack([np.array([7, 0, 39, 12, 20]), np.array([1, 2, 3, 38, 25])])
    centers = np.stack([xyz[b][cidx[b]] for b in range(2)])
    out = np.asarray(
        pc.ball_query(
            jnp.asarray(xyz), jnp.asarray(centers), 0.7, nsample, center_idx=jnp.asarray(cidx)
        )
    )
    np.testing.assert_array_equal(out[:, :, 0], cidx)
    for b in range(2):
        ref = ball_query_ref(xyz[b], centers[b], 0.7, nsample, center_idx=cidx[b])
        np.testing.assert_array_equal(out[b], ref)


def test_ball_query_valid_and_chunking():
    xyz, centers = _ball_case()
    valid = np.random.default_rng(11).uniform(size=(2, 40)) < 0.6
    full = pc.ball_query(jnp.asarray(xyz), jnp.asarray(centers), 0.6, 6, valid=jnp.asarray(valid))
    for b in range(2):
        ref = ball_query_ref(xyz[b], centers[b], 0.6, 6, valid=valid[b])
        np.testing.assert_array_equal(full[b], ref)
    # 9 centres in blocks of 4 (padded to 12 internally): identical result.
    chunked = pc.ball_query(
        jnp.asarray(xyz), jnp.asarray(centers), 0.6, 6, valid=jnp.asarray(valid), chunk_size=4
    )
    np.testing.assert_array_equal(chunked, full)
    cidx = jnp.tile(jnp.arange(9)[None], (2, 1))
    a = pc.ball_query(jnp.asarray(xyz), jnp.asarray(xyz[:, :9]), 0.6, 6, center_idx=cidx)
    b = pc.ball_query(
        jnp.asarray(xyz), jnp.asarray(xyz[:, :9]), 0.6, 6, center_idx=cidx, chunk_size=2
    )
    np.testing.assert_array_equal(a, b)


def test_ball_query_jit_and_vmap():
    xyz, centers = _ball_case()
    xyz4, centers4 = jnp.asarray(xyz)[None], jnp.asarray(centers)[None]
    fn = jax.jit(jax.vmap(lambda x, c: pc.ball_query(x, c, 0.6, 5)))
    np.testing.assert_array_equal(
        fn(xyz4, centers4)[0], pc.ball_query(jnp.asarray(xyz), jnp.asarray(centers), 0.6, 5)
    )


def test_group_points_relative_scaled_and_features():
    rng = np.random.default_rng(12)
    xyz = random_cloud(12, 2, 10)
    feats = rng.normal(size=(2, 10, 4)).astype(np.float32)
    centers = xyz[:, :3]
    idx = rng.integers(0, 10, size=(2, 3, 5))
    out = pc.group_points(
        jnp.asarray(xyz), jnp.asarray(feats), jnp.asarray(idx), jnp.asarray(centers), scale=0.5
    )
    assert out.shape == (2, 3, 5, 7)
    for b in range(2):
        rel = (xyz[b][idx[b]] - centers[b][:, None]) / 0.5
        np.testing.assert_allclose(out[b, ..., :3], rel, atol=1e-6)
        np.testing.assert_array_equal(out[b, ..., 3:], feats[b][idx[b]])
    only_xyz = pc.group_points(jnp.asarray(xyz), None, jnp.asarray(idx), jnp.asarray(centers))
    np.testing.assert_allclose(only_xyz, out[..., :3] * 0.5, atol=1e-6)


def test_knn_matches_argsort():
    xyz = random_cloud(13, 2, 30)
    centers = random_cloud(14, 2, 7)
    out = np.asarray(pc.knn(jnp.asarray(xyz), jnp.asarray(centers), 5))
    assert out.dtype == np.int32 and out.shape == (2, 7, 5)
    for b in range(2):
        for m in range(7):
            ref = np.argsort(sq_dist_np(xyz[b], centers[b, m]), kind="stable")[:5]
            np.testing.assert_array_equal(out[b, m], ref)
    valid = np.ones((2, 30), bool)
    valid[:, ::2] = False
    masked = np.asarray(pc.knn(jnp.asarray(xyz), jnp.asarray(centers), 5, valid=valid))
    assert valid[0][masked[0]].all() and valid[1][masked[1]].all()
    vm = jax.jit(jax.vmap(lambda x, c: pc.knn(x, c, 5)))(jnp.asarray(xyz)[None], centers[None])
    np.testing.assert_array_equal(vm[0], out)


@pytest.mark.parametrize(
    "call",
    [
        lambda: pc.farthest_point_sample(jnp.zeros((4, 3)), 2),
        lambda: pc.farthest_point_sample(jnp.zeros((1, 4, 3)), 2, valid=jnp.ones((1, 5), bool)),
        lambda: pc.ball_query(jnp.zeros((1, 4, 3)), jnp.zeros((2, 2, 3)), 0.1, 2),
        lambda: pc.ball_query(
            jnp.zeros((1, 4, 3)), jnp.zeros((1, 2, 3)), 0.1, 2, center_idx=jnp.zeros((1, 3), int)
        ),
        lambda: pc.knn(jnp.zeros((1, 4, 3)), jnp.zeros((1, 2, 3)), 5),
        lambda: pc.sample_valid(jax.random.key(0), jnp.ones((2, 3), bool), 2),
        lambda: pc.group_points(
            jnp.zeros((1, 4, 3)),
            jnp.zeros((1, 5, 2)),
            jnp.zeros((1, 2, 3), int),
            jnp.zeros((1, 2, 3)),
        ),
    ],
)
def test_bad_inputs_raise_value_error(call):
    with pytest.raises(ValueError, match="expected"):
        call()


def test_fps_unroll_does_not_change_the_indices():
    xyz = jax.random.normal(jax.random.PRNGKey(3), (2, 40, 3))
    valid = jnp.arange(40)[None, :] < jnp.array([[40], [25]])
    ref = pc.farthest_point_sample(xyz, 13, valid=valid, unroll=1)
    for unroll in (2, 5, 8, 64):
        out = pc.farthest_point_sample(xyz, 13, valid=valid, unroll=unroll)
        np.testing.assert_array_equal(out, ref)
