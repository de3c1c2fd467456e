"""envs_mjx.quaternions: conventions, products, matrices, interpolation and yaw."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import quaternions as qt


def _unit(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _same_rotation(a, b, atol):
    """Unit quaternions a, b (..., 4) of the same convention describe the same rotation."""
    dot = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    np.testing.assert_allclose(dot, 1.0, atol=atol)


def test_convention_round_trips_are_exact():
    q = jnp.asarray(_unit(np.random.default_rng(0), 16), jnp.float32)
    np.testing.assert_array_equal(qt.xyzw_to_wxyz(qt.wxyz_to_xyzw(q)), q)
    np.testing.assert_array_equal(qt.wxyz_to_xyzw(qt.xyzw_to_wxyz(q)), q)
    # The scalar part moves between the ends.
    np.testing.assert_array_equal(qt.xyzw_to_wxyz(jnp.array([1.0, 2.0, 3.0, 4.0])), [4, 1, 2, 3])


def test_normalize_xyzw_gives_unit_quaternions_and_identity_for_zero():
    q = jnp.asarray(np.random.default_rng(1).normal(size=(8, 4)) * 3.0, jnp.float32)
    np.testing.assert_allclose(np.linalg.norm(qt.normalize_xyzw(q), axis=-1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(qt.normalize_xyzw(jnp.zeros((2, 4))), [[0, 0, 0, 1]] * 2)


def test_mul_by_conjugate_is_identity_in_both_conventions():
    q = jnp.asarray(_unit(np.random.default_rng(2), 16), jnp.float32)
    identity_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (16, 1))
    np.testing.assert_allclose(qt.quat_mul_wxyz(q, qt.quat_conj_wxyz(q)), identity_wxyz, atol=1e-6)
    np.testing.assert_allclose(qt.quat_mul_wxyz(qt.quat_conj_wxyz(q), q), identity_wxyz, atol=1e-6)
    q_xyzw = qt.wxyz_to_xyzw(q)
    conj_xyzw = qt.wxyz_to_xyzw(qt.quat_conj_wxyz(q))
    np.testing.assert_allclose(
        qt.quat_mul_xyzw(q_xyzw, conj_xyzw), np.tile([0.0, 0.0, 0.0, 1.0], (16, 1)), atol=1e-6
    )


def test_products_agree_across_conventions_and_with_matrices():
    rng = np.random.default_rng(3)
    a, b = (jnp.asarray(_unit(rng, 16), jnp.float32) for _ in range(2))
    ab_wxyz = qt.quat_mul_wxyz(a, b)
    ab_xyzw = qt.quat_mul_xyzw(qt.wxyz_to_xyzw(a), qt.wxyz_to_xyzw(b))
    np.testing.assert_allclose(qt.wxyz_to_xyzw(ab_wxyz), ab_xyzw, atol=1e-6)
    # R(a b) = R(a) R(b): the product composes rotations.
    to_mat = jax.vmap(qt.quat_to_mat_xyzw)
    lhs = to_mat(ab_xyzw)
    rhs = to_mat(qt.wxyz_to_xyzw(a)) @ to_mat(qt.wxyz_to_xyzw(b))
    np.testing.assert_allclose(lhs, rhs, atol=1e-5)


def test_quat_to_mat_xyzw_matches_mujoco():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        expected = np.zeros(9)
        mujoco.mju_quat2Mat(expected, np.array([q[3], q[0], q[1], q[2]]))  # MuJoCo is wxyz
        got = np.asarray(qt.quat_to_mat_xyzw(q))
        np.testing.assert_allclose(got, expected.reshape(3, 3), atol=1e-6)


def test_quat_to_mat_xyzw_np_normalises_and_matches_the_jax_version():
    q = _unit(np.random.default_rng(4), 8)
    want = np.asarray(jax.vmap(qt.quat_to_mat_xyzw)(jnp.asarray(q, jnp.float32)))
    np.testing.assert_allclose(qt.quat_to_mat_xyzw_np(2.5 * q), want, atol=1e-6)
    assert qt.quat_to_mat_xyzw_np(q.reshape(2, 4, 4)).shape == (2, 4, 3, 3)


def test_mat_to_quat_matches_mujoco():
    rng = np.random.default_rng(1)
    quats = rng.normal(size=(64, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    mats = np.zeros((64, 9))
    for i, q in enumerate(quats):
        mujoco.mju_quat2Mat(mats[i], q)
    got = np.asarray(qt.mat_to_quat_wxyz(jnp.asarray(mats.reshape(64, 3, 3), jnp.float32)))
    want = quats * np.sign(quats[:, :1])
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_matrix_quat_matrix_round_trip():
    # Include the branches of the largest-diagonal construction: half turns about each axis.
    q = np.concatenate([_unit(np.random.default_rng(5), 32), np.eye(4)], axis=0)  # xyzw
    mats = jax.vmap(qt.quat_to_mat_xyzw)(jnp.asarray(q, jnp.float32))
    q_wxyz = qt.mat_to_quat_wxyz(mats)
    assert np.all(np.asarray(q_wxyz)[:, 0] >= 0)
    back = jax.vmap(qt.quat_to_mat_xyzw)(qt.wxyz_to_xyzw(q_wxyz))
    np.testing.assert_allclose(back, mats, atol=1e-5)
    _same_rotation(qt.wxyz_to_xyzw(q_wxyz), q, atol=1e-5)


def test_z_axis_xyzw_is_the_third_matrix_column():
    q = jnp.asarray(_unit(np.random.default_rng(6), 8), jnp.float32)
    np.testing.assert_allclose(
        jax.vmap(qt.z_axis_xyzw)(q), jax.vmap(qt.quat_to_mat_xyzw)(q)[:, :, 2], atol=1e-6
    )


@pytest.mark.parametrize("nlerp", [qt.nlerp_wxyz, qt.nlerp_xyzw])
def test_nlerp_endpoints_unit_norm_and_shorter_arc(nlerp):
    rng = np.random.default_rng(7)
    q0, q1 = (jnp.asarray(_unit(rng, 16), jnp.float32) for _ in range(2))
    np.testing.assert_allclose(nlerp(q0, q1, jnp.zeros((16, 1))), q0, atol=1e-6)
    end = np.asarray(nlerp(q0, q1, jnp.ones((16, 1))))
    # The end is q1 or -q1 (the same rotation), whichever lies on q0's side.
    sign = np.sign(np.sum(np.asarray(q0) * np.asarray(q1), axis=-1, keepdims=True))
    np.testing.assert_allclose(end, sign * np.asarray(q1), atol=1e-6)
    mid = np.asarray(nlerp(q0, q1, jnp.full((16, 1), 0.3)))
    np.testing.assert_allclose(np.linalg.norm(mid, axis=-1), 1.0, atol=1e-6)
    assert np.all(np.sum(mid * np.asarray(q0), axis=-1) > 0)


def test_yaw_quaternions_agree_and_their_yaw_is_recovered():
    yaw = jnp.linspace(-3.1, 3.1, 25, dtype=jnp.float32)
    q_xyzw, q_wxyz = qt.yaw_quat_xyzw(yaw), qt.yaw_quat_wxyz(yaw)
    assert q_xyzw.shape == q_wxyz.shape == (25, 4)
    np.testing.assert_array_equal(qt.xyzw_to_wxyz(q_xyzw), q_wxyz)
    np.testing.assert_allclose(jax.vmap(qt.yaw_of_xyzw)(q_xyzw), yaw, atol=1e-5)
    for y in (-2.0, 0.0, 0.7):
        np.testing.assert_allclose(qt.yaw_quat_wxyz_tuple(y), qt.yaw_quat_wxyz(y), atol=1e-7)
    # A yaw rotation turns x to (cos, sin, 0) and keeps z.
    mats = jax.vmap(qt.quat_to_mat_xyzw)(q_xyzw)
    heading = np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], -1)
    np.testing.assert_allclose(mats[:, :, 0], heading, atol=1e-6)
    np.testing.assert_allclose(mats[:, :, 2], np.tile([0, 0, 1.0], (25, 1)), atol=1e-6)


def test_yaw_of_xyzw_is_the_heading_of_x_under_a_roll():
    # A roll about the body x axis after a yaw keeps the heading of x.
    tilt = jnp.array([jnp.sin(0.2), 0.0, 0.0, jnp.cos(0.2)])
    q = qt.quat_mul_xyzw(qt.yaw_quat_xyzw(jnp.float32(1.1)), tilt)
    np.testing.assert_allclose(qt.yaw_of_xyzw(q), 1.1, atol=1e-6)
