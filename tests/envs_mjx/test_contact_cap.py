"""``max_contact_points``: MJX keeps only the most penetrating contacts' constraint rows.

A cap at or above the number of contacts a scene actually has must not change the physics
(the dropped slots are separated pairs, which exert no force), while it shrinks the
constraint problem (fewer contact slots).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import registry, scene

SMALL_OBS = {"camera_width": 8, "camera_height": 8, "num_points": 64}


def _physics(env, steps):
    """MJX state after ``steps`` physics steps from home: arms up, hands held there, the ball
    at its spec pose (dropped onto the table)."""
    si, mj_data = env.scene, mujoco.MjData(env.mj_model)
    mj_data.qpos[:] = si.home_qpos
    mj_data.mocap_pos[si.mocap_id] = si.home_tcp_pos
    mj_data.mocap_quat[si.mocap_id] = np.roll(si.home_tcp_quat, 1, axis=-1)  # xyzw -> wxyz
    mujoco.mj_forward(env.mj_model, mj_data)
    data = mjx.put_data(env.mj_model, mj_data)
    body = lambda d, _: (mjx.step(env.mjx_model, d), None)  # noqa: E731
    return jax.jit(lambda d: jax.lax.scan(body, d, length=steps)[0])(data)


@pytest.fixture(scope="module")
def envs():
    return {cap: registry.load("lift_ball", max_contact_points=cap, **SMALL_OBS) for cap in (0, 8)}


def test_cap_sets_the_numeric_and_the_contact_slots(envs):
    uncapped, capped = envs[0], envs[8]
    assert (
        mujoco.mj_name2id(uncapped.mj_model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points") < 0
    )
    nid = mujoco.mj_name2id(capped.mj_model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points")
    assert capped.mj_model.numeric_data[capped.mj_model.numeric_adr[nid]] == 8
    slots = lambda e: mjx.make_data(e.mjx_model)._impl.contact.dist.shape[0]  # noqa: E731
    assert slots(uncapped) > 8 and slots(capped) == 8  # one condim-3 group


@pytest.mark.slow  # CI time: 64 s of physics
def test_a_cap_above_the_active_contacts_keeps_the_physics(envs):
    ends = {c: _physics(envs[c], 60) for c in envs}
    active = int(jnp.sum(ends[0]._impl.contact.dist < 0))
    assert 1 <= active <= 8, active  # the ball resting on the table: a few contacts
    moved = float(jnp.max(jnp.abs(ends[0].qpos - envs[0].mj_model.qpos0)))
    assert moved > 1e-4  # something settled, so equal states below are not trivial
    np.testing.assert_allclose(ends[8].qpos, ends[0].qpos, atol=1e-5)
    np.testing.assert_allclose(ends[8].qvel, ends[0].qvel, atol=1e-3)


def test_bad_caps_are_refused():
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="max_contact_points"):
            scene.new_spec(0.005, 6, 8, bad)
        with pytest.raises(ValueError, match="max_geom_pairs"):
            scene.new_spec(0.005, 6, 8, 0, bad)
