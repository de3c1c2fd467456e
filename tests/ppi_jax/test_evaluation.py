"""ppi_jax.evaluation on hand-made episodes: known rigid motions give known errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppi_jax import evaluation, geometry

NO_PAD = evaluation.KeyframeRule(vel_threshold=0.1, cooldown=10, pad_to=0, arm_joints=7)


def quat_z(angle):
    """xyzw quaternion of a rotation by ``angle`` about z (broadcasts)."""
    angle = np.asarray(angle, np.float64)
    zero = np.zeros_like(angle)
    return np.stack([zero, zero, np.sin(angle / 2), np.cos(angle / 2)], -1)


def quat_x(angle):
    angle = np.asarray(angle, np.float64)
    zero = np.zeros_like(angle)
    return np.stack([np.sin(angle / 2), zero, zero, np.cos(angle / 2)], -1)


def rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_wilson_interval_known_values():
    lo, hi = evaluation.wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = evaluation.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert evaluation.wilson_interval(10, 10)[1] == 1.0
    assert evaluation.wilson_interval(0, 0) == (0.0, 1.0)
    # Symmetric under success <-> failure, and it narrows with n.
    a, b = evaluation.wilson_interval(3, 20), evaluation.wilson_interval(17, 20)
    assert a[0] == pytest.approx(1 - b[1]) and a[1] == pytest.approx(1 - b[0])
    wide, narrow = evaluation.wilson_interval(50, 100), evaluation.wilson_interval(500, 1000)
    assert narrow[1] - narrow[0] < wide[1] - wide[0]


def test_scored_lengths_cut_like_the_demonstrations():
    lengths = evaluation.scored_lengths(np.array([12, -1, 95, 0]), 10, 100)
    np.testing.assert_array_equal(lengths, [22, 100, 100, 10])


def test_query_tracks_follow_a_known_rigid_motion():
    t = np.arange(6)
    centre = np.stack([0.5 + 0.01 * t, 0.1 * np.ones(6), 0.8 + 0.02 * t], -1)
    yaw = 0.3 + 0.2 * t
    pose = np.concatenate([centre, quat_z(yaw)], -1)  # (T, 7)
    offsets = np.array([[0.05, 0.0, 0.0], [0.0, 0.03, 0.01], [-0.02, 0.02, -0.04]])
    queries = centre[0] + offsets @ rot_z(yaw[0]).T  # object-frame offsets seen at frame 0
    tracks = evaluation.query_tracks(queries, pose)
    assert tracks.shape == (6, 3, 3)
    np.testing.assert_allclose(tracks[0], queries, atol=1e-6)
    for j in range(6):
        np.testing.assert_allclose(tracks[j], centre[j] + offsets @ rot_z(yaw[j]).T, atol=1e-6)


def test_pointflow_error_of_known_offsets_and_rotations():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(4, 5, 3))
    shift = np.array([0.03, -0.04, 0.0])  # |shift| = 0.05
    assert evaluation.pointflow_error(true + shift, true) == pytest.approx(0.05)
    assert evaluation.pointflow_error(true, true) == 0.0
    # Points on a circle of radius r about the object's centre, rotated by theta:
    # every point is off by the chord 2 r sin(theta / 2).
    r, theta = 0.1, 0.4
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.stack([r * np.cos(angles), r * np.sin(angles), np.zeros(8)], -1)[None]  # (1, 8, 3)
    err = evaluation.pointflow_error(ring @ rot_z(theta).T, ring)
    assert err == pytest.approx(2 * r * math.sin(theta / 2))
    # Batched: one error per leading index.
    errs = evaluation.pointflow_error(np.stack([true + shift, true]), np.stack([true, true]))
    np.testing.assert_allclose(errs, [0.05, 0.0])
    with pytest.raises(ValueError, match="pointflow shapes"):
        evaluation.pointflow_error(true, true[:, :4])


def test_keypose_errors_of_known_shifts_and_rotations():
    base = np.zeros((2, 8))
    base[:, 3:7] = quat_z(np.array([0.1, -0.5]))
    base[:, :3] = [[0.4, 0.2, 1.0], [0.4, -0.2, 1.0]]
    moved = base.copy()
    moved[0, :3] += [0.06, 0.08, 0.0]  # arm 0 off by 0.1, arm 1 exact
    pos, rot = evaluation.keypose_errors(moved, base)
    assert pos == pytest.approx(0.05) and rot == pytest.approx(0.0, abs=1e-6)
    turned = base.copy()
    turned[:, 3:7] = quat_z(np.array([0.1 + 0.2, -0.5 - 0.6]))  # 0.2 and 0.6 rad about z
    pos, rot = evaluation.keypose_errors(turned, base)
    assert pos == 0.0 and rot == pytest.approx(0.4, abs=1e-5)
    flipped = base.copy()
    flipped[:, 3:7] *= -1  # the same rotations
    assert evaluation.keypose_errors(flipped, base)[1] == pytest.approx(0.0, abs=1e-5)
    tilted = base.copy()
    tilted[:, 3:7] = quat_x(np.array([2.5, 2.5]))
    untilted = base.copy()
    untilted[:, 3:7] = quat_x(np.array([0.0, 0.0]))
    assert evaluation.keypose_errors(tilted, untilted)[1] == pytest.approx(2.5, abs=1e-5)


def moving_episode(num_steps=30, close_at=10, joints=9):
    """Arms always moving (never 'stopped'); the left gripper closes at ``close_at``."""
    joint_vel = np.ones((num_steps, 2 * joints))
    openness = np.ones((num_steps, 2))
    openness[close_at:, 0] = 0.0
    return joint_vel, openness


def test_true_keyframe_targets_of_a_hand_made_episode():
    joint_vel, openness = moving_episode()
    # Keyframes: the gripper change (10) and the last step (29).
    targets, scored = evaluation.true_keyframe_targets(
        joint_vel, openness, np.array([0, 10, 20, 29]), 2, NO_PAD
    )
    np.testing.assert_array_equal(scored, [True, True, True, False])
    np.testing.assert_array_equal(targets[:3], [[10, 29], [29, 29], [29, 29]])
    # A stop (both arms still over 14..17) is a keyframe too, as in the training labels.
    joint_vel[14:18] = 0.0
    targets, _ = evaluation.true_keyframe_targets(joint_vel, openness, np.array([0]), 3, NO_PAD)
    np.testing.assert_array_equal(targets, [[10, 14, 29]])


def rigid_episode(num_steps=30, close_at=10):
    """The object sits still until ``close_at``, then is carried up and turned about z."""
    joint_vel, openness = moving_episode(num_steps, close_at)
    t = np.arange(num_steps)
    moving = np.maximum(t - close_at, 0)
    centre = np.stack([np.full(num_steps, 0.5), np.zeros(num_steps), 0.8 + 0.01 * moving], -1)
    pose = np.concatenate([centre, quat_z(0.05 * moving)], -1)
    proprio = np.zeros((num_steps, 2, 8))
    proprio[:, 0, :3] = centre + [0.0, 0.1, 0.0]
    proprio[:, 1, :3] = [0.45, -0.3, 1.0]
    proprio[:, :, 3:7] = quat_z(0.05 * moving)[:, None]
    queries = centre[0] + np.array([[0.04, 0.0, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.04]])
    return joint_vel, openness, proprio, pose, queries


def test_episode_errors_are_zero_for_the_truth_and_known_for_offsets():
    joint_vel, openness, proprio, pose, queries = rigid_episode()
    calls = np.array([0, 5, 10, 15, 20, 25])
    length = 22  # success at step 12, settle 10: keyframes of the segment are 10 and 21
    truth_steps = {0: [10, 21], 5: [10, 21], 10: [21, 21], 15: [21, 21], 20: [21, 21]}
    tracks = evaluation.query_tracks(queries, pose)
    k = 2
    pointflow = np.zeros((len(calls), k, 3, 3))
    keyposes = np.zeros((len(calls), 2, k, 8))
    for p, c in enumerate(calls):
        steps = truth_steps.get(int(c), [21, 21])
        pointflow[p] = tracks[steps]
        keyposes[p] = np.swapaxes(proprio[steps], 0, 1)
    kwargs = dict(call_steps=calls, length=length, joint_vel=joint_vel, openness=openness,
                  proprio=proprio, object_pose=pose, query_points=queries, rule=NO_PAD)  # fmt: skip
    exact = evaluation.episode_interface_errors(keyposes=keyposes, pointflow=pointflow, **kwargs)
    assert exact["scored_calls"] == 5  # the call at 25 is past the segment
    for name in ("pointflow_error", "keypose_pos_error", "keypose_rot_error"):
        assert exact[name] == pytest.approx(0.0, abs=1e-5), name
    # The object truly turned: predicting "nothing moves" is off by the chord of the turn.
    still = np.broadcast_to(queries, pointflow.shape)
    err = evaluation.episode_interface_errors(pointflow=still, **kwargs)["pointflow_error"]
    assert err > 0.05
    # Constant offsets show up exactly; the unscored call's wild guess does not count.
    shifted_pf = pointflow + [0.0, 0.03, 0.04]
    shifted_pf[-1] += 10.0
    shifted_kp = keyposes.copy()
    shifted_kp[:, :, 0, :3] += [0.02, 0.0, 0.0]
    shifted_kp[:, :, 0, 3:7] = geometry.quat_multiply(
        shifted_kp[:, :, 0, 3:7].astype(np.float32), quat_x(0.3).astype(np.float32)
    )
    shifted_kp[-1] += 10.0
    out = evaluation.episode_interface_errors(keyposes=shifted_kp, pointflow=shifted_pf, **kwargs)
    assert out["pointflow_error"] == pytest.approx(0.05, abs=1e-6)
    assert out["keypose_pos_error"] == pytest.approx(0.02, abs=1e-6)
    assert out["keypose_rot_error"] == pytest.approx(0.3, abs=1e-5)


def test_missing_interfaces_and_batches():
    joint_vel, openness, proprio, pose, queries = rigid_episode()
    calls = np.array([0, 10, 20])
    none = evaluation.episode_interface_errors(
        call_steps=calls, length=30, joint_vel=joint_vel, openness=openness, proprio=proprio,
        object_pose=pose, query_points=queries,
    )  # fmt: skip
    assert none["scored_calls"] == 0 and all(
        math.isnan(none[n]) for n in evaluation.INTERFACE_METRICS
    )
    # A batch of two: the same episode with a perfect and an offset pointflow.
    tracks = evaluation.query_tracks(queries, pose)
    targets, _ = evaluation.true_keyframe_targets(joint_vel, openness, calls, 2, NO_PAD)
    perfect = tracks[targets]  # (P, K, Nq, 3)
    batch = evaluation.interface_errors(
        call_steps=np.stack([calls, calls]), lengths=np.array([30, 30]),
        joint_vel=np.stack([joint_vel] * 2), openness=np.stack([openness] * 2),
        proprio=np.stack([proprio] * 2), object_pose=np.stack([pose] * 2),
        query_points=np.stack([queries] * 2), pointflow=np.stack([perfect, perfect + 0.01]),
        rule=NO_PAD,
    )  # fmt: skip
    np.testing.assert_allclose(batch["pointflow_error"], [0.0, 0.01 * math.sqrt(3)], atol=1e-6)
    assert np.isnan(batch["keypose_pos_error"]).all()
    np.testing.assert_array_equal(batch["scored_calls"], [3, 3])


def test_summary_of_episodes():
    episodes = {
        "success": np.array([True, False, True, True]),
        "final_success": np.array([True, False, False, True]),
        "steps_to_success": np.array([5, -1, 7, 12]),
        "pointflow_error": np.array([0.01, np.nan, 0.03, 0.5]),  # one outlier
        "keypose_pos_error": np.full(4, np.nan),
        "table_contacts": np.array([0, 3, 0, 1]),
        "table_contact_steps": np.array([0, 2, 0, 1]),
    }
    s = evaluation.summarize_episodes(episodes)
    assert (s["num_episodes"], s["successes"], s["success_rate"]) == (4, 3, 0.75)
    assert s["success_ci95"] == list(evaluation.wilson_interval(3, 4))
    assert s["final_success_rate"] == 0.5
    assert s["mean_steps_to_success"] == 8.0 and s["median_steps_to_success"] == 7.0
    assert s["pointflow_error"] == pytest.approx(0.18)
    assert s["pointflow_error_median"] == pytest.approx(0.03)  # the outlier does not move it
    assert s["keypose_pos_error"] is None and s["keypose_pos_error_median"] is None
    assert "keypose_rot_error" not in s and "keypose_rot_error_median" not in s
    assert s["table_contacts_per_episode"] == 1.0
    assert s["table_contact_steps_per_episode"] == 0.75
    assert s["episodes_with_table_contact"] == 0.5


def test_summary_rates_of_milestones():
    episodes = {
        "success": np.array([True, False, False, False]),
        "final_success": np.array([True, False, False, False]),
        "steps_to_success": np.array([40, -1, -1, -1]),
        "milestone_grasped": np.array([True, True, True, False]),
        "milestone_lifted": np.array([True, True, False, False]),
    }
    rates = evaluation.summarize_episodes(episodes)["milestone_rates"]
    assert rates == {"grasped": 0.75, "lifted": 0.5}
    del episodes["milestone_grasped"], episodes["milestone_lifted"]
    assert "milestone_rates" not in evaluation.summarize_episodes(episodes)
