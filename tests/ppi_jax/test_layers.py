"""Tests of the Linen blocks: AdaLN, feed-forward, relative attention, stacks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import layers

B, LQ, LK, D, H = 2, 5, 4, 12, 2  # head dim 6: even, and D divisible by 6 for rotary


# ---------------------------------------------------------------- numpy references


def _np_silu(x):
    return x / (1.0 + np.exp(-x))


def _np_layernorm(x, p, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _np_dense(x, p):
    return x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)


def _np_adaln(x, cond, p):
    mod = _np_dense(_np_silu(cond), p["modulation"])
    scale, shift = np.split(mod[:, None, :], 2, axis=-1)
    return x * (1 + scale) + shift


def _np_rotary(x, pos):
    """x: (B, L, dim), pos: (B, L, 3): rotate pair (2i, 2i+1) of each axis part."""
    dim = x.shape[-1]
    part = dim // 3
    freqs = 10000.0 ** (-2.0 * np.arange(part // 2) / part)
    out = x.copy()
    for axis in range(3):
        ang = pos[..., axis : axis + 1] * freqs  # (B, L, part/2)
        even = x[..., axis * part : (axis + 1) * part : 2]
        odd = x[..., axis * part + 1 : (axis + 1) * part : 2]
        out[..., axis * part : (axis + 1) * part : 2] = even * np.cos(ang) - odd * np.sin(ang)
        out[..., axis * part + 1 : (axis + 1) * part : 2] = odd * np.cos(ang) + even * np.sin(ang)
    return out


def _np_attention(p, query, context, qpos, kpos, cond, mask, num_heads, adaln_kv=False):
    """Explicit softmax(q k^T / sqrt(d)) v path of RelativeAttention, float64.

    Self-attention (context None) takes keys and values from the raw query tokens, or
    from the AdaLN-modulated ones with ``adaln_kv``.
    """
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), p)
    h = _np_adaln(query, cond, p["adaln"]) if cond is not None else query
    if context is None:
        context, kpos = (h if adaln_kv else query), qpos
    q, k, v = (
        _np_dense(h, p["q_proj"]),
        _np_dense(context, p["k_proj"]),
        _np_dense(context, p["v_proj"]),
    )
    if qpos is not None:
        q, k = _np_rotary(q, qpos), _np_rotary(k, kpos)
    split = lambda t: t.reshape(t.shape[0], t.shape[1], num_heads, -1).transpose(0, 2, 1, 3)
    qh, kh, vh = split(q), split(k), split(v)
    logits = qh @ kh.transpose(0, 1, 3, 2) / math.sqrt(qh.shape[-1])  # (B, H, Lq, Lk)
    if mask is not None:
        logits = np.where(mask[:, None, None, :], logits, -np.inf)
    weights = np.exp(logits - logits.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)
    out = (weights @ vh).transpose(0, 2, 1, 3).reshape(query.shape)
    return _np_layernorm(query + _np_dense(out, p["out_proj"]), p["norm"]), weights


# ---------------------------------------------------------------- helpers


def _inputs(seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    return dict(
        query=f(B, LQ, D),
        context=f(B, LK, D),
        query_pos=rng.uniform(-1, 1, (B, LQ, 3)).astype(np.float32),
        context_pos=rng.uniform(-1, 1, (B, LK, 3)).astype(np.float32),
        cond=f(B, 7),
    )


def _randomise(variables, seed=1, scale=0.5):
    """Replaces every parameter (zero-initialised AdaLN included) with numpy noise.

    ``variables`` may be real arrays or the ShapeDtypeStructs of ``jax.eval_shape``.
    """
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda a: jnp.asarray(scale * rng.normal(size=a.shape), a.dtype), variables)


def _abstract_init(module, *args, **kwargs):
    """Traces ``module.init`` without running it (shape errors raise while tracing)."""
    return jax.eval_shape(lambda: module.init(jax.random.key(0), *args, **kwargs))


def _random_variables(module, *args, seed=1, scale=0.5, **kwargs):
    """Random parameters of ``module`` without compiling its init."""
    return _randomise(_abstract_init(module, *args, **kwargs), seed, scale)


@pytest.fixture(scope="module")
def attention():
    """A RelativeAttention with randomised params (AdaLN included) and a jitted apply."""
    module = layers.RelativeAttention(D, H)
    x = _inputs()
    variables = _random_variables(
        module, x["query"], x["context"], x["query_pos"], x["context_pos"], x["cond"]
    )
    apply = jax.jit(module.apply)
    weights = jax.jit(lambda v, *a: module.apply(v, *a, method="attention_weights"))
    return variables, apply, weights


# ---------------------------------------------------------------- sinusoidal embedding


def test_sinusoidal_embedding_known_values_and_relative_dot():
    emb = layers.sinusoidal_embedding(jnp.array([0.0, 3.0, 7.0]), 8)
    assert emb.shape == (3, 8)
    np.testing.assert_allclose(np.asarray(emb[0]), [0, 0, 0, 0, 1, 1, 1, 1], atol=1e-7)
    freqs = 10000.0 ** (-np.arange(4) / 4)
    np.testing.assert_allclose(
        np.asarray(emb[1]), np.concatenate([np.sin(3 * freqs), np.cos(3 * freqs)]), atol=1e-6
    )
    # sin a sin b + cos a cos b = cos(a - b): the dot product depends on the difference only.
    shifted = layers.sinusoidal_embedding(jnp.array([10.0, 13.0, 17.0]), 8)
    np.testing.assert_allclose(float(emb[1] @ emb[2]), float(shifted[1] @ shifted[2]), atol=1e-5)
    assert layers.sinusoidal_embedding(jnp.zeros((2, 3), jnp.int32), 6).shape == (2, 3, 6)


def test_sinusoidal_embedding_shift_one_ends_at_the_slowest_period():
    # shift=1 (the authors'): f_k = 10000^(-k / (h - 1)), so the last frequency is 1e-4.
    x = jnp.array([2.0, 1000.0])
    emb = np.asarray(layers.sinusoidal_embedding(x, 8, shift=1))
    freqs = 10000.0 ** (-np.arange(4) / 3)
    expected = np.concatenate([np.sin(np.asarray(x)[:, None] * freqs),
                               np.cos(np.asarray(x)[:, None] * freqs)], -1)  # fmt: skip
    np.testing.assert_allclose(emb, expected, atol=2e-4)
    np.testing.assert_allclose(emb[1, 3], np.sin(0.1), atol=1e-6)
    with pytest.raises(ValueError, match="shift"):
        layers.sinusoidal_embedding(x, 8, shift=2)


@pytest.mark.parametrize("dim", [0, 1, 7])
def test_sinusoidal_embedding_bad_dim_raises(dim):
    with pytest.raises(ValueError, match="even"):
        layers.sinusoidal_embedding(jnp.zeros(3), dim)


# ---------------------------------------------------------------- AdaLN and feed-forward


def test_adaln_identity_at_init_and_not_after_perturbing():
    x = _inputs()
    module = layers.AdaLN(D)
    variables = jax.jit(module.init)(jax.random.key(0), x["query"], x["cond"])
    np.testing.assert_array_equal(
        np.asarray(module.apply(variables, x["query"], x["cond"])), x["query"]
    )
    perturbed = _randomise(variables)
    out = np.asarray(module.apply(perturbed, x["query"], x["cond"]))
    np.testing.assert_allclose(
        out, _np_adaln(x["query"], x["cond"], perturbed["params"]), atol=1e-5
    )
    assert np.abs(out - x["query"]).max() > 0.1


def test_adaln_bad_shapes_raise():
    module = layers.AdaLN(D)
    with pytest.raises(ValueError, match="width=12"):
        _abstract_init(module, jnp.zeros((B, LQ, 8)), jnp.zeros((B, 4)))
    with pytest.raises(ValueError, match="cond"):
        _abstract_init(module, jnp.zeros((B, LQ, D)), jnp.zeros((B + 1, 4)))


@pytest.mark.parametrize("residual", ["modulated", "raw"])
@pytest.mark.parametrize("with_cond", [True, False])
def test_feedforward_matches_numpy(with_cond, residual):
    x = _inputs()
    cond = x["cond"] if with_cond else None
    module = layers.FeedForward(D, hidden=20, residual=residual)
    variables = _random_variables(module, x["query"], cond)
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), variables["params"])
    assert ("adaln" in p) == with_cond
    h = _np_adaln(x["query"], cond, p["adaln"]) if with_cond else x["query"]
    ff = _np_dense(np.maximum(_np_dense(h, p["dense_in"]), 0), p["dense_out"])
    # "modulated" (the authors'): LN(a + FFN(a)), a = AdaLN(x); "raw": LN(x + FFN(a)).
    skip = h if residual == "modulated" else x["query"]
    expected = _np_layernorm(skip + ff, p["norm"])
    got = jax.jit(module.apply)(variables, x["query"], cond)
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-4)
    if with_cond:  # the two forms differ once AdaLN is not the identity
        other = _np_layernorm((x["query"] if residual == "modulated" else h) + ff, p["norm"])
        assert np.max(np.abs(other - expected)) > 1e-2


# ---------------------------------------------------------------- relative attention


@pytest.mark.parametrize("rotary", [True, False])
@pytest.mark.parametrize("masked", [True, False])
def test_cross_attention_matches_numpy(attention, rotary, masked):
    variables, apply, weights = attention
    x = _inputs(3)
    qpos = x["query_pos"] if rotary else None
    kpos = x["context_pos"] if rotary else None
    mask = np.array([[True, False, True, True], [False, True, True, False]]) if masked else None
    args = (x["query"], x["context"], qpos, kpos, x["cond"], mask)
    expected, expected_w = _np_attention(variables["params"], *args, num_heads=H)
    np.testing.assert_allclose(np.asarray(apply(variables, *args)), expected, atol=1e-4)
    w = np.asarray(weights(variables, *args))
    assert w.shape == (B, H, LQ, LK)
    np.testing.assert_allclose(w, expected_w, atol=1e-5)


@pytest.mark.parametrize("rotary", [True, False])
def test_cross_attention_with_projected_context_is_the_same(rotary):
    x = _inputs(6)
    module = layers.RelativeAttention(D, H)
    qpos = x["query_pos"] if rotary else None
    kpos = x["context_pos"] if rotary else None
    args = (x["query"], x["context"], qpos, kpos, x["cond"])
    variables = _random_variables(module, *args)
    direct = module.apply(variables, *args)
    kv = module.apply(variables, x["context"], kpos, method="project_context")
    assert kv[0].shape == kv[1].shape == (B, LK, H, D // H)
    cached = module.apply(variables, x["query"], None, qpos, None, x["cond"], context_kv=kv)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(direct), atol=1e-6)
    with pytest.raises(ValueError, match="context_kv replaces"):
        module.apply(variables, *args, context_kv=kv)
    with pytest.raises(ValueError, match="context_kv must be"):
        bad = (kv[0][:, :, :1], kv[1])  # one head of keys
        module.apply(variables, x["query"], None, qpos, None, x["cond"], context_kv=bad)


def test_self_attention_matches_numpy(attention):
    variables, apply, _ = attention
    x = _inputs(4)
    mask = np.array([[True] * 4 + [False], [False] + [True] * 4])
    args = (x["query"], None, x["query_pos"], None, x["cond"], mask)
    expected, _ = _np_attention(variables["params"], *args, num_heads=H)
    np.testing.assert_allclose(np.asarray(apply(variables, *args)), expected, atol=1e-4)
    # adaln_kv=True: keys and values from the modulated tokens too; a different layer.
    modulated = layers.RelativeAttention(D, H, adaln_kv=True).apply(variables, *args)
    expected_kv, _ = _np_attention(variables["params"], *args, num_heads=H, adaln_kv=True)
    np.testing.assert_allclose(np.asarray(modulated), expected_kv, atol=1e-4)
    assert np.max(np.abs(expected_kv - expected)) > 1e-2


def test_rotary_attention_invariant_to_common_translation(attention):
    variables, apply, _ = attention
    x = _inputs(5)
    shift = np.array([0.8, -1.3, 0.4], np.float32)
    base = apply(variables, x["query"], x["context"], x["query_pos"], x["context_pos"], x["cond"])
    moved = apply(
        variables,
        x["query"],
        x["context"],
        x["query_pos"] + shift,
        x["context_pos"] + shift,
        x["cond"],
    )
    np.testing.assert_allclose(np.asarray(moved), np.asarray(base), atol=2e-4)
    only_queries = apply(
        variables, x["query"], x["context"], x["query_pos"] + shift, x["context_pos"], x["cond"]
    )
    assert np.abs(np.asarray(only_queries) - np.asarray(base)).max() > 1e-2


def test_self_attention_permutation_equivariant(attention):
    variables, apply, _ = attention
    x = _inputs(6)
    perm = np.array([3, 0, 4, 1, 2])
    base = apply(variables, x["query"], None, x["query_pos"], None, x["cond"])
    permuted = apply(variables, x["query"][:, perm], None, x["query_pos"][:, perm], None, x["cond"])
    np.testing.assert_allclose(np.asarray(permuted), np.asarray(base)[:, perm], atol=1e-5)


def test_masked_context_token_has_no_influence(attention):
    variables, apply, _ = attention
    x = _inputs(7)
    mask = np.ones((B, LK), bool)
    mask[:, 2] = False
    args = dict(query_pos=x["query_pos"], cond=x["cond"], context_mask=mask)
    base = apply(variables, x["query"], x["context"], context_pos=x["context_pos"], **args)
    context, pos = x["context"].copy(), x["context_pos"].copy()
    context[:, 2] += 50.0
    pos[:, 2] -= 3.0
    moved = apply(variables, x["query"], context, context_pos=pos, **args)
    np.testing.assert_array_equal(np.asarray(moved), np.asarray(base))
    # Without the mask the same perturbation does change the output.
    unmasked = apply(variables, x["query"], context, x["query_pos"], pos, x["cond"])
    assert np.abs(np.asarray(unmasked) - np.asarray(base)).max() > 1e-2


def _jax_general_attention(p, query, context, cond, num_heads):
    """The attention formula (softmax over the keys) in jax, for gradients; no positions."""
    dense = lambda x, q: x @ q["kernel"] + q["bias"]
    mod = dense(jax.nn.silu(cond), p["adaln"]["modulation"])[:, None]
    scale, shift = jnp.split(mod, 2, axis=-1)
    h = query * (1 + scale) + shift
    split = lambda t: t.reshape(t.shape[0], t.shape[1], num_heads, -1)
    q, k = split(dense(h, p["q_proj"])), split(dense(context, p["k_proj"]))
    v = split(dense(context, p["v_proj"]))
    w = layers.softmax_weights(q, k, None)  # (B, H, Lq, Lk)
    out = jnp.einsum("bhqk,bkhd->bqhd", w, v).reshape(query.shape)
    x = query + dense(out, p["out_proj"])
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / jnp.sqrt(var + 1e-6) * p["norm"]["scale"] + p["norm"]["bias"]


def test_one_key_attention_is_the_attention_formula_with_its_gradients():
    # One key (the language token) takes a shortcut: every query receives v. Same values
    # as the explicit softmax formula, with and without a mask, and the same gradients.
    x = _inputs(8)
    context = x["context"][:, :1]
    module = layers.RelativeAttention(D, H)
    variables = _random_variables(module, x["query"], context, cond=x["cond"])
    out = module.apply(variables, x["query"], context, cond=x["cond"])
    expected, weights = _np_attention(
        variables["params"], x["query"], context, None, None, x["cond"], None, num_heads=H
    )
    np.testing.assert_array_equal(weights, 1.0)
    np.testing.assert_allclose(np.asarray(out), expected, atol=1e-4)
    for mask in (np.ones((B, 1), bool), np.zeros((B, 1), bool)):  # a masked row is uniform
        masked = module.apply(variables, x["query"], context, cond=x["cond"], context_mask=mask)
        np.testing.assert_array_equal(np.asarray(masked), np.asarray(out))
    # Queries and cond change nothing but the residual: the output moves with the query.
    moved = module.apply(variables, x["query"] * 2.0, context, cond=-x["cond"])
    assert np.abs(np.asarray(moved) - np.asarray(out)).max() > 1e-2

    def loss(fn):
        return lambda p: jnp.sum(jnp.sin(fn(p)))

    got = jax.grad(loss(lambda p: module.apply({"params": p}, x["query"], context, cond=x["cond"])))
    ref = jax.grad(loss(lambda p: _jax_general_attention(p, x["query"], context, x["cond"], H)))
    g_got, g_ref = got(variables["params"]), ref(variables["params"])
    for path, a in jax.tree_util.tree_leaves_with_path(g_ref):
        b = g_got
        for key in path:
            b = b[key.key]
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-5, err_msg=str(path))
    # The queries' parameters get no gradient in either form (a one-element softmax).
    assert float(jnp.abs(g_ref["q_proj"]["kernel"]).max()) < 1e-6
    assert float(jnp.abs(g_ref["out_proj"]["kernel"]).max()) > 1e-3


def test_one_key_attention_compiles_to_the_value_and_output_projections():
    # The shortcut leaves AdaLN, q and k projections and the attention itself out of the
    # compiled program: two dots (v_proj, out_proj), against five or more with four keys.
    x = _inputs(9)
    module = layers.RelativeAttention(D, H)
    variables = _random_variables(module, x["query"], x["context"], cond=x["cond"])
    apply = jax.jit(lambda c: module.apply(variables, x["query"], c, cond=x["cond"]))
    dots = lambda c: apply.lower(c).compile().as_text().count(" dot(")
    assert dots(x["context"][:, :1]) == 2
    assert dots(x["context"]) >= 5


def test_token_attention_equals_attention_to_one_token_with_any_query_weights():
    # One context token: every softmax weight is 1, so RelativeAttention's output does not
    # depend on its query/key projections, AdaLN or positions, and TokenAttention (value,
    # output, norm only) gives the same with the same three.
    x = _inputs(11)
    token = x["context"][:, :1]
    full = layers.RelativeAttention(D, H)
    variables = _random_variables(full, x["query"], token, None, None, x["cond"])
    p = variables["params"]
    small = {"params": {k: p[k] for k in ("v_proj", "out_proj", "norm")}}
    tok = layers.TokenAttention(D)
    got = tok.apply(small, x["query"], tok.apply(small, token, method="project_context"))
    expected = full.apply(variables, x["query"], token, cond=x["cond"])
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-5)
    other = _randomise(variables, seed=5)  # new q, k and AdaLN; same v, out, norm
    other["params"].update({k: p[k] for k in ("v_proj", "out_proj", "norm")})
    np.testing.assert_allclose(
        np.asarray(full.apply(other, x["query"], token, cond=x["cond"])), np.asarray(got),
        atol=1e-5,
    )  # fmt: skip
    with pytest.raises(ValueError, match="one context token"):
        tok.apply(small, x["context"][:, :2], method="project_context")


def test_attention_without_adaln_ignores_cond():
    x = _inputs()
    module = layers.RelativeAttention(D, H, use_adaln=False)
    variables = _random_variables(module, x["query"], x["context"], cond=x["cond"])
    assert "adaln" not in variables["params"]
    apply = jax.jit(lambda c: module.apply(variables, x["query"], x["context"], cond=c))
    a, b = apply(x["cond"]), apply(-x["cond"])
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize(
    "width,heads,match",
    [(12, 5, "divisible"), (12, 4, "even"), (12, 0, ">= 1"), (16, 2, "width=16")],
)
def test_bad_widths_raise(width, heads, match):
    with pytest.raises(ValueError, match=match):
        _abstract_init(layers.RelativeAttention(width, heads), jnp.zeros((B, LQ, D)))


@pytest.mark.parametrize(
    "query_shape,context_shape",
    [
        ((B, 0, D), (B, LK, D)),
        ((B, LQ, D), (B, 0, D)),
        ((0, LQ, D), (0, LK, D)),
        ((B, LQ, D), (B + 1, LK, D)),
    ],
)
def test_zero_length_or_mismatched_tokens_raise(query_shape, context_shape):
    with pytest.raises(ValueError):
        _abstract_init(
            layers.RelativeAttention(D, H), jnp.zeros(query_shape), jnp.zeros(context_shape)
        )


def test_bad_positions_and_mask_raise():
    x = _inputs()
    module = layers.RelativeAttention(D, H)
    init = lambda **kw: _abstract_init(module, x["query"], **kw)
    with pytest.raises(ValueError, match="together"):
        init(context=x["context"], query_pos=x["query_pos"])
    with pytest.raises(ValueError, match="context_pos must be None"):
        init(query_pos=x["query_pos"], context_pos=x["context_pos"])
    with pytest.raises(ValueError, match="query_pos must have shape"):
        init(context=x["context"], query_pos=x["context_pos"], context_pos=x["context_pos"])
    with pytest.raises(ValueError, match="context_mask must have shape"):
        init(context=x["context"], context_mask=np.ones((B, LQ), bool))


# ---------------------------------------------------------------- blocks and stacks


def test_attention_stack_equals_sequential_blocks():
    x = _inputs(8)
    stack = layers.AttentionStack(3, D, H, ffn_hidden=16)
    variables = _random_variables(stack, x["query"], x["query_pos"], x["cond"])
    stacked = variables["params"]["layers"]["block"]
    assert all(leaf.shape[0] == 3 for leaf in jax.tree.leaves(stacked))
    block = layers.AttentionBlock(D, H, ffn_hidden=16)
    remat = layers.AttentionStack(3, D, H, ffn_hidden=16, remat=True)
    unrolled = [layers.AttentionStack(3, D, H, ffn_hidden=16, unroll=u) for u in (0, 2)]

    @jax.jit
    def run(v):
        args = (x["query"], x["query_pos"], x["cond"])
        sequential = x["query"]
        for i in range(3):  # unrolled reference: layer i uses slice i of the stacked params
            layer = jax.tree.map(lambda a, i=i: a[i], v["params"]["layers"]["block"])
            sequential = block.apply({"params": layer}, sequential, x["query_pos"], x["cond"])
        others = [m.apply(v, *args) for m in [remat, *unrolled]]
        return stack.apply(v, *args), sequential, others

    got, expected, others = run(variables)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-5)
    for other in others:  # remat, fully unrolled, 2 layers per iteration (3 = 2 + 1)
        np.testing.assert_allclose(np.asarray(other), np.asarray(got), atol=1e-6)


def test_self_attention_num_queries_gives_the_first_rows(attention):
    variables, _, _ = attention
    apply = layers.RelativeAttention(D, H).apply  # num_queries is static: not jitted here
    x = _inputs(5)
    mask = np.array([[True] * 4 + [False], [False] + [True] * 4])
    args = (x["query"], None, x["query_pos"], None, x["cond"], mask)
    full = np.asarray(apply(variables, *args))
    for n in (1, 3, LQ):
        got = np.asarray(apply(variables, *args, n))
        assert got.shape == (B, n, D)
        np.testing.assert_allclose(got, full[:, :n], atol=1e-6)
    for bad in (0, LQ + 1):
        with pytest.raises(ValueError, match="num_queries"):
            apply(variables, *args, bad)
    with pytest.raises(ValueError, match="self-attention only"):
        apply(variables, x["query"], x["context"], None, None, x["cond"], None, 2)


@pytest.mark.parametrize("num_layers", [1, 3])
def test_prefix_output_stack_equals_first_rows_of_full_stack(num_layers):
    # The pose heads' stack computes its last layer for the first n tokens only; with the
    # same weights it must give the full stack's first n rows, and the same gradients.
    x = _inputs(10)
    n = 2
    args = (x["query"], x["query_pos"], x["cond"])
    prefix = layers.AttentionStack(num_layers, D, H, 16, prefix_outputs=True, unroll=0)
    prefix_remat = layers.AttentionStack(num_layers, D, H, 16, prefix_outputs=True, remat=True)
    full = layers.AttentionStack(num_layers, D, H, 16)
    variables = _random_variables(prefix, *args, None, n, scale=0.3)
    params = variables["params"]
    assert ("layers" in params) == (num_layers > 1)
    full_params = layers.full_stack_params(params)
    assert all(leaf.shape[0] == num_layers for leaf in jax.tree.leaves(full_params))

    def loss_prefix(p, m):
        return jnp.sum(jnp.sin(m.apply({"params": p}, *args, None, n)))

    def loss_full(p):
        return jnp.sum(jnp.sin(full.apply({"params": p}, *args)[:, :n]))

    @jax.jit
    def run(p):
        out = prefix.apply({"params": p}, *args, None, n)
        ref = full.apply({"params": layers.full_stack_params(p)}, *args)
        g_prefix = jax.grad(loss_prefix)(p, prefix_remat)
        g_full = jax.grad(lambda q: loss_full(layers.full_stack_params(q)))(p)
        return out, ref, g_prefix, g_full

    out, ref, g_prefix, g_full = run(params)
    assert out.shape == (B, n, D)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref[:, :n]), atol=1e-5)
    assert float(jnp.max(jnp.abs(ref[:, n:] - ref[:, :1]))) > 1e-2  # other rows differ
    for a, b in zip(jax.tree.leaves(g_prefix), jax.tree.leaves(g_full), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    with pytest.raises(ValueError, match="num_outputs"):
        prefix.apply(variables, *args)
    with pytest.raises(ValueError, match="num_outputs"):
        full.apply({"params": full_params}, *args, None, n)


def test_attention_block_cross_attention_and_bfloat16():
    x = _inputs(9)
    args = (x["query"], x["query_pos"], x["cond"], x["context"], x["context_pos"])
    block = layers.AttentionBlock(D, H, ffn_hidden=16)
    variables = _random_variables(block, *args, scale=0.3)
    attn = layers.RelativeAttention(D, H)
    ffn = layers.FeedForward(D, 16)
    bf16_block = layers.AttentionBlock(D, H, ffn_hidden=16, dtype=jnp.bfloat16)

    @jax.jit
    def run(v):
        p = v["params"]
        attended = attn.apply(
            {"params": p["attention"]},
            x["query"],
            x["context"],
            x["query_pos"],
            x["context_pos"],
            x["cond"],
        )
        manual = ffn.apply({"params": p["ffn"]}, attended, x["cond"])
        return block.apply(v, *args), manual, bf16_block.apply(v, *args)

    f32, manual, bf16 = run(variables)
    np.testing.assert_allclose(np.asarray(f32), np.asarray(manual), atol=1e-6)
    assert f32.dtype == jnp.float32 and bf16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(bf16, np.float32), np.asarray(f32), atol=0.1)


def test_attention_stack_bad_depth_raises():
    with pytest.raises(ValueError, match="num_layers"):
        _abstract_init(layers.AttentionStack(0, D, H, 16), jnp.zeros((B, LQ, D)), None, None)


def test_attention_kernel_keeps_cudnn_only_where_it_applies():
    bf = jnp.zeros((2, 64, 9, 32), jnp.bfloat16)
    assert layers.attention_kernel("cudnn", bf, bf) == "cudnn"
    assert layers.attention_kernel(None, bf, bf) is None
    assert layers.attention_kernel("xla", bf, bf) == "xla"
    one_key = jnp.zeros((2, 1, 9, 32), jnp.bfloat16)
    assert layers.attention_kernel("cudnn", bf, one_key) is None  # language cross-attention
    odd = jnp.zeros((2, 63, 9, 32), jnp.bfloat16)
    assert layers.attention_kernel("cudnn", odd, bf) is None
    head12 = jnp.zeros((2, 64, 4, 12), jnp.bfloat16)
    assert layers.attention_kernel("cudnn", head12, head12) is None
    f32 = jnp.zeros((2, 64, 9, 32), jnp.float32)
    assert layers.attention_kernel("cudnn", f32, f32) is None


@pytest.mark.parametrize("prefix", [False, True])
def test_rotary_scale_is_a_factor_on_every_rotated_position(attention, prefix):
    # rotary_scale=s must equal rotating by positions s times as far apart, in a cross- and
    # a self-attention layer and in every layer of a stack (the pose heads' prefix form
    # too), with the same parameters; and it must change the output.
    variables, _, _ = attention
    x, s = _inputs(3), 3.0
    cross = (x["query"], x["context"], x["query_pos"], x["context_pos"], x["cond"])
    scaled = (x["query"], x["context"], s * x["query_pos"], s * x["context_pos"], x["cond"])
    got = layers.RelativeAttention(D, H, rotary_scale=s).apply(variables, *cross)
    expected = layers.RelativeAttention(D, H).apply(variables, *scaled)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-5)
    plain = layers.RelativeAttention(D, H).apply(variables, *cross)
    assert np.abs(np.asarray(plain) - np.asarray(got)).max() > 1e-3
    kv = layers.RelativeAttention(D, H, rotary_scale=s).apply(
        variables, x["context"], x["context_pos"], method="project_context"
    )
    via_kv = layers.RelativeAttention(D, H, rotary_scale=s).apply(
        variables, x["query"], None, x["query_pos"], None, x["cond"], context_kv=kv
    )
    np.testing.assert_allclose(np.asarray(via_kv), np.asarray(got), atol=1e-5)
    kwargs = dict(prefix_outputs=prefix)
    stack = layers.AttentionStack(2, D, H, ffn_hidden=16, **kwargs)
    n = {"num_outputs": 2} if prefix else {}
    v = _random_variables(stack, x["query"], x["query_pos"], x["cond"], **n)
    fast = layers.AttentionStack(2, D, H, ffn_hidden=16, rotary_scale=s, **kwargs)
    got = fast.apply(v, x["query"], x["query_pos"], x["cond"], **n)
    expected = stack.apply(v, x["query"], s * x["query_pos"], x["cond"], **n)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-5)
