"""Farthest point sampling as one Pallas (Triton) GPU kernel per cloud.

`ppi_jax.pointcloud.farthest_point_sample` runs FPS as an XLA loop: on a GPU each of
its ``num_samples`` iterations launches a few tiny kernels, and at batch 1 the paper's
6144 -> 3072 -> 1024 levels cost thousands of launches per policy call. Here the whole
loop runs inside one kernel: program ``b`` keeps cloud ``b``'s coordinates and running
min-distances in registers and loops over the samples on the device, like the
PointNet++ authors' CUDA kernel (one thread block per cloud).

Same contract and the same tie-breaking as the XLA version (the first index is given;
chosen points score -1 and invalid ones -2 so they are never re-picked while an
unchosen valid point is left; ties go to the lowest index), so both give the same
indices up to float rounding of exactly tied distances (tests check equality on random
clouds). Triton blocks are powers of two: clouds are padded with invalid points and
the output with unused columns. ``interpret=True`` runs the kernel through the Pallas
interpreter on any backend (tests on CPU).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl


def _next_pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def _fps_kernel(start_ref, x_ref, y_ref, z_ref, valid_ref, out_ref, *, num_samples, store):
    """One cloud. Refs: start (1,), x/y/z/valid (Np,), out (Mp,).

    The loop keeps x, y, z and the running min-distance live (and with
    ``store="select"`` the output row): the fewer arrays, the fewer registers each
    thread holds for its share of the cloud.
    Marking the picked point is folded into the one ``minimum``: chosen points
    go to ``min(d, -1)``, which is -1 for a valid point and stays -2 for an
    invalid one, the sentinels of `pointcloud.farthest_point_sample`. The index
    is written with ``store="scalar"`` (one store per pick) or, with ``"select"``,
    carried as the whole output row and updated by a select each pick.
    """
    n_pad = x_ref.shape[0]
    m_pad = out_ref.shape[0]
    x, y, z = x_ref[...], y_ref[...], z_ref[...]
    point_idx = lax.broadcasted_iota(jnp.int32, (n_pad,), 0)
    start = start_ref[0]
    min_dist = jnp.where(valid_ref[...] > 0, jnp.inf, -2.0).astype(jnp.float32)

    def pick(last, min_dist):
        dx = x - x_ref[last]
        dy = y - y_ref[last]
        dz = z - z_ref[last]
        dist = dx * dx + dy * dy + dz * dz
        min_dist = jnp.minimum(min_dist, jnp.where(point_idx == last, -1.0, dist))
        return jnp.argmax(min_dist).astype(jnp.int32), min_dist

    if store == "scalar":
        out_ref[...] = jnp.zeros((m_pad,), jnp.int32)
        out_ref[0] = start

        def body(i, carry):
            nxt, min_dist = pick(*carry)
            out_ref[i] = nxt
            return nxt, min_dist

        lax.fori_loop(1, num_samples, body, (start, min_dist))
        return
    sample_idx = lax.broadcasted_iota(jnp.int32, (m_pad,), 0)

    def body(i, carry):
        out, last, min_dist = carry
        nxt, min_dist = pick(last, min_dist)
        return jnp.where(sample_idx == i, nxt, out), nxt, min_dist

    out = jnp.where(sample_idx == 0, start, 0).astype(jnp.int32)
    out, _, _ = lax.fori_loop(1, num_samples, body, (out, start, min_dist))
    out_ref[...] = out


STORES = ("select", "scalar")


@functools.partial(jax.jit, static_argnames=("num_samples", "interpret", "num_warps", "store"))
def farthest_point_sample_pallas(
    xyz: jax.Array,
    num_samples: int,
    start: jax.Array,
    valid: jax.Array,
    *,
    interpret: bool = False,
    num_warps: int = 8,
    store: str = "select",
) -> jax.Array:
    """FPS indices from a given start, one kernel program per cloud.

    Args:
      xyz: (B, N, 3) points (computed in float32).
      num_samples: M, static.
      start: (B,) int32 first index per cloud.
      valid: (B, N) bool.
      interpret: run the kernel in the Pallas interpreter (any backend).
      num_warps: Triton warps per program.
      store: how the kernel writes each picked index, ``"select"`` or ``"scalar"``
        (see `_fps_kernel`; same indices).
    Returns:
      (B, M) int32 indices into axis 1 of ``xyz``.
    """
    if store not in STORES:
        raise ValueError(f"store must be one of {STORES}, got {store!r}")
    batch, n, _ = xyz.shape
    n_pad, m_pad = _next_pow2(n), _next_pow2(num_samples)
    coords = jnp.moveaxis(xyz.astype(jnp.float32), -1, 0)  # (3, B, N)
    coords = jnp.pad(coords, ((0, 0), (0, 0), (0, n_pad - n)))
    valid_pad = jnp.pad(valid.astype(jnp.int32), ((0, 0), (0, n_pad - n)))
    row = pl.BlockSpec((None, n_pad), lambda b: (b, 0))
    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as pl_triton

        kwargs["compiler_params"] = pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)
    out = pl.pallas_call(
        functools.partial(_fps_kernel, num_samples=num_samples, store=store),
        out_shape=jax.ShapeDtypeStruct((batch, m_pad), jnp.int32),
        grid=(batch,),
        in_specs=[pl.BlockSpec((None, 1), lambda b: (b, 0)), row, row, row, row],
        out_specs=pl.BlockSpec((None, m_pad), lambda b: (b, 0)),
        interpret=interpret,
        name="farthest_point_sample",
        **kwargs,
    )(start.astype(jnp.int32)[:, None], coords[0], coords[1], coords[2], valid_pad)
    return out[:, :num_samples]
