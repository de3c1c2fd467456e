"""Quaternion helpers of the benchmark, in both of its conventions.

Two conventions meet in envs_mjx, and every function names the one it reads or writes:

* ``wxyz``: MuJoCo's (``qpos`` of free joints, ``xquat``, ``mocap_quat``, ``MjSpec``);
* ``xyzw``: the benchmark's interface (actions, proprioception, ``info["object_pose"]``).

All are Hamilton quaternions of active rotations (a body's orientation in the world frame);
``q`` and ``-q`` are the same rotation. Functions take jax arrays unless their name ends in
``_np`` (numpy) or ``_tuple`` (Python floats, for model building).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

# ---------------------------------------------------------------------------------------------
# Conventions.


def xyzw_to_wxyz(q: jax.Array) -> jax.Array:
    """(..., 4) xyzw -> (..., 4) wxyz."""
    return jnp.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: jax.Array) -> jax.Array:
    """(..., 4) wxyz -> (..., 4) xyzw."""
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def normalize_xyzw(q: jax.Array) -> jax.Array:
    """(..., 4) unit quaternion (xyzw); an all-zero input becomes the identity (0, 0, 0, 1)."""
    norm = jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(norm > 1e-8, q / jnp.maximum(norm, 1e-8), jnp.zeros_like(q).at[..., -1].set(1))


# ---------------------------------------------------------------------------------------------
# Products and interpolation.


def quat_mul_wxyz(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of wxyz quaternions, (..., 4) x (..., 4) -> (..., 4)."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_mul_xyzw(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of xyzw quaternions, (..., 4) x (..., 4) -> (..., 4)."""
    ax, ay, az, aw = jnp.moveaxis(a, -1, 0)
    bx, by, bz, bw = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj_wxyz(q: jax.Array) -> jax.Array:
    """Conjugate (inverse of a unit quaternion), wxyz, (..., 4) -> (..., 4)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _nlerp(q0: jax.Array, q1: jax.Array, t: jax.Array, min_norm: float | None) -> jax.Array:
    """Normalised lerp along the shorter arc; the norm is floored at ``min_norm`` if given."""
    q1 = jnp.where(jnp.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    q = (1.0 - t) * q0 + t * q1
    norm = jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q / (norm if min_norm is None else jnp.maximum(norm, min_norm))


def nlerp_wxyz(q0: jax.Array, q1: jax.Array, t: jax.Array) -> jax.Array:
    """Normalised linear interpolation of wxyz quaternions (..., 4) along the shorter arc.

    ``t`` in [0, 1] broadcasts against (..., 1). The norm is floored at 1e-9, so opposite
    inputs (which the sign flip rules out for unit quaternions) give no NaN.
    """
    return _nlerp(q0, q1, t, 1e-9)


def nlerp_xyzw(q0: jax.Array, q1: jax.Array, t: jax.Array) -> jax.Array:
    """Normalised linear interpolation of unit xyzw quaternions (..., 4) along the shorter arc.

    ``t`` in [0, 1] broadcasts against (..., 1); no floor on the norm (unit inputs never
    interpolate through zero after the sign flip).
    """
    return _nlerp(q0, q1, t, None)


# ---------------------------------------------------------------------------------------------
# Rotation matrices and axes.


def mat_to_quat_wxyz(mat: jax.Array) -> jax.Array:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) wxyz, w >= 0.

    Uses the branch-free "largest diagonal" construction: all four candidate quaternions are
    formed and the best-conditioned one is selected, so it is exact for every rotation.
    """
    m00, m11, m22 = mat[..., 0, 0], mat[..., 1, 1], mat[..., 2, 2]
    m01, m02, m10 = mat[..., 0, 1], mat[..., 0, 2], mat[..., 1, 0]
    m12, m20, m21 = mat[..., 1, 2], mat[..., 2, 0], mat[..., 2, 1]
    cands = jnp.stack(
        [
            jnp.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    traces = jnp.stack([m00 + m11 + m22, m00, m11, m22], -1)
    best = jnp.argmax(traces, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_mat_xyzw(quat_xyzw: jax.Array) -> jax.Array:
    """(3, 3) rotation matrix of a unit xyzw quaternion (4,)."""
    x, y, z, w = quat_xyzw
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_to_mat_xyzw_np(quat) -> np.ndarray:
    """(..., 4) xyzw quaternions (need not be unit) -> (..., 3, 3) float64 rotations (numpy).

    The columns are the rotated frame's axes in world coordinates.
    """
    q = np.asarray(quat, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1),
            np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1),
            np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-1,
    )


def z_axis_xyzw(quat_xyzw: jax.Array) -> jax.Array:
    """World direction (3,) of a body's local z axis from its unit xyzw quaternion (4,)."""
    x, y, z, w = quat_xyzw
    return jnp.stack([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])


# ---------------------------------------------------------------------------------------------
# Yaw (rotation about world z).


def yaw_quat_wxyz(yaw: jax.Array) -> jax.Array:
    """(..., 4) wxyz rotation by ``yaw`` (...) about world z (MuJoCo qpos convention)."""
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], axis=-1)


def yaw_quat_xyzw(yaw: jax.Array) -> jax.Array:
    """(..., 4) xyzw rotation by ``yaw`` (...) about world z (the action convention)."""
    return jnp.stack([0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2), jnp.cos(yaw / 2)], axis=-1)


def yaw_quat_wxyz_tuple(yaw: float) -> tuple[float, float, float, float]:
    """wxyz quaternion of a rotation by ``yaw`` about world z, as Python floats (MjSpec)."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def yaw_of_xyzw(quat_xyzw: jax.Array) -> jax.Array:
    """() heading of a body's x axis about world z, from its xyzw quaternion (4,)."""
    x, y, z, w = quat_xyzw
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
