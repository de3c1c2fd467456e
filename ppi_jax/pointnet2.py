"""PointNet++ set abstraction: the dense scene encoder of PPI.

One set-abstraction level turns (B, N) points with C-dim features into (B, M)
centroids with D-dim features:

  1. farthest point sampling picks M centroids (deterministic start, so the same
     observation always gives the same tokens at inference);
  2. a ball query (centroid always included) collects S neighbours per centroid;
  3. each neighbour becomes ``[(p - c) / radius ; f]`` (relative xyz only, so the
     tokens are translation invariant);
  4. a shared per-point MLP (Dense -> norm -> ReLU per layer) is applied and the
     S neighbours are max-pooled.

Normalisation is LayerNorm or GroupNorm over each point's channels, never
BatchNorm. BatchNorm needs batch statistics: they are meaningless at batch 1 (a
single observation at inference), they couple the examples of a ``vmap`` or a
batch, they make train and eval behave differently (running averages), and they
are mutable state that a pure ``sample(params, obs, key)`` policy cannot carry.
Per-point LayerNorm/GroupNorm has none of these problems: the output for a point
depends only on that point's activations.

Memory: the first Dense layer is linear in ``[rel_xyz ; f]``, so its feature part
is applied per point *before* grouping (``gather(f @ W_f) == gather(f) @ W_f``).
With 384-d DINOv2 features the grouped input of the paper's first level at
batch 64 would be (64, 3072, 32, 387) floats = 9.7 GB; pre-projecting gathers
(64, 3072, 32, 64) instead, and does S M / N = 16x fewer feature FLOPs. The
result is exactly that of Dense on the concatenation (same kernel layout,
``(3 + C, mlp[0])``, xyz rows first). ``remat=True`` additionally recomputes the
grouped (B, M, S, width) activations in the backward pass instead of storing
them; only the level's inputs and its (B, M, D) output are kept.
"""

from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from ppi_jax.pointcloud import (
    ball_query,
    farthest_point_sample,
    gather_points,
    gather_points_f32_grad,
)

NORMS = ("layer", "group", "none")
# How the neighbour gather of the features is differentiated: "float32" accumulates the
# scatter-add of its gradient in float32 (pointcloud.gather_points_f32_grad), "native"
# leaves it to JAX (a scatter-add in the compute dtype, e.g. bfloat16).
GATHER_GRADS = ("float32", "native")
LEVEL_KEYS = frozenset({"num_centroids", "radius", "nsample", "mlp"})


def paper_levels() -> tuple[dict, ...]:
    """The PPI simulation config: 6144 points -> 3072 -> 1024 tokens of width 288."""
    return (
        dict(num_centroids=3072, radius=0.04, nsample=32, mlp=(64, 64, 128)),
        dict(num_centroids=1024, radius=0.08, nsample=64, mlp=(128, 128, 288)),
    )


def _check_norm(norm: str, mlp: Sequence[int], num_groups: int) -> None:
    if norm not in NORMS:
        raise ValueError(f"norm: expected one of {NORMS}, got {norm!r}")
    if len(mlp) == 0 or any(not isinstance(w, int) or w < 1 for w in mlp):
        raise ValueError(f"mlp: expected a non-empty sequence of positive ints, got {mlp!r}")
    if norm == "group":
        bad = [w for w in mlp if w % num_groups]
        if bad:
            raise ValueError(
                f"norm='group': expected every mlp width divisible by num_groups={num_groups}, "
                f"got widths {tuple(mlp)}"
            )


def _normalize(h: jnp.ndarray, norm: str, num_groups: int, dtype: Any, name: str) -> jnp.ndarray:
    """Per-point normalisation over the channel axis only."""
    if norm == "layer":
        return nn.LayerNorm(dtype=dtype, name=name)(h)
    if norm == "group":
        # reduction_axes=(-1,): statistics per point and channel group, never
        # across points (Flax's default would pool over every non-batch axis).
        return nn.GroupNorm(num_groups=num_groups, reduction_axes=(-1,), dtype=dtype, name=name)(h)
    return h


class NeighbourhoodDense(nn.Module):
    """Dense layer on ``[rel_xyz ; features]`` of each neighbour, features pre-projected.

    Equal to ``nn.Dense(width)`` applied to ``group_points(...)`` output, with the
    same parameter names and kernel layout ``(3 + C, width)`` (xyz rows first).
    """

    width: int
    dtype: Any = None
    gather_grad: str = "float32"  # one of GATHER_GRADS

    @nn.compact
    def __call__(
        self, rel_xyz: jnp.ndarray, features: jnp.ndarray | None, idx: jnp.ndarray
    ) -> jnp.ndarray:
        """rel_xyz (B, M, S, 3), features (B, N, C) | None, idx (B, M, S) -> (B, M, S, width)."""
        num_channels = 0 if features is None else features.shape[-1]
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (3 + num_channels, self.width), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.width,), jnp.float32)
        dtype = self.dtype or jnp.result_type(rel_xyz.dtype, kernel.dtype)
        h = rel_xyz.astype(dtype) @ kernel[:3].astype(dtype) + bias.astype(dtype)
        if features is not None:
            per_point = features.astype(dtype) @ kernel[3:].astype(dtype)
            if self.gather_grad not in GATHER_GRADS:
                raise ValueError(
                    f"gather_grad: expected one of {GATHER_GRADS}, got {self.gather_grad!r}"
                )
            gather = gather_points_f32_grad if self.gather_grad == "float32" else gather_points
            h = h + gather(per_point, idx)
        return h


class GroupedPointMLP(nn.Module):
    """Group neighbours, shared per-point MLP, max-pool (steps 3-4 of a level).

    Kept as its own module so that ``nn.remat`` can wrap exactly the part whose
    activations are (B, M, S, width).
    """

    mlp: Sequence[int]
    radius: float
    norm: str = "layer"
    num_groups: int = 8
    dtype: Any = None
    gather_grad: str = "float32"

    @nn.compact
    def __call__(
        self,
        xyz: jnp.ndarray,
        features: jnp.ndarray | None,
        centers: jnp.ndarray,
        idx: jnp.ndarray,
    ) -> jnp.ndarray:
        """xyz (B, N, 3), features (B, N, C) | None, centers (B, M, 3), idx (B, M, S)
        -> (B, M, mlp[-1])."""
        rel_xyz = (gather_points(xyz, idx) - centers[:, :, None, :]) / self.radius
        h = NeighbourhoodDense(
            self.mlp[0], dtype=self.dtype, gather_grad=self.gather_grad, name="dense_0"
        )(rel_xyz, features, idx)
        h = nn.relu(_normalize(h, self.norm, self.num_groups, self.dtype, "norm_0"))
        for layer, width in enumerate(self.mlp[1:], start=1):
            h = nn.Dense(width, dtype=self.dtype, name=f"dense_{layer}")(h)
            h = nn.relu(_normalize(h, self.norm, self.num_groups, self.dtype, f"norm_{layer}"))
        return jnp.max(h, axis=2)


class SetAbstraction(nn.Module):
    """One PointNet++ set-abstraction level (see the module docstring).

    Attributes:
      num_centroids: M, centroids picked by FPS (more than the valid points is
        allowed: FPS then repeats points).
      radius: ball-query radius, in the units of ``xyz``; also the scale of the
        relative xyz fed to the MLP.
      nsample: S, neighbours per centroid (the centroid is always one of them).
      mlp: widths of the shared per-point MLP; the output width is ``mlp[-1]``.
      norm: "layer" | "group" | "none".
      num_groups: channel groups for ``norm="group"``; must divide every width.
      remat: recompute the grouped activations in the backward pass.
      query_chunk_size: optional centroid block size for the ball query (bounds
        its (B, M, N) work memory; see ``pointcloud.ball_query``).
      dtype: optional computation dtype of the MLP (e.g. bfloat16); geometry
        (FPS, ball query) always runs in the dtype of ``xyz``.
      gather_grad: ``"float32"`` (default) accumulates the gradient of the
        feature gather in float32, ``"native"`` in the compute dtype
        (``GATHER_GRADS``; same forward pass).
    """

    num_centroids: int
    radius: float
    nsample: int
    mlp: Sequence[int]
    norm: str = "layer"
    num_groups: int = 8
    remat: bool = False
    query_chunk_size: int | None = None
    fps_implementation: str = "xla"  # pointcloud.farthest_point_sample(implementation=...)
    dtype: Any = None
    gather_grad: str = "float32"  # one of GATHER_GRADS

    @nn.compact
    def __call__(
        self,
        xyz: jnp.ndarray,
        features: jnp.ndarray | None = None,
        valid: jnp.ndarray | None = None,
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Abstract a point set.

        Args:
          xyz: (B, N, 3) points.
          features: (B, N, C) per-point features, or None (xyz only).
          valid: optional (B, N) bool; invalid points are never centroids or
            neighbours (while valid ones exist).
        Returns:
          new_xyz: (B, M, 3) centroids (a subset of ``xyz``).
          new_features: (B, M, mlp[-1]).
        """
        _check_norm(self.norm, self.mlp, self.num_groups)
        if xyz.ndim != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz: expected shape (B, N, 3), got {tuple(xyz.shape)}")
        if features is not None and (features.ndim != 3 or features.shape[:2] != xyz.shape[:2]):
            raise ValueError(
                f"features: expected shape {tuple(xyz.shape[:2])} + (C,), "
                f"got {tuple(features.shape)}"
            )
        centroid_idx = farthest_point_sample(
            xyz, self.num_centroids, valid=valid, implementation=self.fps_implementation
        )
        new_xyz = gather_points(xyz, centroid_idx)
        neighbour_idx = ball_query(
            xyz,
            new_xyz,
            self.radius,
            self.nsample,
            center_idx=centroid_idx,
            valid=valid,
            chunk_size=self.query_chunk_size,
        )
        mlp_cls = nn.remat(GroupedPointMLP) if self.remat else GroupedPointMLP
        new_features = mlp_cls(
            mlp=tuple(self.mlp),
            radius=self.radius,
            norm=self.norm,
            num_groups=self.num_groups,
            dtype=self.dtype,
            gather_grad=self.gather_grad,
            name="grouped_mlp",
        )(xyz, features, new_xyz, neighbour_idx)
        return new_xyz, new_features


def _check_levels(levels: Sequence[Mapping]) -> None:
    if len(levels) == 0:
        raise ValueError("levels: expected at least one level, got none")
    for k, level in enumerate(levels):
        keys = set(level)
        if keys != LEVEL_KEYS:
            raise ValueError(f"levels[{k}]: expected keys {sorted(LEVEL_KEYS)}, got {sorted(keys)}")


class PointNet2Encoder(nn.Module):
    """A stack of set-abstraction levels: points -> (token_xyz, tokens).

    Level k+1 abstracts level k's centroids with level k's features. ``valid`` only
    applies to the first level: later levels see centroids, which are all valid.

    Attributes:
      levels: one dict per level with keys num_centroids, radius, nsample, mlp
        (e.g. :func:`paper_levels`).
      norm, num_groups, remat, query_chunk_size, dtype, gather_grad: as in
        :class:`SetAbstraction`, shared by all levels.
    """

    levels: Sequence[Mapping]
    norm: str = "layer"
    num_groups: int = 8
    remat: bool = False
    query_chunk_size: int | None = None
    fps_implementation: str = "xla"  # pointcloud.farthest_point_sample(implementation=...)
    dtype: Any = None
    gather_grad: str = "float32"  # one of GATHER_GRADS

    @nn.compact
    def __call__(
        self,
        xyz: jnp.ndarray,
        features: jnp.ndarray | None = None,
        valid: jnp.ndarray | None = None,
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """xyz (B, N, 3), features (B, N, C) | None, valid (B, N) | None
        -> token_xyz (B, M_last, 3), tokens (B, M_last, levels[-1]["mlp"][-1])."""
        _check_levels(self.levels)
        for k, level in enumerate(self.levels):
            xyz, features = SetAbstraction(
                num_centroids=level["num_centroids"],
                radius=level["radius"],
                nsample=level["nsample"],
                mlp=tuple(level["mlp"]),
                norm=self.norm,
                num_groups=self.num_groups,
                remat=self.remat,
                query_chunk_size=self.query_chunk_size,
                fps_implementation=self.fps_implementation,
                dtype=self.dtype,
                gather_grad=self.gather_grad,
                name=f"sa_{k}",
            )(xyz, features, valid if k == 0 else None)
        return xyz, features


def num_params(levels: Sequence[Mapping], in_channels: int, norm: str = "layer") -> int:
    """Parameter count of a :class:`PointNet2Encoder` (for configs and docs)."""
    _check_levels(levels)
    total, c_in = 0, in_channels
    for level in levels:
        width_in = 3 + c_in
        for width in level["mlp"]:
            total += width_in * width + width
            total += 2 * width if norm in ("layer", "group") else 0
            width_in = width
        c_in = level["mlp"][-1]
    return total


__all__ = [
    "GroupedPointMLP",
    "NeighbourhoodDense",
    "PointNet2Encoder",
    "SetAbstraction",
    "num_params",
    "paper_levels",
]
