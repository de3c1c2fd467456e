"""Quaternion and rigid-pose maths.

Conventions (used everywhere in ppi_jax):
  * quaternions are ``xyzw`` (scalar last), Hamilton product, and rotate vectors
    actively: ``v' = q v q*``;
  * a pose is ``(pos, quat)`` mapping local points to world points,
    ``world = R(quat) @ local + pos``;
  * MuJoCo stores quaternions as ``wxyz``; convert at the boundary with
    :func:`quat_from_wxyz` / :func:`quat_to_wxyz`.

All functions broadcast over leading axes, are jittable and ``vmap``-able, and
avoid Python control flow on values (branches are ``jnp.where``), so gradients
stay finite at the usual singular points (zero quaternion, identity rotation).
"""

import jax.numpy as jnp

# Below this norm a quaternion is treated as zero (no defined rotation).
_NORM_EPS = 1e-12
# Below this sin(angle) slerp falls back to normalised lerp (angle ~ 0).
_SLERP_EPS = 1e-6


def _check_last_dim(name: str, x: jnp.ndarray, size: int) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name}: expected shape (..., {size}), got {tuple(x.shape)}")


def _safe_norm(x: jnp.ndarray, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """Euclidean norm whose gradient is 0 (not NaN) at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    positive = sq > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def identity_quat(shape: tuple[int, ...] = (), dtype=jnp.float32) -> jnp.ndarray:
    """The identity rotation ``[0, 0, 0, 1]`` broadcast to ``shape + (4,)``."""
    return jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype), tuple(shape) + (4,))


def quat_normalize(q: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion in the direction of ``q``.

    Args:
      q: (..., 4) xyzw, any norm.
    Returns:
      (..., 4) unit quaternion; the identity ``[0, 0, 0, 1]`` where ``|q|`` ~ 0.
    """
    q = jnp.asarray(q)
    _check_last_dim("q", q, 4)
    norm = _safe_norm(q, keepdims=True)
    is_zero = norm < _NORM_EPS
    unit = q / jnp.where(is_zero, 1.0, norm)
    return jnp.where(is_zero, identity_quat(q.shape[:-1], q.dtype), unit)


def quat_multiply(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``).

    Args:
      a, b: (..., 4) xyzw, broadcastable.
    Returns:
      (..., 4) xyzw.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    _check_last_dim("a", a, 4)
    _check_last_dim("b", b, 4)
    ax, ay, az, aw = jnp.moveaxis(a, -1, 0)
    bx, by, bz, bw = jnp.moveaxis(b, -1, 0)
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    w = aw * bw - ax * bx - ay * by - az * bz
    return jnp.stack([x, y, z, w], axis=-1)


def quat_conjugate(q: jnp.ndarray) -> jnp.ndarray:
    """Conjugate ``[-x, -y, -z, w]``; the inverse rotation for unit ``q``. q: (..., 4)."""
    q = jnp.asarray(q)
    _check_last_dim("q", q, 4)
    return q * jnp.array([-1.0, -1.0, -1.0, 1.0], q.dtype)


def quat_rotate(q: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """Rotate vectors by unit quaternions, ``q v q*``.

    Uses ``v' = v + 2 w (u x v) + 2 u x (u x v)`` with ``u = q.xyz``, which needs no
    matrix and no quaternion products.

    Args:
      q: (..., 4) unit xyzw.
      v: (..., 3), broadcastable with ``q[..., :3]``.
    Returns:
      (..., 3) rotated vectors.
    """
    q, v = jnp.asarray(q), jnp.asarray(v)
    _check_last_dim("q", q, 4)
    _check_last_dim("v", v, 3)
    u, w = q[..., :3], q[..., 3:]
    uv = jnp.cross(u, v)
    return v + 2.0 * (w * uv + jnp.cross(u, uv))


def quat_to_matrix(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix of a quaternion.

    The formula is scaled by ``2 / |q|^2`` so non-unit inputs give the rotation of
    their direction (a zero quaternion gives the identity).

    Args:
      q: (..., 4) xyzw.
    Returns:
      (..., 3, 3) with ``R @ v == quat_rotate(q, v)``.
    """
    q = jnp.asarray(q)
    _check_last_dim("q", q, 4)
    x, y, z, w = jnp.moveaxis(q, -1, 0)
    sq = x * x + y * y + z * z + w * w
    s = jnp.where(sq > _NORM_EPS, 2.0 / jnp.where(sq > _NORM_EPS, sq, 1.0), 0.0)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    rows = [
        [1.0 - (yy + zz), xy - wz, xz + wy],
        [xy + wz, 1.0 - (xx + zz), yz - wx],
        [xz - wy, yz + wx, 1.0 - (xx + yy)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(rot: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion of a rotation matrix, with ``w >= 0``.

    Shepperd's method without branches: all four candidate solutions (each
    dividing by one of ``4w, 4x, 4y, 4z``) are computed and the one with the
    largest divisor is kept via ``jnp.where``. The largest of the four squared
    components is at least 1/4, so the kept candidate never divides by a small
    number, whatever the rotation angle.

    Args:
      rot: (..., 3, 3) rotation matrix.
    Returns:
      (..., 4) xyzw, canonical sign (``w >= 0``).
    """
    rot = jnp.asarray(rot)
    if rot.ndim < 2 or rot.shape[-2:] != (3, 3):
        raise ValueError(f"rot: expected shape (..., 3, 3), got {tuple(rot.shape)}")
    r00, r01, r02 = rot[..., 0, 0], rot[..., 0, 1], rot[..., 0, 2]
    r10, r11, r12 = rot[..., 1, 0], rot[..., 1, 1], rot[..., 1, 2]
    r20, r21, r22 = rot[..., 2, 0], rot[..., 2, 1], rot[..., 2, 2]
    # 4 * (component)^2 for w, x, y, z.
    t_w = 1.0 + r00 + r11 + r22
    t_x = 1.0 + r00 - r11 - r22
    t_y = 1.0 - r00 + r11 - r22
    t_z = 1.0 - r00 - r11 + r22
    # Each candidate is (x, y, z, w) scaled by 4 * (pivot component); normalising
    # removes that scale, so no square root of the pivot is needed.
    cand_w = jnp.stack([r21 - r12, r02 - r20, r10 - r01, t_w], axis=-1)
    cand_x = jnp.stack([t_x, r01 + r10, r02 + r20, r21 - r12], axis=-1)
    cand_y = jnp.stack([r01 + r10, t_y, r12 + r21, r02 - r20], axis=-1)
    cand_z = jnp.stack([r02 + r20, r12 + r21, t_z, r10 - r01], axis=-1)
    pivots = jnp.stack([t_w, t_x, t_y, t_z], axis=-1)
    best = jnp.argmax(pivots, axis=-1)[..., None]
    q = jnp.where(
        best == 0, cand_w, jnp.where(best == 1, cand_x, jnp.where(best == 2, cand_y, cand_z))
    )
    return quat_canonical(quat_normalize(q))


def quat_canonical(q: jnp.ndarray) -> jnp.ndarray:
    """Flip the sign of ``q`` where ``w < 0`` (q and -q are the same rotation). q: (..., 4)."""
    q = jnp.asarray(q)
    _check_last_dim("q", q, 4)
    return jnp.where(q[..., 3:] < 0.0, -q, q)


def quat_slerp(a: jnp.ndarray, b: jnp.ndarray, t) -> jnp.ndarray:
    """Spherical linear interpolation along the shorter arc.

    ``b`` is sign-flipped when ``<a, b> < 0`` so the path is the short one; near
    ``a == +-b`` the formula degenerates (sin -> 0) and normalised lerp is used.

    Args:
      a, b: (..., 4) unit xyzw.
      t: scalar, or (..., 1) broadcastable with ``a`` (the trailing 1 stands for
        the quaternion axis, as for lerping positions ``(1 - t) p0 + t p1``); 0
        gives ``a``, 1 gives ``b`` (up to sign).
    Returns:
      (..., 4) unit xyzw, the broadcast shape of ``a``, ``b`` and ``t``.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    _check_last_dim("a", a, 4)
    _check_last_dim("b", b, 4)
    t = jnp.asarray(t, dtype=a.dtype)
    # A (B,) t against (B, 4) quaternions would silently broadcast to (B, B, 4).
    if t.ndim > 0 and t.shape[-1] != 1:
        raise ValueError(
            f"t: expected a scalar or shape (..., 1) broadcastable with a {tuple(a.shape)}, "
            f"got {tuple(t.shape)}"
        )
    dot = jnp.sum(a * b, axis=-1, keepdims=True)
    b = jnp.where(dot < 0.0, -b, b)
    dot = jnp.clip(jnp.abs(dot), 0.0, 1.0)
    theta = jnp.arccos(dot)
    sin_theta = jnp.sin(theta)
    small = sin_theta < _SLERP_EPS
    safe_sin = jnp.where(small, 1.0, sin_theta)
    wa = jnp.where(small, 1.0 - t, jnp.sin((1.0 - t) * theta) / safe_sin)
    wb = jnp.where(small, t, jnp.sin(t * theta) / safe_sin)
    return quat_normalize(wa * a + wb * b)


def quat_from_wxyz(q: jnp.ndarray) -> jnp.ndarray:
    """MuJoCo ``wxyz`` -> ``xyzw``. q: (..., 4)."""
    q = jnp.asarray(q)
    _check_last_dim("q", q, 4)
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_to_wxyz(q: jnp.ndarray) -> jnp.ndarray:
    """``xyzw`` -> MuJoCo ``wxyz``. q: (..., 4)."""
    q = jnp.asarray(q)
    _check_last_dim("q", q, 4)
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def _check_pose_args(pos: jnp.ndarray, quat: jnp.ndarray, points: jnp.ndarray) -> None:
    _check_last_dim("pos", pos, 3)
    _check_last_dim("quat", quat, 4)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (..., N, 3), got {tuple(points.shape)}")


def pose_apply(pos: jnp.ndarray, quat: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """Map local points to the world: ``R(quat) p + pos``.

    Args:
      pos: (..., 3) translation.
      quat: (..., 4) xyzw rotation.
      points: (..., N, 3); leading axes broadcast with those of ``pos`` / ``quat``.
    Returns:
      (..., N, 3) transformed points.
    """
    pos, quat, points = jnp.asarray(pos), jnp.asarray(quat), jnp.asarray(points)
    _check_pose_args(pos, quat, points)
    rot = quat_to_matrix(quat)
    # Row vectors: p @ R^T == (R p^T)^T; matmul broadcasts the leading axes.
    return jnp.matmul(points, jnp.swapaxes(rot, -1, -2)) + pos[..., None, :]


def pose_inverse_apply(pos: jnp.ndarray, quat: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """Map world points into the pose's local frame: ``R(quat)^T (p - pos)``.

    Args:
      pos: (..., 3), quat: (..., 4), points: (..., N, 3) as in :func:`pose_apply`.
    Returns:
      (..., N, 3) local points; ``pose_inverse_apply(pos, q, pose_apply(pos, q, p)) == p``.
    """
    pos, quat, points = jnp.asarray(pos), jnp.asarray(quat), jnp.asarray(points)
    _check_pose_args(pos, quat, points)
    rot = quat_to_matrix(quat)
    # Row vectors: (p - t) @ R == (R^T (p - t)^T)^T.
    return jnp.matmul(points - pos[..., None, :], rot)


def quat_angle_between(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Angle in radians, in [0, pi], of the rotation taking ``a`` to ``b``.

    Computed as ``2 atan2(|vec(r)|, |w(r)|)`` with ``r = a* b``: invariant to the sign
    of either input and accurate for small angles (unlike ``2 acos(|<a, b>|)``).

    Args:
      a, b: (..., 4) unit xyzw, broadcastable.
    Returns:
      (...) angles.
    """
    rel = quat_multiply(quat_conjugate(a), b)
    return 2.0 * jnp.arctan2(_safe_norm(rel[..., :3]), jnp.abs(rel[..., 3]))
