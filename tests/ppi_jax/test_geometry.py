"""Tests for ppi_jax.geometry: quaternion and pose maths (xyzw)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import geometry as geo

ATOL = 1e-5


def random_quats(seed: int, n: int) -> np.ndarray:
    """(n, 4) uniformly random unit quaternions, both signs of w present."""
    q = np.random.default_rng(seed).normal(size=(n, 4)).astype(np.float32)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_quat(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]]).astype(np.float32)


# Rotations that stress matrix_to_quat: identity, tiny angles, and 180-degree
# turns (trace = -1, w = 0) about each axis and about diagonals.
SPECIAL_QUATS = np.stack(
    [
        axis_angle_quat([1, 0, 0], 0.0),
        axis_angle_quat([0, 1, 1], 1e-4),
        axis_angle_quat([1, 0, 0], np.pi),
        axis_angle_quat([0, 1, 0], np.pi),
        axis_angle_quat([0, 0, 1], np.pi),
        axis_angle_quat([1, 1, 0], np.pi),
        axis_angle_quat([1, -1, 1], np.pi),
        axis_angle_quat([0, 1, -1], np.pi - 1e-3),
    ]
)


def test_quat_to_matrix_is_rotation_and_matches_rotate():
    q = jnp.asarray(random_quats(0, 64))
    rot = geo.quat_to_matrix(q)
    eye = np.broadcast_to(np.eye(3), rot.shape)
    np.testing.assert_allclose(rot @ jnp.swapaxes(rot, -1, -2), eye, atol=ATOL)
    np.testing.assert_allclose(jnp.linalg.det(rot), 1.0, atol=ATOL)
    v = jnp.asarray(np.random.default_rng(1).normal(size=(64, 3)).astype(np.float32))
    np.testing.assert_allclose(geo.quat_rotate(q, v), jnp.einsum("bij,bj->bi", rot, v), atol=ATOL)


def test_quat_rotate_matches_sandwich_product():
    q = jnp.asarray(random_quats(2, 16))
    v = jnp.asarray(np.random.default_rng(3).normal(size=(16, 3)).astype(np.float32))
    v_quat = jnp.concatenate([v, jnp.zeros((16, 1))], axis=-1)
    sandwich = geo.quat_multiply(geo.quat_multiply(q, v_quat), geo.quat_conjugate(q))
    np.testing.assert_allclose(sandwich[:, :3], geo.quat_rotate(q, v), atol=ATOL)
    np.testing.assert_allclose(sandwich[:, 3], 0.0, atol=ATOL)


def test_known_value_90_degrees_about_z():
    q = jnp.asarray(axis_angle_quat([0, 0, 1], np.pi / 2))
    expected = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(geo.quat_to_matrix(q), expected, atol=ATOL)
    np.testing.assert_allclose(geo.quat_rotate(q, jnp.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=ATOL)
    half = np.sqrt(0.5)
    np.testing.assert_allclose(geo.matrix_to_quat(jnp.asarray(expected)), [0, 0, half, half])


@pytest.mark.parametrize("which", ["random", "special"])
def test_matrix_quat_round_trip(which):
    q = random_quats(4, 128) if which == "random" else SPECIAL_QUATS
    q = jnp.asarray(q)
    back = geo.matrix_to_quat(geo.quat_to_matrix(q))
    # Same rotation, canonical sign, unit norm.
    np.testing.assert_allclose(back, geo.quat_canonical(q), atol=1e-4)
    assert np.all(np.asarray(back[:, 3]) >= 0.0)
    np.testing.assert_allclose(jnp.linalg.norm(back, axis=-1), 1.0, atol=ATOL)
    np.testing.assert_allclose(geo.quat_to_matrix(back), geo.quat_to_matrix(q), atol=1e-4)


def test_matrix_to_quat_gradient_is_finite_at_singular_rotations():
    rot = geo.quat_to_matrix(jnp.asarray(SPECIAL_QUATS))
    grad = jax.grad(lambda r: jnp.sum(geo.matrix_to_quat(r) * jnp.arange(4.0)))(rot)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_multiply_composes_rotations_and_conjugate_inverts():
    a, b = jnp.asarray(random_quats(5, 32)), jnp.asarray(random_quats(6, 32))
    np.testing.assert_allclose(
        geo.quat_to_matrix(geo.quat_multiply(a, b)),
        geo.quat_to_matrix(a) @ geo.quat_to_matrix(b),
        atol=ATOL,
    )
    ident = geo.quat_multiply(a, geo.quat_conjugate(a))
    np.testing.assert_allclose(ident, np.broadcast_to([0, 0, 0, 1.0], (32, 4)), atol=ATOL)


def test_normalize_scales_and_zero_gives_identity():
    q = jnp.asarray(random_quats(7, 8))
    np.testing.assert_allclose(geo.quat_normalize(3.5 * q), q, atol=ATOL)
    np.testing.assert_array_equal(geo.quat_normalize(jnp.zeros((2, 4))), [[0, 0, 0, 1.0]] * 2)
    grad = jax.grad(lambda x: geo.quat_normalize(x).sum())(jnp.zeros(4))
    assert np.all(np.isfinite(np.asarray(grad)))
    np.testing.assert_allclose(geo.quat_to_matrix(jnp.zeros(4)), np.eye(3))


def test_canonical_sign():
    q = jnp.asarray(random_quats(8, 64))
    c = geo.quat_canonical(q)
    assert np.all(np.asarray(c[:, 3]) >= 0.0)
    assert np.any(np.asarray(q[:, 3]) < 0.0)  # the test data does exercise the flip
    np.testing.assert_allclose(geo.quat_to_matrix(c), geo.quat_to_matrix(q), atol=ATOL)


def test_wxyz_conversions():
    q_xyzw = jnp.array([0.1, 0.2, 0.3, 0.9])
    q_wxyz = jnp.array([0.9, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(geo.quat_to_wxyz(q_xyzw), q_wxyz)
    np.testing.assert_array_equal(geo.quat_from_wxyz(q_wxyz), q_xyzw)
    q = jnp.asarray(random_quats(9, 8))
    np.testing.assert_array_equal(geo.quat_from_wxyz(geo.quat_to_wxyz(q)), q)


def test_pose_apply_inverse_round_trip_and_known_value():
    rng = np.random.default_rng(10)
    pos = jnp.asarray(rng.normal(size=(5, 3)).astype(np.float32))
    quat = jnp.asarray(random_quats(11, 5))
    points = jnp.asarray(rng.normal(size=(5, 7, 3)).astype(np.float32))
    world = geo.pose_apply(pos, quat, points)
    expected = np.einsum("bij,bnj->bni", geo.quat_to_matrix(quat), points) + pos[:, None]
    np.testing.assert_allclose(world, expected, atol=ATOL)
    np.testing.assert_allclose(geo.pose_inverse_apply(pos, quat, world), points, atol=ATOL)
    # 90 degrees about z, then shift by (1, 2, 3): x-axis point lands at (1, 3, 3).
    q = jnp.asarray(axis_angle_quat([0, 0, 1], np.pi / 2))
    out = geo.pose_apply(jnp.array([1.0, 2.0, 3.0]), q, jnp.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0]], atol=ATOL)


def test_pose_apply_broadcasts_single_pose_over_batch_of_points():
    quat = jnp.asarray(random_quats(12, 1)[0])
    pos = jnp.array([0.5, -0.2, 0.1])
    points = jnp.asarray(np.random.default_rng(13).normal(size=(2, 4, 3)).astype(np.float32))
    out = geo.pose_apply(pos, quat, points)
    assert out.shape == (2, 4, 3)
    np.testing.assert_allclose(out[1], geo.pose_apply(pos, quat, points[1]), atol=ATOL)


def test_angle_between_known_values_and_sign_invariance():
    a = jnp.asarray(random_quats(14, 32))
    angles = np.linspace(0.0, np.pi, 32)
    axes = np.random.default_rng(15).normal(size=(32, 3))
    delta = jnp.asarray(
        np.stack([axis_angle_quat(ax, t) for ax, t in zip(axes, angles, strict=True)])
    )
    b = geo.quat_multiply(a, delta)
    np.testing.assert_allclose(geo.quat_angle_between(a, b), angles, atol=1e-4)
    np.testing.assert_allclose(geo.quat_angle_between(-a, b), angles, atol=1e-4)
    np.testing.assert_allclose(geo.quat_angle_between(a, -b), angles, atol=1e-4)
    np.testing.assert_allclose(geo.quat_angle_between(b, a), angles, atol=1e-4)
    grad = jax.grad(lambda x: geo.quat_angle_between(x, x).sum())(a)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_slerp_endpoints_midpoint_and_broadcast():
    a, b = jnp.asarray(random_quats(16, 16)), jnp.asarray(random_quats(17, 16))
    full = geo.quat_angle_between(a, b)
    np.testing.assert_allclose(geo.quat_angle_between(geo.quat_slerp(a, b, 0.0), a), 0, atol=2e-3)
    np.testing.assert_allclose(geo.quat_angle_between(geo.quat_slerp(a, b, 1.0), b), 0, atol=2e-3)
    mid = geo.quat_slerp(a, b, 0.5)
    np.testing.assert_allclose(geo.quat_angle_between(a, mid), full / 2, atol=1e-4)
    np.testing.assert_allclose(geo.quat_angle_between(mid, b), full / 2, atol=1e-4)
    # t of shape (T, 1, 1) against quaternions of shape (16, 4) -> (T, 16, 4).
    t = jnp.linspace(0.0, 1.0, 5)[:, None, None]
    path = geo.quat_slerp(a, b, t)
    assert path.shape == (5, 16, 4)
    np.testing.assert_allclose(geo.quat_angle_between(a, path), t[..., 0] * full, atol=1e-4)
    with pytest.raises(ValueError, match="t: expected"):
        geo.quat_slerp(a, b, jnp.full((16,), 0.5))  # would broadcast to (16, 16, 4)
    # Nearly identical inputs take the lerp fallback and stay finite and unit.
    near = geo.quat_slerp(a, a, 0.3)
    np.testing.assert_allclose(near, a, atol=ATOL)


def test_jit_and_vmap_agree_with_eager():
    q = jnp.asarray(random_quats(18, 6))
    rot = jax.jit(jax.vmap(geo.quat_to_matrix))(q)
    np.testing.assert_allclose(rot, geo.quat_to_matrix(q), atol=ATOL)
    back = jax.jit(jax.vmap(geo.matrix_to_quat))(rot)
    np.testing.assert_allclose(back, geo.matrix_to_quat(rot), atol=ATOL)


@pytest.mark.parametrize(
    "fn, args",
    [
        (geo.quat_normalize, (jnp.zeros(3),)),
        (geo.quat_multiply, (jnp.zeros(4), jnp.zeros(3))),
        (geo.quat_rotate, (jnp.zeros(4), jnp.zeros(4))),
        (geo.matrix_to_quat, (jnp.zeros((3, 4)),)),
        (geo.pose_apply, (jnp.zeros(3), jnp.zeros(4), jnp.zeros(3))),
    ],
)
def test_bad_shapes_raise(fn, args):
    with pytest.raises(ValueError, match="expected shape"):
        fn(*args)
