"""Keyframe discovery, targets and pointflow labels on hand-made episodes with known answers."""

import numpy as np
import pytest

from ppi_jax import labels


def _episode(n, moving=None, opens=None):
    """(T, 2, 7) joint velocities (1.0 where moving) and (T, 2) openness."""
    vel = np.zeros((n, 2, 7))
    if moving is not None:
        for arm, lo, hi in moving:
            vel[lo:hi, arm] = 1.0
    op = np.ones((n, 2))
    if opens is not None:
        for arm, start, value in opens:
            op[start:, arm] = value
    return vel, op


def test_gripper_change_and_last_frame_are_keyframes():
    vel, op = _episode(30, moving=[(0, 0, 30), (1, 0, 30)], opens=[(0, 12, 0.0)])
    kf = labels.keyframe_indices(vel, op, pad_to=0)
    np.testing.assert_array_equal(kf, [12, 29])


def test_right_arm_gripper_change_counts_too():
    vel, op = _episode(30, moving=[(0, 0, 30), (1, 0, 30)], opens=[(1, 7, 0.2)])
    np.testing.assert_array_equal(labels.keyframe_indices(vel, op, pad_to=0), [7, 29])


def test_stop_is_a_keyframe_only_when_both_arms_stop():
    # Left stops on 10..14, right keeps moving until 12: both still on 12..14.
    vel, op = _episode(40, moving=[(0, 0, 10), (0, 15, 40), (1, 0, 12), (1, 15, 40)])
    kf = labels.keyframe_indices(vel, op, pad_to=0, cooldown=10)
    np.testing.assert_array_equal(kf, [12, 39])


def test_cooldown_suppresses_repeated_stops():
    # Both arms still over 10..29: one stop at 10, then every `cooldown` steps.
    vel, op = _episode(40, moving=[(0, 0, 10), (1, 0, 10), (0, 30, 40), (1, 30, 40)])
    np.testing.assert_array_equal(
        labels.keyframe_indices(vel, op, pad_to=0, cooldown=10), [10, 21, 39]
    )
    np.testing.assert_array_equal(
        labels.keyframe_indices(vel, op, pad_to=0, cooldown=4), [10, 15, 20, 25, 39]
    )


def test_stop_needs_unchanged_gripper_in_window():
    # Both arms still from 10; the gripper closes at 11, so steps 9..12 see a change.
    vel, op = _episode(
        30, moving=[(0, 0, 10), (1, 0, 10), (0, 20, 30), (1, 20, 30)], opens=[(0, 11, 0.0)]
    )
    kf = labels.keyframe_indices(vel, op, pad_to=0, cooldown=100)
    # 11: gripper change; 13 is the first still step whose window 11..14 is unchanged.
    np.testing.assert_array_equal(kf, [11, 13, 29])


def test_adjacent_last_keyframes_drop_the_earlier():
    vel, op = _episode(20, moving=[(0, 0, 20), (1, 0, 20)], opens=[(0, 18, 0.0)])
    np.testing.assert_array_equal(labels.keyframe_indices(vel, op, pad_to=0), [19])


def test_bisect_padding_splits_largest_gaps_to_reach_ten():
    vel, op = _episode(100, moving=[(0, 0, 100), (1, 0, 100)], opens=[(0, 50, 0.0)])
    kf = labels.keyframe_indices(vel, op, pad_to=10, padding="bisect")
    assert len(kf) == 10 and len(set(kf.tolist())) == 10
    assert {50, 99} <= set(kf.tolist())
    assert np.all(np.diff(kf) > 0) and kf[0] >= 1
    gaps = np.diff(np.concatenate([[0], kf]))
    assert gaps.max() <= 2 * gaps.min() + 1  # evenly spread
    # Too short to pad fully: every step from 1 becomes a keyframe, no duplicates.
    np.testing.assert_array_equal(
        labels.pad_keyframes(np.array([4]), 5, 10, "bisect"), [1, 2, 3, 4]
    )


def test_linspace_padding_is_the_authors_rule_with_known_values():
    # Keyframes 50 and 99 of 100 steps; the 98 other steps (0..98 without 50) get
    # indices linspace(0, 97, 8) -> 0, 13, 27, 41, 55, 69, 83, 97 (truncated), i.e. steps
    # 0, 13, 27, 41, 56, 70, 84, 98 (those past 50 shift by one).
    vel, op = _episode(100, moving=[(0, 0, 100), (1, 0, 100)], opens=[(0, 50, 0.0)])
    kf = labels.keyframe_indices(vel, op, pad_to=10)  # "linspace" is the default
    np.testing.assert_array_equal(kf, [0, 13, 27, 41, 50, 56, 70, 84, 98, 99])
    # Step 0 is one of the padded frames but never a "next" keyframe of any step.
    assert labels.next_keyframes(kf, 100, 4)[0].tolist() == [13, 27, 41, 50]
    # Fewer non-keyframe steps than frames to add: repeats collapse, no duplicates.
    np.testing.assert_array_equal(labels.pad_keyframes(np.array([4]), 5, 10), [0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="padding"):
        labels.pad_keyframes(np.array([4]), 5, 10, "middle")


def test_next_keyframes_pad_with_last_and_with_t():
    nk = labels.next_keyframes(np.array([3, 6]), 8, k=4)
    np.testing.assert_array_equal(nk[0], [3, 6, 6, 6])
    np.testing.assert_array_equal(nk[3], [6, 6, 6, 6])
    np.testing.assert_array_equal(nk[7], [7, 7, 7, 7])


def test_action_chunks_start_at_current_pose_and_clip_at_end():
    n = 6
    proprio = np.arange(n)[:, None, None] * np.ones((n, 2, 8)) + 0.5
    action = np.arange(n)[:, None, None] * np.ones((n, 2, 8))
    ch = labels.action_chunks(proprio, action, horizon=4)
    assert ch.shape == (n, 2, 4, 8)
    np.testing.assert_array_equal(ch[1, 0, :, 0], [1.5, 1, 2, 3])
    np.testing.assert_array_equal(ch[4, 1, :, 0], [4.5, 4, 5, 5])
    np.testing.assert_array_equal(ch[5, 0, :, 0], [5.5, 5, 5, 5])


def test_keypose_targets_pick_commands_at_keyframes():
    action = np.arange(5)[:, None, None] * np.ones((5, 2, 8))
    nk = labels.next_keyframes(np.array([2, 4]), 5, k=2)
    kp = labels.keypose_targets(action, nk)
    assert kp.shape == (5, 2, 2, 8)
    np.testing.assert_array_equal(kp[0, 1, :, 0], [2, 4])


def _rot_z(a):
    return np.array([0, 0, np.sin(a / 2), np.cos(a / 2)])


def test_pointflow_of_a_rigid_motion_reproduces_the_motion():
    rng = np.random.default_rng(0)
    body = rng.uniform(-0.05, 0.05, (40, 3))  # object-frame points
    t_steps = 7
    poses = np.stack(
        [np.concatenate([[0.1 * t, 0.2, 0.8 + 0.02 * t], _rot_z(0.3 * t)]) for t in range(t_steps)]
    )
    world0 = labels.carry_points(body, poses[:1])[0]
    others = rng.uniform(-1, 1, (25, 3))
    points0 = np.concatenate([world0, others])
    segment0 = np.concatenate([np.full(40, 5), np.zeros(25, int)])
    local = labels.object_points_in_object_frame(
        points0, segment0, poses[0], 5, 16, np.random.default_rng(1)
    )
    # The chosen points are object points: each local point is one of the body points.
    d = np.linalg.norm(local[:, None] - body[None], axis=-1).min(1)
    np.testing.assert_allclose(d, 0, atol=1e-9)
    tracks = labels.carry_points(local, poses)
    # At every frame, track = R_t body + p_t exactly, compared against an explicit rotation.
    for t in range(t_steps):
        a = 0.3 * t
        r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        np.testing.assert_allclose(tracks[t], local @ r.T + poses[t, :3], atol=1e-9)
    # Rigidity: pairwise distances are preserved over time.
    d0 = np.linalg.norm(tracks[0][:, None] - tracks[0][None], axis=-1)
    dT = np.linalg.norm(tracks[-1][:, None] - tracks[-1][None], axis=-1)
    np.testing.assert_allclose(d0, dT, atol=1e-9)
    pf = labels.pointflow_targets(tracks, labels.next_keyframes(np.array([3, 6]), t_steps, 4))
    assert pf.shape == (t_steps, 4, 16, 3)
    np.testing.assert_allclose(pf[0, 0], tracks[3])


def test_pointflow_choice_is_deterministic_and_missing_object_raises():
    pts = np.random.default_rng(0).normal(size=(30, 3))
    seg = np.array([3] * 10 + [0] * 20)
    pose = np.array([0, 0, 0, 0, 0, 0, 1.0])
    a = labels.object_points_in_object_frame(pts, seg, pose, 3, 8, np.random.default_rng(7))
    b = labels.object_points_in_object_frame(pts, seg, pose, 3, 8, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="not visible"):
        labels.object_points_in_object_frame(pts, seg, pose, 4, 8, np.random.default_rng(7))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(T, 2, J\)"):
        labels.keyframe_indices(np.zeros((10, 7)), np.ones((10, 2)))
    with pytest.raises(ValueError, match="openness"):
        labels.keyframe_indices(np.zeros((10, 2, 7)), np.ones((10, 3)))
