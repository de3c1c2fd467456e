"""Tests for ppi_jax.pointnet2: set abstraction and the two-level encoder."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import pointcloud as pc
from ppi_jax.pointnet2 import PointNet2Encoder, SetAbstraction, num_params, paper_levels

N, C = 64, 5
# nsample >= every ball's population, so no neighbour is dropped by index order
# and the tokens are exactly permutation invariant.
LEVELS = (
    dict(num_centroids=16, radius=0.5, nsample=64, mlp=(8, 16)),
    dict(num_centroids=8, radius=1.0, nsample=16, mlp=(16, 24)),
)


def make_inputs(seed: int, batch: int = 2):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, size=(batch, N, 3)).astype(np.float32)
    feats = rng.normal(size=(batch, N, C)).astype(np.float32)
    return jnp.asarray(xyz), jnp.asarray(feats)


@pytest.fixture(scope="module")
def encoder_and_params():
    model = PointNet2Encoder(levels=LEVELS)
    xyz, feats = make_inputs(0)
    params = jax.jit(model.init)(jax.random.key(0), xyz, feats)
    apply = jax.jit(model.apply)
    return model, params, apply


def test_output_shapes_and_param_count(encoder_and_params):
    _, params, apply = encoder_and_params
    xyz, feats = make_inputs(1)
    token_xyz, tokens = apply(params, xyz, feats)
    assert token_xyz.shape == (2, 8, 3) and tokens.shape == (2, 8, 24)
    assert np.all(np.isfinite(np.asarray(tokens)))
    assert sum(x.size for x in jax.tree.leaves(params)) == num_params(LEVELS, C)
    # Centroids are input points.
    for b in range(2):
        d = np.abs(np.asarray(token_xyz[b])[:, None] - np.asarray(xyz[b])[None]).sum(-1)
        assert np.all(d.min(axis=1) == 0.0)


def test_paper_levels_shapes():
    model = PointNet2Encoder(levels=paper_levels(), remat=True)
    xyz = jax.ShapeDtypeStruct((1, 6144, 3), jnp.float32)
    feats = jax.ShapeDtypeStruct((1, 6144, 384), jnp.float32)
    params = jax.eval_shape(model.init, jax.random.key(0), xyz, feats)
    token_xyz, tokens = jax.eval_shape(model.apply, params, xyz, feats)
    assert token_xyz.shape == (1, 1024, 3) and tokens.shape == (1, 1024, 288)
    count = sum(np.prod(x.shape) for x in jax.tree.leaves(params))
    assert count == num_params(paper_levels(), 384)


def _rows_sorted(xyz: np.ndarray, tokens: np.ndarray):
    order = np.lexsort(xyz.T[::-1])
    return xyz[order], tokens[order]


def test_permutation_fixing_index_zero_gives_same_tokens(encoder_and_params):
    _, params, apply = encoder_and_params
    xyz, feats = make_inputs(2)
    perm = np.concatenate([[0], 1 + np.random.default_rng(3).permutation(N - 1)])
    out_xyz, out_tok = apply(params, xyz, feats)
    perm_xyz, perm_tok = apply(params, xyz[:, perm], feats[:, perm])
    for b in range(2):
        ax, at = _rows_sorted(np.asarray(out_xyz[b]), np.asarray(out_tok[b]))
        bx, bt = _rows_sorted(np.asarray(perm_xyz[b]), np.asarray(perm_tok[b]))
        np.testing.assert_array_equal(ax, bx)
        np.testing.assert_allclose(at, bt, atol=1e-5)


def test_translation_invariance(encoder_and_params):
    _, params, apply = encoder_and_params
    xyz, feats = make_inputs(4)
    shift = jnp.array([0.3, -0.7, 0.45])
    out_xyz, out_tok = apply(params, xyz, feats)
    sh_xyz, sh_tok = apply(params, xyz + shift, feats)
    np.testing.assert_allclose(sh_xyz, out_xyz + shift, atol=1e-5)
    np.testing.assert_allclose(sh_tok, out_tok, atol=1e-4)


def test_vmap_matches_per_slice(encoder_and_params):
    model, params, apply = encoder_and_params
    xyz, feats = make_inputs(5, batch=4)
    xyz, feats = xyz.reshape(2, 2, N, 3), feats.reshape(2, 2, N, C)
    vm = jax.jit(jax.vmap(lambda x, f: model.apply(params, x, f)))(xyz, feats)
    single = apply(params, xyz[1], feats[1])
    np.testing.assert_allclose(vm[1][1], single[1], atol=1e-5)
    np.testing.assert_array_equal(vm[0][1], single[0])


def test_gradients_are_finite_and_nonzero(encoder_and_params):
    model, params, _ = encoder_and_params
    xyz, feats = make_inputs(6)

    def loss(p, f):
        return jnp.sum(model.apply(p, xyz, f)[1] ** 2)

    g_params, g_feats = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, feats)
    leaves = jax.tree.leaves(g_params) + [g_feats]
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert all(float(jnp.abs(x).sum()) > 0 for x in leaves)


def _sa_reference(params, sa: SetAbstraction, xyz, feats):
    """Naive SA: FPS -> ball query -> concat [rel/r ; f] -> Dense/LN/ReLU -> max."""
    cidx = pc.farthest_point_sample(xyz, sa.num_centroids)
    centers = pc.gather_points(xyz, cidx)
    nbr = pc.ball_query(xyz, centers, sa.radius, sa.nsample, center_idx=cidx)
    h = pc.group_points(xyz, feats, nbr, centers, scale=sa.radius)
    p = params["params"]["grouped_mlp"]
    for layer in range(len(sa.mlp)):
        h = h @ p[f"dense_{layer}"]["kernel"] + p[f"dense_{layer}"]["bias"]
        mean = h.mean(-1, keepdims=True)
        var = ((h - mean) ** 2).mean(-1, keepdims=True)
        h = (h - mean) / jnp.sqrt(var + 1e-6)
        h = jax.nn.relu(h * p[f"norm_{layer}"]["scale"] + p[f"norm_{layer}"]["bias"])
    return centers, h.max(axis=2)


# One set-abstraction config shared by the tests below (one init, one compile).
SA_KWARGS = dict(num_centroids=12, radius=0.6, nsample=8, mlp=(8, 16), num_groups=2)


@pytest.fixture(scope="module")
def sa_setup():
    sa = SetAbstraction(**SA_KWARGS)
    xyz, feats = make_inputs(7)
    params = jax.jit(sa.init)(jax.random.key(1), xyz, feats)
    return sa, params, jax.jit(sa.apply), xyz, feats


def test_set_abstraction_equals_naive_concat_dense(sa_setup):
    sa, params, apply, xyz, feats = sa_setup
    new_xyz, new_feats = apply(params, xyz, feats)
    ref_xyz, ref_feats = _sa_reference(params, sa, xyz, feats)
    np.testing.assert_array_equal(new_xyz, ref_xyz)
    np.testing.assert_allclose(new_feats, ref_feats, atol=1e-4)


def test_remat_and_query_chunking_do_not_change_results(sa_setup):
    plain, params, _, xyz, feats = sa_setup
    fancy = SetAbstraction(**SA_KWARGS, remat=True, query_chunk_size=5)
    fancy_params = jax.eval_shape(fancy.init, jax.random.key(2), xyz, feats)
    assert jax.tree.structure(params) == jax.tree.structure(fancy_params)

    def loss(model):
        return lambda p: jnp.sum(jnp.sin(model.apply(p, xyz, feats)[1]))

    v_plain, g_plain = jax.jit(jax.value_and_grad(loss(plain)))(params)
    v_fancy, g_fancy = jax.jit(jax.value_and_grad(loss(fancy)))(params)
    np.testing.assert_allclose(v_fancy, v_plain, rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5), g_fancy, g_plain)


@pytest.mark.parametrize("norm", ["layer", "group"])
def test_token_depends_only_on_its_neighbourhood(sa_setup, norm):
    # Per-point normalisation: editing one point's features changes exactly the
    # tokens whose neighbourhood contains that point (a cross-point GroupNorm,
    # e.g. Flax's default reduction axes, would change all of them).
    # num_groups=2 in SA_KWARGS: groups of >= 4 channels (a 1-channel group
    # normalises to 0). LayerNorm and GroupNorm have the same parameters.
    sa, params, apply, xyz, feats = sa_setup
    if norm == "group":
        apply = jax.jit(SetAbstraction(**{**SA_KWARGS, "norm": "group"}).apply)
    _, base = apply(params, xyz, feats)
    cidx = pc.farthest_point_sample(xyz, sa.num_centroids)
    centers = pc.gather_points(xyz, cidx)
    nbr = np.asarray(pc.ball_query(xyz, centers, sa.radius, sa.nsample, center_idx=cidx))
    j = int(nbr[0, 0, 1])  # a neighbour of centroid 0 (not the centroid itself)
    _, edited = apply(params, xyz, feats.at[0, j].add(5.0))
    changed = np.any(np.abs(np.asarray(edited - base)) > 1e-6, axis=-1)
    contains_j = np.any(nbr[0] == j, axis=-1)
    assert 0 < contains_j.sum() < sa.num_centroids  # the test distinguishes the two cases
    np.testing.assert_array_equal(changed[0], contains_j)
    assert not changed[1].any()  # other batch elements are untouched


def test_invalid_points_do_not_influence_output(sa_setup):
    _, params, apply, xyz, feats = sa_setup
    valid = jnp.asarray(np.random.default_rng(11).uniform(size=(2, N)) < 0.7)
    out_xyz, out_feats = apply(params, xyz, feats, valid)
    junk = ~valid[..., None]
    xyz2 = jnp.where(junk, xyz * 0.1, xyz)  # move invalid points into the balls
    feats2 = jnp.where(junk, 100.0, feats)
    out_xyz2, out_feats2 = apply(params, xyz2, feats2, valid)
    np.testing.assert_array_equal(out_xyz2, out_xyz)
    np.testing.assert_allclose(out_feats2, out_feats, atol=1e-5)
    for b in range(2):
        valid_xyz = np.asarray(xyz[b])[np.asarray(valid[b])]
        d = np.abs(np.asarray(out_xyz[b])[:, None] - valid_xyz[None]).sum(-1)
        assert np.all(d.min(axis=1) == 0.0)


def test_xyz_only_input_works():
    model = PointNet2Encoder(levels=LEVELS, norm="group", num_groups=4)
    xyz, _ = make_inputs(12, batch=1)
    params = jax.jit(model.init)(jax.random.key(5), xyz, None)
    token_xyz, tokens = jax.jit(model.apply)(params, xyz, None)
    assert tokens.shape == (1, 8, 24) and np.all(np.isfinite(np.asarray(tokens)))
    assert params["params"]["sa_0"]["grouped_mlp"]["dense_0"]["kernel"].shape == (3, 8)


@pytest.mark.parametrize(
    "module",
    [
        SetAbstraction(num_centroids=4, radius=0.5, nsample=4, mlp=(8,), norm="batch"),
        SetAbstraction(num_centroids=4, radius=0.5, nsample=4, mlp=(12,), norm="group"),
        SetAbstraction(num_centroids=4, radius=0.5, nsample=4, mlp=()),
        PointNet2Encoder(levels=(dict(num_centroids=4, radius=0.5, nsample=4),)),
    ],
)
def test_bad_configs_raise(module):
    xyz, feats = make_inputs(13, batch=1)
    with pytest.raises(ValueError, match="expected"):
        jax.eval_shape(module.init, jax.random.key(0), xyz, feats)


def test_bad_feature_shape_raises():
    sa = SetAbstraction(num_centroids=4, radius=0.5, nsample=4, mlp=(8,))
    xyz, feats = make_inputs(14, batch=1)
    with pytest.raises(ValueError, match="features: expected"):
        jax.jit(sa.init)(jax.random.key(0), xyz, feats[:, :10])
