"""Task milestones (``TaskDef.milestones``) on hand-made states: each flag follows its rule."""

from __future__ import annotations

from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

from envs_mjx import scene
from envs_mjx.tasks import handover_item_easy, lift_tray, put_item_in_drawer, sweep_to_dustpan

IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _touch(n_obj: int, pinch=()) -> dict:
    """Contact summary with ``pinch[(arm, obj)]`` set and nothing else."""
    p = np.zeros((2, n_obj), bool)
    for arm, obj in pinch:
        p[arm, obj] = True
    return {"pinch": jnp.asarray(p), "hand": jnp.asarray(p), "table_contacts": jnp.zeros(())}


def _grasp(n_obj: int, welds=()) -> jnp.ndarray:
    g = np.zeros((2, n_obj), bool)
    for arm, obj in welds:
        g[arm, obj] = True
    return jnp.asarray(g)


def test_handover_milestones_follow_grasps_and_height():
    c = handover_item_easy.default_config()
    giver, receiver = handover_item_easy.GIVER, handover_item_easy.RECEIVER
    on_table = scene.TABLE_TOP_Z + c.cube_half
    lifted = on_table + c.lift_height + 0.01

    def flags(z, welds=(), pinch=()):
        info = {"object_pose": jnp.asarray([[0.5, 0.0, z, *IDENTITY]]), "grasp": _grasp(1, welds)}
        out = handover_item_easy.milestones(c, None, None, info, _touch(1, pinch))
        return np.asarray(out).tolist()

    assert flags(on_table) == [False, False, False]
    assert flags(on_table, pinch=[(giver, 0)]) == [True, False, False]
    assert flags(lifted, welds=[(giver, 0)]) == [True, True, False]
    assert flags(lifted, welds=[(giver, 0), (receiver, 0)]) == [True, True, True]
    # a lift by a hair less than lift_height is not lifted
    assert flags(on_table + c.lift_height - 1e-3, welds=[(giver, 0)])[1] is False


def test_sweep_milestones_count_the_particles_in_the_pan():
    c = sweep_to_dustpan.default_config()
    pan = np.array([0.5, 0.2, scene.TABLE_TOP_Z, *IDENTITY])
    inside = pan[:3] + np.array([0.0, 0.0, c.dirt_radius])  # the plate's centre
    outside = pan[:3] + np.array([0.0, 0.5, c.dirt_radius])
    assert bool(sweep_to_dustpan.inside_pan(c, jnp.asarray(pan), jnp.asarray([inside]))[0])

    def flags(num_inside, welds=()):
        dirt = [inside] * num_inside + [outside] * (sweep_to_dustpan.NUM_DIRT - num_inside)
        poses = np.zeros((2 + sweep_to_dustpan.NUM_DIRT, 7))
        poses[:, 3:] = IDENTITY
        poses[1] = pan
        poses[2:, :3] = dirt
        info = {"object_pose": jnp.asarray(poses), "grasp": _grasp(7, welds)}
        out = sweep_to_dustpan.milestones(c, None, None, info, _touch(7))
        success = sweep_to_dustpan.success(c, None, None, info, _touch(7))
        return np.asarray(out).tolist(), bool(success)

    assert flags(0) == ([False, False, False, False], False)
    assert flags(1, welds=[(1, 0)]) == ([True, False, True, False], False)  # right hand: broom
    assert flags(3, welds=[(1, 0), (0, 1)]) == ([True, True, True, True], False)
    assert flags(5, welds=[(0, 1)]) == ([False, True, True, True], True)
    assert flags(2, welds=[(0, 0)])[0][:2] == [False, False]  # the left hand on the broom


def test_drawer_milestones_read_the_named_drawer():
    c = put_item_in_drawer.default_config()
    adr = (7, 8, 9)  # qpos addresses of the top, middle, bottom slides
    si = SimpleNamespace(
        task_joint_names=tuple(f"{n}_slide" for n in put_item_in_drawer.DRAWERS),
        task_joint_qpos_adr=adr,
    )
    on_table = scene.TABLE_TOP_Z + c.cube_half

    def flags(instruction, openings, cube_z=on_table, welds=(), pinch=()):
        qpos = np.zeros(10)
        qpos[list(adr)] = openings
        poses = np.zeros((4, 7))
        poses[:, 3:] = IDENTITY
        poses[0, 2] = cube_z
        info = {
            "instruction": jnp.asarray(instruction),
            "object_pose": jnp.asarray(poses),
            "grasp": _grasp(4, welds),
        }
        data = SimpleNamespace(qpos=jnp.asarray(qpos))
        return np.asarray(
            put_item_in_drawer.milestones(c, si, data, info, _touch(4, pinch))
        ).tolist()

    half = 0.5 * c.expert_open
    assert flags(0, [0.0, 0.0, 0.0]) == [False, False, False, False]
    # instruction 1 names the middle drawer (object 2): only its handle and slide count
    assert flags(1, [half + 0.01, 0.0, 0.0], welds=[(1, 1)]) == [False, False, False, False]
    assert flags(1, [0.0, half + 0.01, 0.0], welds=[(1, 2)]) == [True, True, False, False]
    assert flags(4, [0.0, half - 0.01, 0.0], pinch=[(1, 2)]) == [True, False, False, False]
    lifted = on_table + 0.06
    assert flags(2, [0.0, 0.0, half], cube_z=lifted, welds=[(0, 0)]) == [False, True, True, True]


def test_lift_tray_milestones_follow_each_hand_the_heights_and_the_tilt():
    c = lift_tray.default_config()
    table, lift = scene.TABLE_TOP_Z, c.lift_height
    item_on_plate = 2 * c.plate_half[2] + c.item_half  # item centre above the tray frame
    tilted = (float(np.sin(0.2)), 0.0, 0.0, float(np.cos(0.2)))  # 0.4 rad about x

    def flags(tray_z, item_z, quat=IDENTITY, welds=(), pinch=()):
        info = {
            "object_pose": jnp.asarray([[0.5, 0.0, tray_z, *quat], [0.5, 0.0, item_z, *IDENTITY]]),
            "grasp": _grasp(2, welds),
        }
        out = np.asarray(lift_tray.milestones(c, None, None, info, _touch(2, pinch))).tolist()
        solved = bool(lift_tray.success(c, None, None, info, _touch(2, pinch)))
        assert solved == all(out)  # the success is every milestone at once
        return out

    assert flags(table, table + item_on_plate) == [False] * 5
    assert flags(table, table + item_on_plate, pinch=[(1, 0)]) == [False, True, False, False, False]
    up = table + lift + 0.01
    both = [(0, 0), (1, 0)]
    assert flags(up, up + item_on_plate, welds=both) == [True] * 5
    # the item slid off onto the table: the tray is up, the item is not
    assert flags(up, table + c.item_half, welds=both) == [True, True, True, False, True]
    # lifted but tilted past max_tilt (0.4 rad > 0.17)
    assert flags(up, up + item_on_plate, tilted, welds=both) == [True, True, True, True, False]
    # a hair under lift_height is not lifted
    assert flags(table + lift - 1e-3, up, welds=both)[2] is False
