"""Parameter-free point-cloud operations: crop, sampling, FPS, ball query, kNN.

Everything here is jittable with static shapes and batched over a leading ``B``
axis (except :func:`sample_valid`, which is per cloud; ``vmap`` it). Indices are
int32 and always in range, so gathers never read padding garbage.

Distances are computed as ``sum((p - c)^2)`` rather than the matmul expansion
``|p|^2 + |c|^2 - 2 p.c``: the expansion is cheaper but cancels catastrophically
for nearby points, which would make radius tests (and FPS ties) depend on where
the cloud sits in space. XLA fuses the difference, square and sum, so the
(B, M, N, 3) difference tensor is never materialised.
"""

import jax
import jax.numpy as jnp
from jax import lax

# Scores of points that must never win a top_k against real candidates.
_NEG = -jnp.inf


def _check_points(name: str, x: jnp.ndarray, batched: bool = True) -> None:
    ndim = 3 if batched else 2
    expected = "(B, N, 3)" if batched else "(N, 3)"
    if x.ndim != ndim or x.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(x.shape)}")


def _check_valid(valid, xyz: jnp.ndarray) -> jnp.ndarray:
    """Default ``valid`` to all-true; check it is (B, N)."""
    if valid is None:
        return jnp.ones(xyz.shape[:2], bool)
    valid = jnp.asarray(valid)
    if valid.shape != xyz.shape[:2]:
        raise ValueError(f"valid: expected shape {xyz.shape[:2]}, got {tuple(valid.shape)}")
    return valid.astype(bool)


def _check_positive_int(name: str, value) -> None:
    if not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: expected a positive Python int, got {value!r}")


def crop_mask(points: jnp.ndarray, lo, hi, *, xp=jnp) -> jnp.ndarray:
    """Points inside the closed axis-aligned box ``lo <= p <= hi``.

    Args:
      points: (..., N, 3).
      lo, hi: (3,) box corners (or anything broadcastable to ``points``).
      xp: the array module, ``jax.numpy`` or ``numpy`` (host arrays, same result).
    Returns:
      (..., N) bool.
    """
    points = xp.asarray(points)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (..., N, 3), got {tuple(points.shape)}")
    lo, hi = xp.asarray(lo), xp.asarray(hi)
    return xp.all((points >= lo) & (points <= hi), axis=-1)


def sample_valid(key: jax.Array, valid: jnp.ndarray, num: int) -> jnp.ndarray:
    """Uniformly sample ``num`` indices of the valid entries of one cloud.

    With ``V`` valid entries: if ``V >= num`` the result is a uniformly random
    ``num``-subset without replacement, in random order. If ``0 < V < num`` every
    valid index appears once and the remaining ``num - V`` slots are drawn
    uniformly with replacement from the valid ones (so no valid point is lost).
    If ``V == 0`` the result is all zeros.

    Random scores + one ``lax.top_k`` give the random subset with no
    data-dependent shapes.

    Args:
      key: PRNG key.
      valid: (N,) bool.
      num: number of indices (static).
    Returns:
      (num,) int32 indices into ``valid``.
    """
    valid = jnp.asarray(valid)
    if valid.ndim != 1:
        raise ValueError(f"valid: expected shape (N,), got {tuple(valid.shape)}")
    _check_positive_int("num", num)
    n = valid.shape[0]
    valid = valid.astype(bool)
    perm_key, fill_key = jax.random.split(key)
    # Valid entries score in [0, 1), invalid ones -1: top_k returns a random
    # permutation of the valid entries first.
    scores = jnp.where(valid, jax.random.uniform(perm_key, (n,)), -1.0)
    k = min(num, n)
    _, perm = lax.top_k(scores, k)
    num_valid = jnp.sum(valid, dtype=jnp.int32)
    slot = jnp.arange(num, dtype=jnp.int32)
    # Slots past the valid count re-use a uniformly random earlier (valid) slot.
    filler = jnp.floor(jax.random.uniform(fill_key, (num,)) * num_valid).astype(jnp.int32)
    filler = jnp.clip(filler, 0, jnp.maximum(num_valid - 1, 0))
    src = jnp.where(slot < num_valid, slot, filler)
    # src < min(num_valid, num) <= k, so it indexes perm in range.
    idx = perm[jnp.minimum(src, k - 1)].astype(jnp.int32)
    return jnp.where(num_valid > 0, idx, jnp.zeros_like(idx))


def gather_points(x: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """Batched gather along axis 1: ``out[b, ...] = x[b, idx[b, ...]]``.

    Args:
      x: (B, N, *F).
      idx: (B, *I) integer indices in [0, N).
    Returns:
      (B, *I, *F).
    """
    x, idx = jnp.asarray(x), jnp.asarray(idx)
    if x.ndim < 2 or idx.ndim < 1 or x.shape[0] != idx.shape[0]:
        raise ValueError(
            f"gather_points: expected x (B, N, ...) and idx (B, ...) with equal B, "
            f"got {tuple(x.shape)} and {tuple(idx.shape)}"
        )
    return jax.vmap(lambda xb, ib: xb[ib])(x, idx)


@jax.custom_vjp
def gather_points_f32_grad(x: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """``gather_points`` whose gradient wrt ``x`` is accumulated in float32.

    The gradient of a gather is a scatter-add of the cotangent onto ``x``. In
    bfloat16 every one of the ~20 neighbourhoods a point belongs to is rounded
    into the running sum, and on the GPU the 16-bit atomic add is the slow
    path: in the ``paper`` train step's profile the two bfloat16 scatter-adds of
    the PointNet++ grouping are the largest kernels. Here the cotangent is
    scattered into a float32 buffer and cast to ``x.dtype`` once at the end.
    The forward pass is ``gather_points`` itself. Same shapes and errors.
    """
    return gather_points(x, idx)


def _gather_fwd(x, idx):
    # A zero-width array of x's leading shape and dtype: all the backward pass needs.
    return gather_points(x, idx), (idx, jnp.zeros(x.shape[:2] + (0,), x.dtype))


def _gather_bwd(res, g):
    idx, proto = res
    b, n = proto.shape[:2]
    feat = g.shape[idx.ndim :]
    flat_idx = idx.reshape(b, -1)
    flat_g = g.reshape(b, flat_idx.shape[1], *feat).astype(jnp.float32)
    out = jnp.zeros((b, n, *feat), jnp.float32)
    out = jax.vmap(lambda o, i, gb: o.at[i].add(gb))(out, flat_idx, flat_g)
    return out.astype(proto.dtype), None


gather_points_f32_grad.defvjp(_gather_fwd, _gather_bwd)


def squared_distances(points: jnp.ndarray, centers: jnp.ndarray) -> jnp.ndarray:
    """Pairwise squared distances.

    Args:
      points: (B, N, 3).
      centers: (B, M, 3).
    Returns:
      (B, M, N) with ``out[b, m, n] = |centers[b, m] - points[b, n]|^2``.
    """
    diff = centers[:, :, None, :] - points[:, None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def farthest_point_sample(
    xyz: jnp.ndarray,
    num_samples: int,
    *,
    key: jax.Array | None = None,
    valid: jnp.ndarray | None = None,
    unroll: int = 8,
    implementation: str = "xla",
) -> jnp.ndarray:
    """Farthest point sampling.

    The first index is the first valid one (0 when ``valid`` is None) if ``key``
    is None, else a uniformly random valid index per cloud. Each next index
    maximises the squared distance to the nearest already-chosen point; ties go
    to the lowest index. Invalid points are never chosen while a valid one is
    left; already-chosen points are never chosen again while an unchosen valid
    one is left (this only matters for duplicate coordinates), so the indices
    are distinct whenever ``num_samples <= V``. Once the valid points are
    exhausted, the lowest-index valid point repeats.

    The loop carries the running min-distance (B, N), so one iteration costs
    O(B N) and no (N, N) matrix is ever formed. The number of iterations is
    ``num_samples``, sequential by nature.

    Args:
      xyz: (B, N, 3).
      num_samples: number of points to pick (static).
      key: optional PRNG key for a random start.
      valid: optional (B, N) bool.
      unroll: loop iterations per trip of the compiled loop (same result for
        any value). On a GPU each trip pays a loop-condition round trip, so
        unrolling cuts the overhead of the 3072-step loop of the paper preset
        (``experiments/bench/fps.py`` measures it).
      implementation: ``"xla"`` (this loop), ``"pallas"`` (the whole loop in one GPU
        kernel per cloud, `ppi_jax.fps_pallas`; interpreted off GPU, slowly) or
        ``"auto"`` (pallas on a GPU, else xla). Same indices (tests).
    Returns:
      (B, num_samples) int32 indices into axis 1 of ``xyz``.
    """
    xyz = jnp.asarray(xyz)
    _check_points("xyz", xyz)
    _check_positive_int("num_samples", num_samples)
    all_valid = valid is None
    valid = _check_valid(valid, xyz)
    batch = xyz.shape[0]
    if key is None and all_valid:
        # (Not argmax of a constant mask: XLA spends seconds constant-folding it.)
        start = jnp.zeros((batch,), jnp.int32)
    elif key is None:
        # First valid index: 0 when every point is valid (or none is).
        start = jnp.argmax(valid, axis=-1).astype(jnp.int32)
    else:
        keys = jax.random.split(key, batch)
        start = jax.vmap(lambda k, v: sample_valid(k, v, 1)[0])(keys, valid)

    if implementation not in ("xla", "pallas", "auto"):
        raise ValueError(
            f"implementation must be 'xla', 'pallas' or 'auto', got {implementation!r}"
        )
    on_gpu = jax.default_backend() == "gpu"
    if implementation == "pallas" or (implementation == "auto" and on_gpu):
        from ppi_jax.fps_pallas import farthest_point_sample_pallas

        return farthest_point_sample_pallas(xyz, num_samples, start, valid, interpret=not on_gpu)

    # Sentinels below any real distance (>= 0): chosen points score -1, invalid
    # ones -2, so argmax prefers unchosen valid > chosen valid > invalid, and
    # minimum() with a distance keeps a sentinel.
    dist_dtype = jnp.promote_types(xyz.dtype, jnp.float32)
    min_dist = jnp.where(valid, jnp.inf, -2.0).astype(dist_dtype)
    chosen_mark = jnp.where(valid, -1.0, -2.0).astype(dist_dtype)
    point_idx = jnp.arange(xyz.shape[1], dtype=jnp.int32)
    batch_idx = jnp.arange(batch)

    def body(i, carry):
        indices, min_dist, last = carry
        last_xyz = xyz[batch_idx, last]
        diff = xyz - last_xyz[:, None, :]
        dist = jnp.sum(diff * diff, axis=-1).astype(dist_dtype)
        # Marking `last` as chosen here (not by a scatter after the argmax)
        # keeps the whole update one elementwise pass feeding the argmax, which
        # XLA fuses: on GPU an iteration is a handful of tiny kernels, and the
        # loop's cost is their launch latency times num_samples.
        is_last = point_idx[None, :] == last[:, None]
        min_dist = jnp.where(is_last, chosen_mark, jnp.minimum(min_dist, dist))
        nxt = jnp.argmax(min_dist, axis=-1).astype(jnp.int32)
        return indices.at[:, i].set(nxt), min_dist, nxt

    indices = jnp.zeros((batch, num_samples), jnp.int32).at[:, 0].set(start)
    _check_positive_int("unroll", unroll)
    indices, _, _ = lax.fori_loop(
        1,
        num_samples,
        body,
        (indices, min_dist, start),
        unroll=min(unroll, max(num_samples - 1, 1)),
    )
    return indices


_WORD = 32  # mask bits packed per uint32 word by first_true_indices


def _select_bit(word: jnp.ndarray, rank: jnp.ndarray) -> jnp.ndarray:
    """Position of the ``rank``-th (0-based) set bit of each uint32 ``word``.

    A binary search over halves of the word: five population counts. Only
    meaningful where ``rank < popcount(word)``.
    """
    pos = jnp.zeros(word.shape, jnp.uint32)
    rank = rank.astype(jnp.int32)
    for width in (16, 8, 4, 2, 1):
        low = lax.population_count((word >> pos) & jnp.uint32((1 << width) - 1))
        high = rank >= low.astype(jnp.int32)
        rank = jnp.where(high, rank - low.astype(jnp.int32), rank)
        pos = jnp.where(high, pos + jnp.uint32(width), pos)
    return pos.astype(jnp.int32)


def first_true_indices(mask: jnp.ndarray, k: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Indices of the first ``k`` True entries of each row, in order, without a sort.

    The mask is packed into 32-bit words (one fused reduction), the words'
    population counts are prefix-summed, each slot ``s`` finds the word that
    holds the row's ``s``-th True entry by counting the words that end before
    it, and the bit inside that word by a binary search of population counts.
    Work and memory are ``O(N / 32 * k)`` per row after the packing pass;
    ``lax.top_k`` over the whole row (the obvious way) sorts ``N`` keys per
    row, which at the paper's first PointNet++ level (6144 points x 3072
    centroids x batch 64) is most of a training step on a GPU.

    Args:
      mask: (..., N) bool.
      k: slots per row (static, >= 1).
    Returns:
      (idx, count): idx (..., k) int32, the index of the s-th True entry in
      slot s for s < count and 0 elsewhere; count (...,) int32, the number of
      True entries of the row (not capped at k).
    """
    n = mask.shape[-1]
    num_words = -(-n // _WORD)
    mask = jnp.pad(mask, [(0, 0)] * (mask.ndim - 1) + [(0, num_words * _WORD - n)])
    bits = mask.reshape(mask.shape[:-1] + (num_words, _WORD)).astype(jnp.uint32)
    words = jnp.sum(bits << jnp.arange(_WORD, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)
    counts = lax.population_count(words).astype(jnp.int32)  # (..., W)
    ends = lax.associative_scan(jnp.add, counts, axis=counts.ndim - 1)  # inclusive
    total = ends[..., -1]
    slots = jnp.arange(k, dtype=jnp.int32)
    # Word holding slot s: the number of words whose running count ends at or before s.
    word_of = jnp.sum(ends[..., None, :] <= slots[:, None], axis=-1, dtype=jnp.int32)
    word_of = jnp.minimum(word_of, num_words - 1)
    word = jnp.take_along_axis(words, word_of, axis=-1)
    before = jnp.take_along_axis(ends - counts, word_of, axis=-1)
    idx = word_of * _WORD + _select_bit(word, slots - before)
    found = slots < total[..., None]
    return jnp.where(found, idx, 0), total


def _ball_query_block(xyz, centers, center_idx, valid, radius_sq, nsample):
    """Ball query for one block of centres; see :func:`ball_query`.

    xyz (B, N, 3), centers (B, Mc, 3), center_idx (B, Mc) or None, valid (B, N).
    Returns (B, Mc, nsample) int32.
    """
    n = xyz.shape[1]
    d2 = squared_distances(xyz, centers)
    point_idx = jnp.arange(n, dtype=jnp.int32)
    in_ball = (d2 < radius_sq) & valid[:, None, :]
    slot = jnp.arange(nsample, dtype=jnp.int32)
    if center_idx is None:
        first, count = first_true_indices(in_ball, nsample)
        # An empty ball gives the nearest valid point (index 0 if none is valid).
        nearest = jnp.argmin(jnp.where(valid[:, None, :], d2, jnp.inf), axis=-1)
        fallback = jnp.where(count > 0, first[..., 0], nearest.astype(jnp.int32))
        return jnp.where(slot < count[..., None], first, fallback[..., None])

    center = center_idx[..., None].astype(jnp.int32)
    if nsample == 1:
        return center
    others = in_ball & (point_idx != center)
    rest, count = first_true_indices(others, nsample - 1)
    rest = jnp.where(slot[:-1] < count[..., None], rest, center)
    return jnp.concatenate([center, rest], axis=-1)


def _map_over_center_chunks(fn, centers, extras, chunk_size):
    """Apply ``fn(centers_chunk, *extras_chunks)`` to chunks of axis 1 sequentially.

    centers (B, M, ...), extras: arrays (B, M, ...) or None. M is padded to a
    multiple of ``chunk_size`` (padding rows are computed and dropped). Returns the
    (B, M, ...) concatenation.
    """
    batch, m = centers.shape[:2]
    num_chunks = -(-m // chunk_size)
    padded = num_chunks * chunk_size

    def split(x):
        if x is None:
            return None
        x = jnp.pad(x, [(0, 0), (0, padded - m)] + [(0, 0)] * (x.ndim - 2))
        x = x.reshape((batch, num_chunks, chunk_size) + x.shape[2:])
        return jnp.moveaxis(x, 1, 0)

    chunks = (split(centers),) + tuple(split(e) for e in extras)
    out = lax.map(lambda args: fn(*args), chunks)
    out = jnp.moveaxis(out, 0, 1)
    out = out.reshape((batch, padded) + out.shape[3:])
    return out[:, :m]


def ball_query(
    xyz: jnp.ndarray,
    centers: jnp.ndarray,
    radius: float,
    nsample: int,
    *,
    center_idx: jnp.ndarray | None = None,
    valid: jnp.ndarray | None = None,
    chunk_size: int | None = None,
) -> jnp.ndarray:
    """PointNet++ ball query: up to ``nsample`` neighbours within ``radius``.

    Without ``center_idx``: the first ``nsample`` points (in index order) with
    ``|p - c|^2 < radius^2``; missing slots repeat the first one found; if the ball
    is empty every slot holds the nearest point.

    With ``center_idx`` (the centres are ``xyz[b, center_idx[b, m]]``, e.g. FPS
    output): slot 0 is the centroid itself, then the other in-ball points in index
    order (the centroid excluded), padded with the centroid. The centroid is thus
    always included, even if ``nsample`` other points are closer in index order.

    Invalid points (``valid`` False) are never returned (except as fallback when a
    cloud has no valid point at all, or via ``center_idx``).

    Cost: distances, radius test and bit packing fuse into one pass over the
    (B, M, N) pairs that writes (B, M, N / 32) uint32 words; the neighbours are
    then read off the words (:func:`first_true_indices`), with no sort over N.
    ``chunk_size`` bounds the work arrays to blocks of centres processed in a
    sequential loop, for clouds where even the words do not fit.

    Args:
      xyz: (B, N, 3) points.
      centers: (B, M, 3) query centres.
      radius: ball radius (same units as ``xyz``).
      nsample: neighbours per centre (static).
      center_idx: optional (B, M) int indices of the centres in ``xyz``.
      valid: optional (B, N) bool.
      chunk_size: optional number of centres per block (static).
    Returns:
      (B, M, nsample) int32 indices into axis 1 of ``xyz``.
    """
    xyz, centers = jnp.asarray(xyz), jnp.asarray(centers)
    _check_points("xyz", xyz)
    _check_points("centers", centers)
    if centers.shape[0] != xyz.shape[0]:
        raise ValueError(
            f"centers: expected batch {xyz.shape[0]} like xyz, got {tuple(centers.shape)}"
        )
    _check_positive_int("nsample", nsample)
    if isinstance(radius, int | float) and not radius > 0:
        raise ValueError(f"radius: expected > 0, got {radius!r}")
    if center_idx is not None:
        center_idx = jnp.asarray(center_idx)
        if center_idx.shape != centers.shape[:2]:
            raise ValueError(
                f"center_idx: expected shape {centers.shape[:2]}, got {tuple(center_idx.shape)}"
            )
    valid = _check_valid(valid, xyz)
    radius_sq = jnp.asarray(radius, jnp.float32) ** 2

    def block(c, ci):
        return _ball_query_block(xyz, c, ci, valid, radius_sq, nsample)

    if chunk_size is None or chunk_size >= centers.shape[1]:
        return block(centers, center_idx)
    _check_positive_int("chunk_size", chunk_size)
    if center_idx is None:
        return _map_over_center_chunks(lambda c: block(c, None), centers, (), chunk_size)
    return _map_over_center_chunks(block, centers, (center_idx,), chunk_size)


def group_points(
    xyz: jnp.ndarray,
    features: jnp.ndarray | None,
    idx: jnp.ndarray,
    centers: jnp.ndarray,
    *,
    scale: float = 1.0,
) -> jnp.ndarray:
    """Gather neighbourhoods: centred (and scaled) xyz, then the features.

    Args:
      xyz: (B, N, 3).
      features: (B, N, C) or None.
      idx: (B, M, S) int neighbour indices (e.g. from :func:`ball_query`).
      centers: (B, M, 3).
      scale: the relative xyz is divided by it (PointNet++ uses the radius).
    Returns:
      (B, M, S, 3 + C): ``(xyz[idx] - center) / scale`` concatenated with
      ``features[idx]`` (C = 0 without features).
    """
    xyz, centers, idx = jnp.asarray(xyz), jnp.asarray(centers), jnp.asarray(idx)
    _check_points("xyz", xyz)
    _check_points("centers", centers)
    if idx.ndim != 3 or idx.shape[:2] != centers.shape[:2]:
        raise ValueError(f"idx: expected shape {centers.shape[:2]} + (S,), got {tuple(idx.shape)}")
    rel = (gather_points(xyz, idx) - centers[:, :, None, :]) / scale
    if features is None:
        return rel
    features = jnp.asarray(features)
    if features.ndim != 3 or features.shape[:2] != xyz.shape[:2]:
        raise ValueError(
            f"features: expected shape {xyz.shape[:2]} + (C,), got {tuple(features.shape)}"
        )
    return jnp.concatenate([rel, gather_points(features, idx).astype(rel.dtype)], axis=-1)


def knn(
    xyz: jnp.ndarray,
    centers: jnp.ndarray,
    k: int,
    *,
    valid: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Indices of the ``k`` nearest points to each centre, nearest first.

    Ties go to the lowest index (``lax.top_k`` semantics). Invalid points rank
    after every valid one. Memory: one (B, M, N) float array.

    Args:
      xyz: (B, N, 3).
      centers: (B, M, 3).
      k: neighbours per centre (static), ``k <= N``.
      valid: optional (B, N) bool.
    Returns:
      (B, M, k) int32.
    """
    xyz, centers = jnp.asarray(xyz), jnp.asarray(centers)
    _check_points("xyz", xyz)
    _check_points("centers", centers)
    _check_positive_int("k", k)
    if k > xyz.shape[1]:
        raise ValueError(f"k: expected <= N = {xyz.shape[1]}, got {k}")
    valid = _check_valid(valid, xyz)
    score = jnp.where(valid[:, None, :], -squared_distances(xyz, centers), _NEG)
    return lax.top_k(score, k)[1].astype(jnp.int32)
