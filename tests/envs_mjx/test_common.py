"""envs_mjx.tasks.common: the random placement of resting objects."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from envs_mjx import quaternions, scene
from envs_mjx.tasks import common


def _placements(nominal, xy_range, yaw_range, half_height, n=64):
    """(n, 7) qpos, (n, 2) layout origins, (n,) layout yaws from n keys."""
    config = ml_collections.ConfigDict({"workspace_offset": 0.03, "workspace_yaw": 0.2})

    def one(key):
        k_frame, k_xy, k_yaw = jax.random.split(key, 3)
        origin, yaw = common.layout_frame(k_frame, config)
        qpos = common.place_on_table(
            k_xy, k_yaw, origin, yaw, nominal, xy_range, yaw_range, half_height
        )
        return qpos, origin, yaw

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return jax.tree.map(np.asarray, jax.vmap(one)(keys))


def test_place_on_table_stays_in_its_ranges_in_the_layout_frame():
    nominal, (rx, ry), yaw_range, half = (0.05, -0.1), (0.04, 0.02), 0.4, 0.025
    qpos, origin, yaw = _placements(nominal, (rx, ry), yaw_range, half)
    assert qpos.shape == (64, 7) and qpos.dtype == np.float32
    np.testing.assert_allclose(qpos[:, 2], scene.TABLE_TOP_Z + half, atol=1e-6)
    local = np.asarray(common.rotate_xy(jnp.asarray(qpos[:, :2] - origin), -yaw)) - nominal
    assert np.all(np.abs(local[:, 0]) <= rx + 1e-5) and np.all(np.abs(local[:, 1]) <= ry + 1e-5)
    xyzw = quaternions.wxyz_to_xyzw(jnp.asarray(qpos[:, 3:]))
    rel_yaw = np.asarray(jax.vmap(quaternions.yaw_of_xyzw)(xyzw)) - yaw
    assert np.all(np.abs(rel_yaw) <= yaw_range + 1e-5)
    np.testing.assert_allclose(np.linalg.norm(qpos[:, 3:], axis=-1), 1.0, atol=1e-6)
    assert np.std(local[:, 0]) > 0.01 and np.std(rel_yaw) > 0.1  # it is random


def test_place_on_table_without_ranges_is_the_nominal_pose():
    qpos, origin, yaw = _placements((0.1, 0.2), (0.0, 0.0), 0.0, 0.05, n=4)
    want_xy = origin + np.asarray(common.rotate_xy(jnp.array([0.1, 0.2]), jnp.asarray(yaw)))
    np.testing.assert_allclose(qpos[:, :2], want_xy, atol=1e-6)
    np.testing.assert_allclose(qpos[:, 3:], quaternions.yaw_quat_wxyz(jnp.asarray(yaw)), atol=1e-6)
