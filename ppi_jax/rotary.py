"""Rotary 3D relative position encoding (as in 3D Diffuser Actor).

The feature dimension ``dim`` (divisible by 6) is cut into three equal parts,
one per axis x, y, z. Inside a part of size ``p = dim / 3``, consecutive
feature pairs ``(2i, 2i + 1)`` are rotated by the angle ``coord * f_i`` with
frequencies ``f_i = exp(-ln(10000) * 2i / p)``, ``i = 0 .. p/2 - 1``.

Rotating queries by their own position and keys by theirs makes every
pairwise dot product depend on positions only through their difference:
``R(a)^T R(b) = R(b - a)`` for 2D rotations, and each rotated pair lies in
one contiguous slice of the feature axis. The rotation is applied to the full
feature axis after the q/k projections and before the split into heads; when
the head dim is even no pair straddles two heads, so per-head logits are
relative too.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_MAX_PERIOD = 10000.0


def _axis_frequencies(dim: int) -> jax.Array:
    """Frequencies of one axis part, each repeated for its (even, odd) pair.

    Returns: (dim // 3,) float32, ``[f0, f0, f1, f1, ...]``.
    """
    part = dim // 3
    k = jnp.arange(part // 2, dtype=jnp.float32)
    freqs = jnp.exp(-math.log(_MAX_PERIOD) * 2.0 * k / part)
    return jnp.repeat(freqs, 2)


def rotary_cos_sin(xyz: jax.Array, dim: int) -> tuple[jax.Array, jax.Array]:
    """Cosines and sines of the rotary angles of 3D positions.

    Args:
      xyz: (..., L, 3) positions.
      dim: feature dimension to encode; must be a positive multiple of 6.

    Returns:
      (cos, sin), each (..., L, dim) float32. Along the last axis the angles are
      the x part ``[x f0, x f0, x f1, x f1, ...]``, then the y part, then z.
    """
    if not isinstance(dim, int) or dim <= 0 or dim % 6:
        raise ValueError(f"rotary dim must be a positive multiple of 6, got {dim!r}")
    if xyz.ndim < 2 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must have shape (..., L, 3), got {xyz.shape}")
    freqs = _axis_frequencies(dim)
    coords = xyz.astype(jnp.float32)
    # (..., L, 3, dim/3) -> (..., L, dim): x part first, then y, then z.
    angles = coords[..., :, None] * freqs
    angles = angles.reshape(*xyz.shape[:-1], dim)
    return jnp.cos(angles), jnp.sin(angles)


def rotate_half_pairs(x: jax.Array) -> jax.Array:
    """Rotates each interleaved pair by 90 degrees.

    Args:
      x: (..., D) with D even, pairs ``(x0, x1), (x2, x3), ...``.

    Returns:
      (..., D): ``(-x1, x0, -x3, x2, ...)``.
    """
    if x.shape[-1] % 2:
        raise ValueError(f"last axis must be even to form pairs, got shape {x.shape}")
    pairs = x.reshape(*x.shape[:-1], x.shape[-1] // 2, 2)
    rotated = jnp.stack([-pairs[..., 1], pairs[..., 0]], axis=-1)
    return rotated.reshape(x.shape)


def apply_rotary(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotates the feature pairs of ``x`` by the angles behind ``cos``/``sin``.

    Args:
      x: (..., L, dim) features (queries or keys, before the head split).
      cos, sin: (..., L, dim) from ``rotary_cos_sin``, broadcastable to ``x``.

    Returns:
      (..., L, dim) ``x * cos + rotate_half_pairs(x) * sin`` in ``x.dtype``.
    """
    if cos.shape != sin.shape or cos.shape[-1] != x.shape[-1]:
        raise ValueError(
            f"cos/sin must both end in the feature dim {x.shape[-1]}, got {cos.shape} and "
            f"{sin.shape}"
        )
    # Rotate in float32 so bfloat16 activations do not lose the angle precision.
    xf = x.astype(jnp.float32)
    out = xf * cos + rotate_half_pairs(xf) * sin
    return out.astype(x.dtype)
