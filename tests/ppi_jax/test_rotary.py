"""Tests of the rotary 3D relative position encoding."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import rotary


def _numpy_rotary(x: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Independent reference: rotate every (even, odd) pair by its explicit angle.

    x: (L, dim), xyz: (L, 3) -> (L, dim), float64.
    """
    length, dim = x.shape
    part = dim // 3
    out = np.empty_like(x, dtype=np.float64)
    for i in range(length):
        for axis in range(3):
            for k in range(part // 2):
                freq = 10000.0 ** (-2.0 * k / part)
                angle = xyz[i, axis] * freq
                j = axis * part + 2 * k
                a, b = x[i, j], x[i, j + 1]
                out[i, j] = a * math.cos(angle) - b * math.sin(angle)
                out[i, j + 1] = b * math.cos(angle) + a * math.sin(angle)
    return out


def _rotated_head_logits(q, k, q_pos, k_pos, num_heads):
    """q: (L, D), k: (M, D) -> per-head logits (H, L, M) after rotary."""
    dim = q.shape[-1]
    qr = rotary.apply_rotary(jnp.asarray(q), *rotary.rotary_cos_sin(jnp.asarray(q_pos), dim))
    kr = rotary.apply_rotary(jnp.asarray(k), *rotary.rotary_cos_sin(jnp.asarray(k_pos), dim))
    qh = np.asarray(qr).reshape(q.shape[0], num_heads, -1)
    kh = np.asarray(kr).reshape(k.shape[0], num_heads, -1)
    return np.einsum("lhd,mhd->hlm", qh, kh)


@pytest.mark.parametrize("dim", [6, 12, 36])
def test_matches_explicit_pairwise_formula(dim):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, dim)).astype(np.float32)
    xyz = rng.uniform(-2, 2, size=(5, 3)).astype(np.float32)
    cos, sin = rotary.rotary_cos_sin(jnp.asarray(xyz), dim)
    got = rotary.apply_rotary(jnp.asarray(x), cos, sin)
    np.testing.assert_allclose(np.asarray(got), _numpy_rotary(x, xyz), atol=1e-5)


def test_cos_sin_layout_and_batch_axes():
    # Leading batch axes are carried through; angles of the y part use only y.
    xyz = jnp.array([[[0.0, 1.5, 0.0]]])  # (1, 1, 3)
    cos, sin = rotary.rotary_cos_sin(xyz, 12)
    assert cos.shape == sin.shape == (1, 1, 12)
    np.testing.assert_allclose(np.asarray(cos[0, 0, :4]), 1.0)
    np.testing.assert_allclose(np.asarray(cos[0, 0, 8:]), 1.0)
    expected_y = np.array([1.5, 1.5, 1.5 * 0.01, 1.5 * 0.01])  # part 4: f1 = 1e4 ** (-2/4)
    np.testing.assert_allclose(np.asarray(sin[0, 0, 4:8]), np.sin(expected_y), rtol=1e-6)


def test_rotate_half_pairs():
    x = jnp.arange(6.0)
    np.testing.assert_array_equal(np.asarray(rotary.rotate_half_pairs(x)), [-1, 0, -3, 2, -5, 4])


@pytest.mark.parametrize("dim,num_heads", [(288, 9), (12, 2)])
def test_logits_invariant_to_common_translation(dim, num_heads):
    rng = np.random.default_rng(1)
    q = rng.normal(size=(7, dim)).astype(np.float32)
    k = rng.normal(size=(6, dim)).astype(np.float32)
    q_pos = rng.uniform(-1, 1, size=(7, 3)).astype(np.float32)
    k_pos = rng.uniform(-1, 1, size=(6, 3)).astype(np.float32)
    shift = rng.normal(size=(3,)).astype(np.float32)
    base = _rotated_head_logits(q, k, q_pos, k_pos, num_heads)
    moved = _rotated_head_logits(q, k, q_pos + shift, k_pos + shift, num_heads)
    scale = np.abs(base).max()
    np.testing.assert_allclose(moved, base, atol=1e-4 * scale)


@pytest.mark.parametrize("dim,num_heads", [(288, 9), (12, 2)])
def test_logits_change_when_only_queries_move(dim, num_heads):
    rng = np.random.default_rng(2)
    q = rng.normal(size=(7, dim)).astype(np.float32)
    k = rng.normal(size=(6, dim)).astype(np.float32)
    q_pos = rng.uniform(-1, 1, size=(7, 3)).astype(np.float32)
    k_pos = rng.uniform(-1, 1, size=(6, 3)).astype(np.float32)
    shift = np.array([0.7, -0.4, 0.5], np.float32)
    base = _rotated_head_logits(q, k, q_pos, k_pos, num_heads)
    moved = _rotated_head_logits(q, k, q_pos + shift, k_pos, num_heads)
    assert np.abs(moved - base).max() > 0.05 * np.abs(base).max()


@pytest.mark.parametrize("dim", [0, 4, 8, 10, 14])
def test_dim_not_multiple_of_six_raises(dim):
    with pytest.raises(ValueError, match="multiple of 6"):
        rotary.rotary_cos_sin(jnp.zeros((2, 3)), dim)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., L, 3\)"):
        rotary.rotary_cos_sin(jnp.zeros((4, 2)), 12)
    cos, sin = rotary.rotary_cos_sin(jnp.zeros((4, 3)), 12)
    with pytest.raises(ValueError, match="feature dim"):
        rotary.apply_rotary(jnp.zeros((4, 18)), cos, sin)
    with pytest.raises(ValueError, match="even"):
        rotary.rotate_half_pairs(jnp.zeros((3,)))
