"""Nearest-hit ray casting of many rays against MuJoCo's primitive geoms, written for XLA.

`cast_rays(m, d, origins, dirs)` returns what one `mjx.ray` per ray returns (distance
along the ray, hit geom id, -1 on a miss) for plane, sphere, capsule, ellipsoid and box
geoms, with the same rules for which geoms are seen: geom groups, and geoms whose
rgba (or material rgba) alpha is 0 are invisible; static geoms are seen.

Why not `jax.vmap(mjx.ray)`: that traces one ray's test against each geom and lets vmap
batch it, and its box test gathers face indices, which batched becomes gathers over
(rays x geoms) arrays. Here each geom type is one elementwise expression over a (P, G)
grid of rays x geoms (the box by the slab method, spheres and capsule caps by one
quadratic each) followed by a min over geoms, which XLA fuses into a few loops on CPU
and a few reduction kernels on GPU.

Shapes: P rays, G geoms of a type. Everything is jittable and `vmap`-able over `mjx.Data`.
Meshes are not handled (`supports(m)` says whether a model can use this caster).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
# Types this caster intersects, in mjx.ray's order (ties between geoms at exactly the same
# distance go to the first, as there).
HANDLED = (PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX)
# Types mjx.ray ignores too (never seen by either caster).
IGNORED = (CYLINDER, int(mujoco.mjtGeom.mjGEOM_HFIELD), int(mujoco.mjtGeom.mjGEOM_SDF))
_MINVAL = float(mujoco.mjMINVAL)
# Values of the cameras' (and envs' ``ray_caster``) caster option.
CASTERS = ("raycast", "mjx")


def supports(m: mjx.Model | mujoco.MjModel) -> bool:
    """True when every geom of ``m`` is a type this caster handles or mjx.ray ignores."""
    types = np.asarray(m.geom_type)
    return bool(np.all(np.isin(types, HANDLED + IGNORED)))


def _safe_div(num: jax.Array, den: jax.Array) -> jax.Array:
    """num / den with den == 0 replaced by MuJoCo's mjMINVAL (as mjx does)."""
    return num / (den + _MINVAL * (den == 0))


def _roots(
    a: jax.Array, b: jax.Array, c: jax.Array, inv_a: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Both roots of a x^2 + 2 b x + c = 0 with negative or missing ones set to inf.

    inv_a: 1 / a when the caller has it cheaper (a per ray rather than per ray and geom)."""
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    if inv_a is None:
        inv_a = _safe_div(1.0, a)
    x0, x1 = (-b - sq) * inv_a, (-b + sq) * inv_a
    none = det < _MINVAL
    x0 = jnp.where(none | (x0 < 0), jnp.inf, x0)
    x1 = jnp.where(none | (x1 < 0), jnp.inf, x1)
    return x0, x1


def _first(x0: jax.Array, x1: jax.Array) -> jax.Array:
    return jnp.where(jnp.isinf(x0), x1, x0)


def _dot(u: tuple, v: tuple) -> jax.Array:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _plane(size: jax.Array, p: tuple, v: tuple, vv: jax.Array, inv_vv: jax.Array) -> jax.Array:
    """Front-face (+z) hits inside the plane's rendered rectangle (size <= 0: infinite)."""
    x = -_safe_div(p[2], v[2])
    valid = (v[2] <= -_MINVAL) & (x >= 0)
    for i in (0, 1):
        valid &= (size[:, i] <= 0) | (jnp.abs(p[i] + x * v[i]) <= size[:, i])
    return jnp.where(valid, x, jnp.inf)


def _sphere(size: jax.Array, p: tuple, v: tuple, vv: jax.Array, inv_vv: jax.Array) -> jax.Array:
    r = size[:, 0]
    return _first(*_roots(vv, _dot(v, p), _dot(p, p) - r * r, inv_vv))


def _capsule(size: jax.Array, p: tuple, v: tuple, vv: jax.Array, inv_vv: jax.Array) -> jax.Array:
    """Round side between the flat ends, then the two hemispherical caps."""
    r, h = size[:, 0], size[:, 1]
    a = v[0] * v[0] + v[1] * v[1]
    b = v[0] * p[0] + v[1] * p[1]
    c = p[0] * p[0] + p[1] * p[1] - r * r
    x = _first(*_roots(a, b, c))
    x = jnp.where(jnp.abs(p[2] + x * v[2]) <= h, x, jnp.inf)
    for side in (1.0, -1.0):
        dz = p[2] - side * h
        dif = (p[0], p[1], dz)
        x0, x1 = _roots(vv, _dot(v, dif), _dot(dif, dif) - r * r, inv_vv)
        for root in (x0, x1):
            beyond = side * (p[2] + root * v[2]) >= h
            x = jnp.where(beyond & (root < x), root, x)
    return x


def _ellipsoid(size: jax.Array, p: tuple, v: tuple, vv: jax.Array, inv_vv: jax.Array) -> jax.Array:
    s = [_safe_div(1.0, size[:, i] * size[:, i]) for i in range(3)]
    a = sum(s[i] * v[i] * v[i] for i in range(3))
    b = sum(s[i] * v[i] * p[i] for i in range(3))
    c = sum(s[i] * p[i] * p[i] for i in range(3)) - 1.0
    return _first(*_roots(a, b, c))


def _box(size: jax.Array, p: tuple, v: tuple, vv: jax.Array, inv_vv: jax.Array) -> jax.Array:
    """Slab method: the entry distance, or the exit distance from inside the box."""
    near, far = -jnp.inf, jnp.inf
    for i in range(3):
        inv = _safe_div(1.0, v[i])
        t0 = (-size[:, i] - p[i]) * inv
        t1 = (size[:, i] - p[i]) * inv
        near = jnp.maximum(near, jnp.minimum(t0, t1))
        far = jnp.minimum(far, jnp.maximum(t0, t1))
    x = jnp.where(near >= 0, near, far)
    return jnp.where((far >= near) & (x >= 0), x, jnp.inf)


# Each test: (size (G, 3), p, v: 3 arrays (P, G) ray origin and direction in the geom frames,
# vv, inv_vv: (P, 1) |v|^2 and its inverse) -> (P, G) distance, inf on a miss.
_TESTS = {PLANE: _plane, SPHERE: _sphere, CAPSULE: _capsule, ELLIPSOID: _ellipsoid, BOX: _box}


def visible_geoms(m: mjx.Model | mujoco.MjModel, geomgroup: Sequence[int] = ()) -> np.ndarray:
    """Static (numpy) mask of the geoms a ray can hit by type and group (mjx.ray's rules)."""
    types = np.asarray(m.geom_type)
    mask = np.isin(types, HANDLED)
    if geomgroup:
        flags = np.asarray(geomgroup, bool)
        mask &= flags[np.clip(np.asarray(m.geom_group), 0, mujoco.mjNGROUP - 1)]
    return mask


def _alpha_visible(m: mjx.Model, ids: np.ndarray) -> jax.Array:
    """(G,) geoms of ``ids`` that are not fully transparent (mjx.ray's rgba rule)."""
    matid = jnp.asarray(m.geom_matid)[ids]
    geom_alpha = jnp.asarray(m.geom_rgba)[ids, 3]
    mat_alpha = jnp.asarray(m.mat_rgba)[jnp.maximum(matid, 0), 3]
    return ((matid != -1) | (geom_alpha != 0)) & ((matid == -1) | (mat_alpha != 0))


def _min_with_id(dist: jax.Array, ids: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """Row minimum of (P, G) ``dist`` and the geom id (from ``ids``, (G,)) where it is
    reached, the lowest id on ties, in one reduction (``dist`` need not be materialised)."""
    id_grid = jnp.broadcast_to(jnp.asarray(ids, jnp.int32), dist.shape)

    def combine(a, b):
        take_b = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
        return jnp.where(take_b, b[0], a[0]), jnp.where(take_b, b[1], a[1])

    init = (jnp.array(jnp.inf, dist.dtype), jnp.array(np.iinfo(np.int32).max, jnp.int32))
    return jax.lax.reduce((dist, id_grid), init, combine, (1,))


def _to_local(rot: jax.Array, pos: jax.Array, x: jax.Array, translate: bool) -> tuple:
    """Components of R^T (x - pos) (or R^T x) for every (ray, geom): 3 arrays (P, G).

    rot: (G, 3, 3) geom frames, pos: (G, 3), x: (P, 3). Written as broadcast products
    rather than a matmul so XLA fuses it into the intersection test that consumes it
    (no (P, G) intermediates in memory)."""
    xs = [x[:, j, None] for j in range(3)]  # (P, 1) each
    if translate:
        xs = [xs[j] - pos[None, :, j] for j in range(3)]
    return tuple(sum(xs[j] * rot[None, :, j, i] for j in range(3)) for i in range(3))


def cast_rays(
    m: mjx.Model,
    d: mjx.Data,
    origins: jax.Array,
    dirs: jax.Array,
    geomgroup: Sequence[int] = (),
) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of each ray, as ``jax.vmap(mjx.ray)`` would return it.

    Args:
      m: MJX model with only handled or ignored geom types (see `supports`).
      d: MJX data with geom poses computed (unbatched; vmap for batches).
      origins: (P, 3) world-frame ray origins.
      dirs: (P, 3) world-frame directions (need not be unit; distances are in units of
        the direction's length, as in mjx.ray).
      geomgroup: per-group visibility flags (static), empty = all groups.

    Returns:
      (depth (P,), geom_id (P,) int32): -1 and -1 on a miss.
    """
    if not supports(m):
        raise ValueError("cast_rays handles plane, sphere, capsule, ellipsoid and box geoms only")
    origins = jnp.asarray(origins, jnp.float32)
    dirs = jnp.asarray(dirs, jnp.float32)
    visible = visible_geoms(m, geomgroup)
    types = np.asarray(m.geom_type)
    # |v|^2 is the same in every geom frame: one per ray.
    vv = jnp.sum(dirs * dirs, axis=-1, keepdims=True)  # (P, 1)
    inv_vv = _safe_div(1.0, vv)
    best = jnp.full(origins.shape[:1], jnp.inf, jnp.float32)
    best_id = jnp.full(origins.shape[:1], -1, jnp.int32)
    for code in HANDLED:
        (ids,) = np.nonzero(visible & (types == code))
        if ids.size == 0:
            continue
        rot, pos = d.geom_xmat[ids], d.geom_xpos[ids]
        p = _to_local(rot, pos, origins, translate=True)
        v = _to_local(rot, pos, dirs, translate=False)
        dist = _TESTS[code](m.geom_size[ids], p, v, vv, inv_vv)  # (P, G)
        dist = jnp.where(_alpha_visible(m, ids)[None, :], dist, jnp.inf)
        nearest, nearest_id = _min_with_id(dist, ids)
        closer = nearest < best  # strict: an earlier type wins ties, as in mjx.ray
        best = jnp.where(closer, nearest, best)
        best_id = jnp.where(closer, nearest_id, best_id)
    miss = jnp.isinf(best)
    return jnp.where(miss, -1.0, best), jnp.where(miss, -1, best_id)
