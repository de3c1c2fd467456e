"""envs_mjx.tasks.common geometry helpers against MuJoCo's own conversions."""

import mujoco
import numpy as np

from envs_mjx.tasks import common


def test_quat_xyzw_to_matrix_matches_mujoco():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        expected = np.zeros(9)
        mujoco.mju_quat2Mat(expected, np.array([q[3], q[0], q[1], q[2]]))  # MuJoCo is wxyz
        got = np.asarray(common.quat_xyzw_to_matrix(q))
        np.testing.assert_allclose(got, expected.reshape(3, 3), atol=1e-6)
