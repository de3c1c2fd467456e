"""Normalisation of policy inputs and targets.

One isotropic workspace normaliser maps every 3D position (scene points, query
points, proprioceptive and target hand positions, pointflow) into the same
frame, ``x_n = (x - center) / scale`` with a single scalar ``scale`` (half the
largest workspace extent). The authors of PPI min-max normalise each quantity
per dimension with its own statistics, so the rotary relative attention between
scene tokens, query tokens and action tokens does not see one common geometry;
with one isotropic map, relative positions between all token types are the
world's relative positions up to a single scale, and PointNet++ ball radii keep
their meaning (``radius_normalised = radius_metres / scale``).

Per-point features are min-max normalised per dimension to [-1, 1] (with a
floor on the range so near-constant channels are not blown up). Quaternions
are left as they are: their components already lie in [-1, 1] and per-dimension
min-max would stretch near-constant components and break the unit-norm
geometry the rotation diffusion relies on. Openness stays in [0, 1].
"""

from __future__ import annotations

import flax.struct
import jax.numpy as jnp
import numpy as np

MIN_FEATURE_RANGE = 1e-2


@flax.struct.dataclass
class Normalizer:
    """Workspace position normaliser and per-dimension feature normaliser.

    Attributes:
      pos_center: (3,) workspace centre in world units.
      pos_scale: () metres per normalised unit (isotropic).
      feat_lo: (F,) per-dimension feature minimum.
      feat_hi: (F,) per-dimension feature maximum.
    """

    pos_center: jnp.ndarray
    pos_scale: jnp.ndarray
    feat_lo: jnp.ndarray
    feat_hi: jnp.ndarray

    def to_dict(self) -> dict:
        """Plain nested lists, for JSON files beside checkpoints."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in _FIELDS}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        missing = [k for k in _FIELDS if k not in d]
        if missing:
            raise ValueError(f"normaliser dict lacks keys {missing}; has {sorted(d)}")
        return cls(**{k: jnp.asarray(d[k], jnp.float32) for k in _FIELDS})


_FIELDS = ("pos_center", "pos_scale", "feat_lo", "feat_hi")


def from_bounds(pos_lo, pos_hi, feat_lo, feat_hi) -> Normalizer:
    """Builds a normaliser from a workspace box and feature ranges.

    Args:
      pos_lo, pos_hi: (3,) workspace box corners (world units).
      feat_lo, feat_hi: (F,) per-dimension feature ranges.
    """
    pos_lo = np.asarray(pos_lo, np.float64)
    pos_hi = np.asarray(pos_hi, np.float64)
    if pos_lo.shape != (3,) or pos_hi.shape != (3,):
        raise ValueError(f"pos bounds must be (3,), got {pos_lo.shape} and {pos_hi.shape}")
    if np.any(pos_hi <= pos_lo):
        raise ValueError(f"empty workspace box: lo={pos_lo.tolist()} hi={pos_hi.tolist()}")
    feat_lo = np.asarray(feat_lo, np.float64).reshape(-1)
    feat_hi = np.asarray(feat_hi, np.float64).reshape(-1)
    if feat_lo.shape != feat_hi.shape:
        raise ValueError(f"feature bounds differ in shape: {feat_lo.shape} vs {feat_hi.shape}")
    return Normalizer(
        pos_center=jnp.asarray((pos_lo + pos_hi) / 2, jnp.float32),
        pos_scale=jnp.asarray(np.max(pos_hi - pos_lo) / 2, jnp.float32),
        feat_lo=jnp.asarray(feat_lo, jnp.float32),
        feat_hi=jnp.asarray(feat_hi, jnp.float32),
    )


def fit(positions: np.ndarray, features: np.ndarray, margin: float = 0.02) -> Normalizer:
    """Fits a normaliser to data.

    Args:
      positions: (..., 3) every 3D position that will be normalised (scene
        points, hand positions), in world units.
      features: (..., F) per-point features.
      margin: extra world-unit margin around the positions' bounding box.
    """
    positions = np.asarray(positions).reshape(-1, 3)
    f = np.asarray(features)
    features = f.reshape(-1, f.shape[-1])
    return from_bounds(
        positions.min(0) - margin,
        positions.max(0) + margin,
        features.min(0),
        features.max(0),
    )


def normalize_positions(n: Normalizer, x: jnp.ndarray) -> jnp.ndarray:
    """x: (..., 3) world -> (..., 3) normalised."""
    return (x - n.pos_center) / n.pos_scale


def unnormalize_positions(n: Normalizer, x: jnp.ndarray) -> jnp.ndarray:
    """x: (..., 3) normalised -> (..., 3) world."""
    return x * n.pos_scale + n.pos_center


def _feature_range(n: Normalizer):
    half = jnp.maximum((n.feat_hi - n.feat_lo) / 2, MIN_FEATURE_RANGE / 2)
    return (n.feat_hi + n.feat_lo) / 2, half


def normalize_features(n: Normalizer, f: jnp.ndarray) -> jnp.ndarray:
    """f: (..., F) -> (..., F) in about [-1, 1]."""
    if f.shape[-1] != n.feat_lo.shape[-1]:
        raise ValueError(
            f"features have {f.shape[-1]} channels, normaliser expects {n.feat_lo.shape[-1]}"
        )
    center, half = _feature_range(n)
    return (f - center) / half


def relative_brightness(colors: jnp.ndarray, reference: float = 0.5) -> jnp.ndarray:
    """(..., N, 3) colours in [0, 1] -> the same over their cloud's mean brightness, times
    ``reference``.

    A light that scales every colour of a cloud by one factor (a darker room, a flicker)
    leaves the result unchanged, while the colours' ratios, which tell one object from
    another, stay. The mean runs over the cloud's N points and 3 channels; a black cloud
    (mean below 1e-3) is divided by 1e-3.
    """
    mean = jnp.mean(colors, axis=(-2, -1), keepdims=True)
    return colors * (reference / jnp.maximum(mean, 1e-3))


def normalize_pose(n: Normalizer, pose: jnp.ndarray) -> jnp.ndarray:
    """pose: (..., 8) [xyz, qxyzw, open] world -> same with xyz normalised."""
    return jnp.concatenate([normalize_positions(n, pose[..., :3]), pose[..., 3:]], axis=-1)


def unnormalize_pose(n: Normalizer, pose: jnp.ndarray) -> jnp.ndarray:
    """pose: (..., 8) with normalised xyz -> world xyz."""
    return jnp.concatenate([unnormalize_positions(n, pose[..., :3]), pose[..., 3:]], axis=-1)
