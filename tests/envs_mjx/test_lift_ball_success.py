"""lift_ball's success needs the ball lifted AND held by both hands (not knocked upwards)."""

import jax.numpy as jnp
import pytest

from envs_mjx import scene
from envs_mjx.tasks import lift_ball


def _info(bottom_above_table, grasp):
    cfg = lift_ball.default_config()
    z = scene.TABLE_TOP_Z + bottom_above_table + cfg.ball_radius
    pose = jnp.array([[0.5, 0.0, z, 0.0, 0.0, 0.0, 1.0]])
    return cfg, {"object_pose": pose, "grasp": jnp.array(grasp)[:, None]}


@pytest.mark.parametrize(
    "height, grasp, hand_touch, expected",
    [
        (0.25, [True, True], [False, False], True),  # welded by both hands, lifted
        (0.25, [True, False], [False, True], True),  # one weld, one touching hand
        (0.25, [False, False], [False, False], False),  # tossed up: nobody holds it
        (0.25, [True, False], [False, False], False),  # one hand only
        (0.15, [True, True], [True, True], False),  # held but not high enough
    ],
)
def test_success_needs_height_and_both_hands(height, grasp, hand_touch, expected):
    cfg, info = _info(height, grasp)
    touch = {"hand": jnp.array(hand_touch)[:, None], "pinch": jnp.zeros((2, 1), bool)}
    assert bool(lift_ball.success(cfg, None, None, info, touch)) is expected
