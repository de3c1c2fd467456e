"""The observation contract: one frame of an env (or a robot) -> the policy's inputs.

Training batches (``ppi_jax.data``, on host arrays) and closed-loop inference
(``experiments/policy_adapter.py``, inside jit) both build the policy input with
these functions, so the two cannot drift apart. The deterministic functions are
written once against an array module ``xp``: ``jax.numpy`` (the default; inside jit or
on any array) or ``numpy`` (host batches, without a device round trip per call), with
bit-identical results (tests). Leading batch axes ``...`` are allowed where shown.

Observation of one frame (keys as in a demonstration store's ``data/`` and an envs_mjx
``state.obs``; the instruction is ``state.info["instruction"]`` or ``meta/instruction``):
  points       (..., N, 3) float32  world xyz
  colors       (..., N, 3)          float32 in [0, 1] (an env) or uint8 0..255 (a store:
                                    :func:`quantize_colors` of the former)
  segment      (..., N)    int      entity ids (below); for query points, not an input
  proprio      (..., 2, 8) float32  hand poses ``[xyz, qxyzw, open]``, left arm first
  instruction  (...,)      int      index into the task's instructions

Policy inputs (``policy.OBS_KEYS``):
  points, features  (..., k, 3)   k = ``model.num_points`` points drawn from those inside
                                  the crop box; features are the 8-bit colours / 255
  proprio           (..., 2, 8)   as observed
  query_points      (..., Nq, 3)  points of the tracked object in the episode's FIRST frame
  lang              (..., Dl)     one-hot instruction, zero-padded to ``model.lang_dim``

Segment ids: ``SEGMENT_BACKGROUND`` 0, ``SEGMENT_LEFT_ARM`` 1, ``SEGMENT_RIGHT_ARM`` 2
and ``OBJECT_SEGMENT_OFFSET + i`` for object ``i``. This is the store format: envs_mjx
writes it (``envs_mjx.scene.OBJECT_SEGMENT_OFFSET``, equal by test), and a robot's
data must follow it.

Which points are drawn is random. Both draws follow one rule per kind, with a
``jax.random`` key inside jit and a seeded numpy generator for host batches (stored
training results depend on that generator's stream):
- cloud points (:func:`sample_points`, :func:`sample_points_host`): with V candidates,
  a uniformly random k-subset when V >= k; otherwise every candidate once and the other
  slots drawn uniformly from them; index 0 everywhere when V == 0;
- query points (:func:`sample_queries`, :func:`sample_queries_host`): a uniformly random
  Nq-subset when V >= Nq; otherwise Nq independent uniform draws from the candidates
  (``Generator.choice`` with replacement); index 0 everywhere when V == 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ppi_jax import pointcloud

SEGMENT_BACKGROUND = 0
SEGMENT_LEFT_ARM = 1
SEGMENT_RIGHT_ARM = 2
OBJECT_SEGMENT_OFFSET = 3

# Feature of each colour byte, divided on the host: XLA turns x / 255 into a product with
# the reciprocal, which is one float32 ulp off for 126 of the 256 bytes.
_FEATURE_OF_BYTE = np.arange(256, dtype=np.float32) / np.float32(255.0)


def object_segment_id(tracked_object: int) -> int:
    """Segment id of object ``tracked_object`` (a Python int, static)."""
    tracked_object = int(tracked_object)
    if tracked_object < 0:
        raise ValueError(f"tracked_object must be >= 0, got {tracked_object}")
    return OBJECT_SEGMENT_OFFSET + tracked_object


def crop_mask(points, crop=None, *, xp=jnp):
    """(..., N, 3) float32 -> (..., N) bool: inside the closed box ``crop``; all if None.

    ``crop = (lo, hi)``, (3,) corners each (``data.input_crop``), compared in float32.
    """
    points = xp.asarray(points)
    if crop is None:
        return xp.ones(points.shape[:-1], bool)
    lo, hi = (xp.asarray(c, xp.float32) for c in crop)
    return pointcloud.crop_mask(points, lo, hi, xp=xp)


def quantize_colors(colors, *, xp=jnp):
    """(..., 3) colours in [0, 1] -> uint8 ``round(clip(c, 0, 1) * 255)`` in float32.

    uint8 colours (a store's) pass as they are.
    """
    colors = xp.asarray(colors)
    if colors.dtype == np.uint8:
        return colors
    scaled = xp.clip(colors.astype(xp.float32), 0.0, 1.0) * np.float32(255.0)
    return xp.round(scaled).astype(xp.uint8)


def color_features(colors, *, xp=jnp):
    """(..., 3) colours (uint8, or floats in [0, 1]) -> (..., 3) float32 ``byte / 255``."""
    return xp.asarray(_FEATURE_OF_BYTE)[quantize_colors(colors, xp=xp).astype(xp.int32)]


def instruction_one_hot(instruction, lang_dim: int, *, xp=jnp):
    """(...,) int ids -> (..., lang_dim) float32 one-hot (all zeros for an id out of range)."""
    ids = xp.asarray(instruction)[..., None]
    return (ids == xp.arange(int(lang_dim), dtype=ids.dtype)).astype(xp.float32)


def query_candidates(segment, tracked_object: int, *, xp=jnp):
    """(..., N) segment ids -> (..., N) bool: the points of object ``tracked_object``."""
    return xp.asarray(segment) == object_segment_id(tracked_object)


def gather(x, idx, *, xp=jnp):
    """(..., N, C), (..., k) int -> (..., k, C): the rows ``idx`` of every cloud."""
    return xp.take_along_axis(xp.asarray(x), xp.asarray(idx)[..., None], axis=-2)


def sample_points(key: jax.Array, valid, num: int) -> jax.Array:
    """(N,) bool candidates -> (num,) int32 indices (module docstring: cloud points)."""
    return pointcloud.sample_valid(key, valid, num)


def sample_points_host(rng: np.random.Generator, valid: np.ndarray, num: int) -> np.ndarray:
    """(B, N) bool candidates -> (B, num) int indices drawn with ``rng`` (rule of sample_points).

    A row's random subset is the ``num`` largest of its candidates' uniform scores
    (``rng.random((B, N))``); a row with fewer candidates refills its other slots with
    ``rng.choice``.
    """
    valid = np.asarray(valid, bool)
    b, n = valid.shape
    if num == n and valid.all():
        return np.broadcast_to(np.arange(n), (b, n))
    scores = np.where(valid, rng.random((b, n)), -1.0)
    idx = np.argpartition(-scores, num - 1, axis=1)[:, :num]
    short = np.flatnonzero(valid.sum(1) < num)
    for row in short:  # rare: fewer valid points than wanted
        choices = np.flatnonzero(valid[row])
        if choices.size == 0:
            idx[row] = 0
            continue
        slots = ~valid[row, idx[row]]
        idx[row, slots] = rng.choice(choices, size=int(slots.sum()))
    return idx


def sample_queries(key: jax.Array, candidates, num: int) -> jax.Array:
    """(N,) bool candidates -> (num,) int32 indices (module docstring: query points)."""
    candidates = jnp.asarray(candidates, bool)
    if candidates.ndim != 1:
        raise ValueError(f"candidates: expected shape (N,), got {tuple(candidates.shape)}")
    n = candidates.shape[0]
    perm_key, draw_key = jax.random.split(key)
    scores = jnp.where(candidates, jax.random.uniform(perm_key, (n,)), -1.0)
    k = min(int(num), n)
    _, perm = lax.top_k(scores, k)  # the candidates first, in random order
    count = jnp.sum(candidates, dtype=jnp.int32)
    slot = jnp.arange(num, dtype=jnp.int32)
    # Fewer candidates than slots: every slot an independent uniform pick among them.
    pick = jnp.floor(jax.random.uniform(draw_key, (num,)) * count).astype(jnp.int32)
    pick = jnp.clip(pick, 0, jnp.maximum(count - 1, 0))
    src = jnp.where(count >= num, slot, pick)
    idx = perm[jnp.minimum(src, k - 1)].astype(jnp.int32)
    return jnp.where(count > 0, idx, jnp.zeros_like(idx))


def sample_queries_host(rng: np.random.Generator, candidates: np.ndarray, num: int) -> np.ndarray:
    """(N,) bool candidates -> (num,) int indices drawn with ``rng`` (rule of sample_queries).

    ``rng.choice`` of the candidates' indices, with replacement when fewer than ``num``.
    Raises ValueError when there is no candidate (the object is not visible).
    """
    idx = np.flatnonzero(np.asarray(candidates))
    if idx.size == 0:
        raise ValueError("no candidate point: the tracked object is not visible")
    return rng.choice(idx, size=num, replace=idx.size < num)


def policy_inputs(obs: dict, idx, query_points, lang_dim: int, *, xp=jnp) -> dict:
    """The policy's inputs from an observation and the drawn point indices.

    Args:
      obs: ``points (..., N, 3)``, ``colors (..., N, 3)``, ``proprio (..., 2, 8)``,
        ``instruction (...,)`` (module docstring).
      idx: (..., k) indices of the points to use (``sample_points*`` of ``crop_mask``).
      query_points: (..., Nq, 3) the episode's query points (``first_frame_queries``).
      lang_dim: width of the one-hot instruction.
      xp: ``jax.numpy`` or ``numpy`` (module docstring).
    Returns:
      ``points, features (..., k, 3)``, ``proprio (..., 2, 8)``, ``query_points
      (..., Nq, 3)``, ``lang (..., lang_dim)``.
    """
    return {
        "points": gather(obs["points"], idx, xp=xp),
        "features": color_features(gather(obs["colors"], idx, xp=xp), xp=xp),
        "proprio": xp.asarray(obs["proprio"]),
        "query_points": xp.asarray(query_points),
        "lang": instruction_one_hot(obs["instruction"], lang_dim, xp=xp),
    }


def first_frame_queries(key: jax.Array, obs: dict, tracked_object: int, num: int) -> jax.Array:
    """(num, 3) query points of one frame: points of the tracked object (``sample_queries``).

    ``obs``: ``points (N, 3)``, ``segment (N,)`` of the episode's first frame.
    """
    candidates = query_candidates(obs["segment"], tracked_object)
    return jnp.asarray(obs["points"])[sample_queries(key, candidates, num)]


def observe(key: jax.Array, obs: dict, query_points, *, num_points: int, lang_dim: int,
            crop=None) -> dict:  # fmt: skip
    """One frame -> its policy inputs (no batch axis): crop, draw ``num_points``, gather.

    ``obs`` as in :func:`policy_inputs` without batch axes, ``query_points (Nq, 3)``;
    ``crop``: the training crop box ``(lo, hi)`` (``data.input_crop``) or None. The
    points are drawn with ``sample_points(key, crop_mask(points, crop), num_points)``.
    """
    n = obs["points"].shape[-2]
    if num_points > n:
        raise ValueError(f"the observation has {n} points; num_points={num_points} needs more")
    idx = sample_points(key, crop_mask(obs["points"], crop), num_points)
    return policy_inputs(obs, idx, query_points, lang_dim)
