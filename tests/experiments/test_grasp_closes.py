"""experiments.grasp_closes: where a hand closes, in the held object's frame, from traces."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import grasp_closes as gc
from ppi_jax import errors

T = 20
QUARTER_TURN_Z = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # xyzw


def test_a_flicker_of_the_gripper_command_is_not_a_close():
    command = np.ones(T)
    command[3] = 0.0  # one step closed, then open again
    command[9:] = 0.0
    assert gc.lasting_close(command, hold_steps=4) == 9
    assert gc.lasting_close(command, hold_steps=1) == 3
    assert gc.lasting_close(np.ones(T), hold_steps=4) is None


def trace_of(hand_offsets, held, close_steps):
    """Episodes of one object at (1, 2, 0.8), turned a quarter about z; the right hand at
    the object plus ``hand_offsets[e]`` (world frame) from ``close_steps[e]`` on (None:
    never closes), elsewhere 1 m away; ``held[e]``: the right hand holds it at the end."""
    e = len(hand_offsets)
    pose = np.zeros((e, T, 1, 7))
    pose[..., :3] = [1.0, 2.0, 0.8]
    pose[..., 3:] = QUARTER_TURN_Z
    proprio = np.zeros((e, T, 2, 8))
    proprio[:, :, 1, :3] = [2.0, 2.0, 0.8]
    action = np.ones((e, T, 2, 8))
    grasp = np.zeros((e, T, 2, 1), bool)
    for i, (offset, step) in enumerate(zip(hand_offsets, close_steps, strict=True)):
        if step is not None:
            proprio[i, step:, 1, :3] = pose[i, step, 0, :3] + offset
            action[i, step:, 1, 7] = 0.0
        grasp[i, -1, 1, 0] = held[i]
    return {"proprio": proprio, "action": action, "object_pose": pose, "grasp": grasp}


def test_the_close_is_placed_in_the_objects_frame_and_split_by_the_hold():
    # World +y is the turned object's +x; world -x its +y.
    offsets = [(0.0, 0.002, 0.17), (0.0, 0.004, 0.17), (-0.03, 0.0, 0.25), (0.0, 0.0, 0.0)]
    result = gc.grasp_closes(
        trace_of(offsets, held=[True, True, False, False], close_steps=[5, 6, 7, None]),
        hand=1, obj=0, hold_steps=4,
    )  # fmt: skip
    eps = result["episodes"]
    assert [ep["close_step"] for ep in eps] == [5, 6, 7, None]
    np.testing.assert_allclose(eps[0]["local_mm"], [2.0, 0.0, 170.0], atol=0.05)
    np.testing.assert_allclose(eps[2]["local_mm"], [0.0, 30.0, 250.0], atol=0.05)
    assert eps[2]["horizontal_mm"] == pytest.approx(30.0, abs=0.05)
    assert result["held"]["episodes"] == 2 and result["missed"]["episodes"] == 1
    np.testing.assert_allclose(result["held"]["median_local_mm"], [3.0, 0.0, 170.0], atol=0.05)
    assert result["held"]["median_horizontal_mm"] == pytest.approx(3.0, abs=0.05)
    assert result["never_closed"] == 1
    table = gc.format_table(result)
    assert "| 3 | False | never |" in table and "missed: 1 episodes" in table


def test_bad_arguments_and_files_are_one_line_errors(tmp_path, capsys):
    trace = trace_of([(0.0, 0.0, 0.0)], held=[False], close_steps=[2])
    with pytest.raises(errors.ConfigError, match=r"object=1 must be in \[0, 1\)"):
        gc.grasp_closes(trace, hand=1, obj=1)
    with pytest.raises(errors.ConfigError, match="no 'grasp' array"):
        gc.grasp_closes({k: v for k, v in trace.items() if k != "grasp"}, hand=1, obj=0)
    path = tmp_path / "trace.npz"
    np.savez(path, **trace)
    assert gc.main([str(path), "--hand", "right", "--json", str(tmp_path / "out.json")]) == 0
    assert "missed: 1 episodes" in capsys.readouterr().out
    (tmp_path / "bad.npz").write_text("not an archive")
    assert gc.main([str(tmp_path / "bad.npz")]) == 2
    assert "not a trace file" in capsys.readouterr().err
