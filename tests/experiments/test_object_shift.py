"""The object shift (ppi_jax.augment.shift_objects with labels.follow_weights) against the
benchmark's own expert plan: a demonstration shifted this way is the one the expert makes
when the objects lie elsewhere."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.tasks import common
from ppi_jax import augment, labels

H, K = 16, 4
STEPS = [20, 10, 6, 4, 35]  # lift_tray's expert segments


def _plan(start: np.ndarray, handles: np.ndarray, quat: np.ndarray, grasping=(True, True)):
    """lift_tray's waypoints around two handle points (2, 3) from ``start`` (2, 8); an arm
    that does not grasp stays at its start pose. Returns (T, 2, 8) commands."""

    def at(dz, openness):
        poses = [common.arm_pose(jnp.asarray(h + [0, 0, dz]), quat, openness) for h in handles]
        poses = jnp.stack(poses)
        return jnp.where(jnp.asarray(grasping)[:, None], poses, jnp.asarray(start))

    waypoints = [
        jnp.asarray(start),
        at(0.12, 1.0),
        at(0.0, 1.0),
        at(0.0, 0.0),
        at(0.0, 0.0),
        at(0.2, 0.0),
    ]
    return np.asarray(common.waypoint_plan(waypoints, STEPS), np.float64)


def _episode(start, handles, quat, grasping=(True, True)):
    """(proprio, action): the hands reach each command one step after it (a lagging tracker)."""
    action = _plan(start, handles, quat, grasping)
    proprio = np.concatenate([start[None], action[:-1]])
    return proprio, action


@pytest.mark.parametrize("grasping", [(True, True), (True, False)])
def test_follow_weights_reproduce_the_expert_plan_for_moved_objects(grasping):
    rng = np.random.default_rng(0)
    quat = common.down_quat(jnp.float32(0.1))
    start = np.array(
        [
            [0.3, 0.35, 1.3, *np.asarray(common.down_quat(jnp.float32(0.0))), 1.0],
            [0.3, -0.35, 1.3, *np.asarray(common.down_quat(jnp.float32(0.0))), 1.0],
        ]
    )
    handles = np.array([[0.55, 0.19, 0.8], [0.55, -0.19, 0.8]])
    proprio, action = _episode(start, handles, quat, grasping)
    n = len(action)
    keyframes = np.array([20, 30, 36, 40, n - 1])
    next_kf = labels.next_keyframes(keyframes, n, K)
    closes = labels.gripper_closed(action[:, :, 7]).any(0)
    reach = labels.first_stops(keyframes, action[:, :, 7])
    np.testing.assert_array_equal(reach, np.where(closes, 20, -1))
    w = labels.follow_weights(proprio, action, reach, next_kf, H)
    chunks = labels.action_chunks(proprio, action, H)
    keyposes = labels.keypose_targets(action, next_kf)
    for _ in range(3):
        d = np.array([*rng.uniform(-0.03, 0.03, 2), 0.0])
        proprio2, action2 = _episode(start, handles + d, quat, grasping)
        np.testing.assert_allclose(
            proprio2[..., :3], proprio[..., :3] + w["proprio"][..., None] * d, atol=2e-6
        )
        np.testing.assert_allclose(
            labels.action_chunks(proprio2, action2, H)[..., :3],
            chunks[..., :3] + w["actions"][..., None] * d,
            atol=2e-6,
        )
        np.testing.assert_allclose(
            labels.keypose_targets(action2, next_kf)[..., :3],
            keyposes[..., :3] + w["keyposes"][..., None] * d,
            atol=2e-6,
        )
    assert np.all(w["proprio"][0] == 0)  # the start pose does not depend on the objects
    assert np.all(w["proprio"][21:, list(closes)] == 1)  # from the first stop on, fully
    assert np.all(w["actions"][:, ~closes] == 0)  # the arm that grasps nothing never moves
    assert 0.4 < w["proprio"][11, 0] < 0.6  # half way along the first segment


def _batch(b=32, n=12, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)  # noqa: E731
    group = np.tile(np.array([0, 0, 0, 1, 1, 2, 2, 3, 3, 3, 3, 0], np.int8), (b, 1))[:, :n]
    return {
        "points": f(b, n, 3),
        "features": f(b, n, 3),
        "query_points": f(b, 4, 3),
        "proprio": f(b, 2, 8),
        "keyposes": f(b, 2, K, 8),
        "actions": f(b, 2, H, 8),
        "pointflow": f(b, K, 4, 3),
        "point_group": jnp.asarray(group),
        "follow_proprio": jnp.asarray(rng.uniform(size=(b, 2)), jnp.float32),
        "follow_keyposes": jnp.asarray(rng.uniform(size=(b, 2, K)), jnp.float32),
        "follow_actions": jnp.asarray(rng.uniform(size=(b, 2, H)), jnp.float32),
    }


def test_shift_objects_moves_objects_fully_and_hands_by_their_weights():
    batch = _batch()
    moved = augment.shift_objects(batch, jax.random.PRNGKey(3), 0.03)
    delta = {k: np.asarray(moved[k]) - np.asarray(batch[k]) for k in batch}
    d = delta["points"][:, 7]  # (B, 3): an object point moves by the sample's offset
    assert np.all(d[:, 2] == 0) and np.all(np.abs(d[:, :2]) <= 0.03) and d[:, :2].std() > 0.01
    np.testing.assert_allclose(delta["points"][:, 7:11], np.repeat(d[:, None], 4, 1), atol=1e-6)
    assert np.all(delta["points"][:, [0, 1, 2, 11]] == 0)  # the static scene stays
    fp = np.asarray(batch["follow_proprio"])
    for arm, cols in ((0, [3, 4]), (1, [5, 6])):
        expected = fp[:, arm, None, None] * d[:, None]
        np.testing.assert_allclose(delta["points"][:, cols], np.repeat(expected, 2, 1), atol=1e-6)
    for name in ("query_points", "pointflow"):
        np.testing.assert_allclose(
            delta[name],
            np.broadcast_to(
                d.reshape((32,) + (1,) * (delta[name].ndim - 2) + (3,)), delta[name].shape
            ),
            atol=1e-6,
        )
    np.testing.assert_allclose(delta["proprio"][..., :3], fp[..., None] * d[:, None], atol=1e-6)
    for name in ("keyposes", "actions"):
        w = np.asarray(batch[f"follow_{name}"])
        np.testing.assert_allclose(delta[name][..., :3], w[..., None] * d[:, None, None], atol=1e-6)
        assert np.all(delta[name][..., 3:] == 0)  # quaternions, openness
    assert np.all(delta["proprio"][..., 3:] == 0) and np.all(delta["features"] == 0)


def test_shift_objects_zero_is_identity_and_bad_input_is_refused():
    batch = _batch()
    assert augment.shift_objects(batch, jax.random.PRNGKey(0), 0.0) is batch
    with pytest.raises(ValueError, match=">= 0"):
        augment.shift_objects(batch, jax.random.PRNGKey(0), -0.01)
    bare = {k: v for k, v in batch.items() if not k.startswith("follow_")}
    with pytest.raises(ValueError, match="follow_proprio"):
        augment.shift_objects(bare, jax.random.PRNGKey(0), 0.02)


def test_the_train_step_shifts_objects_and_drops_the_training_only_entries():
    from ppi_jax import data, train

    seen = {}

    def loss_fn(params, batch, key):
        seen["batch"] = batch
        loss = jnp.sum(params["w"] ** 2) + 0.0 * jnp.sum(batch["points"])
        return loss, {"loss": loss}

    params, batch, out = {"w": jnp.ones(2)}, _batch(), {}
    for shift in (0.0, 0.03):
        t = train.default_config().train
        t.update(warmup_steps=0, num_steps=10, object_shift_max=shift)
        tx = train.make_optimizer(t)
        state = train.TrainState(jnp.int32(0), params, params, tx.init(params))
        jax.block_until_ready(
            train.make_train_step(loss_fn, tx, t, jax.random.PRNGKey(0))(state, batch)
        )
        out[shift] = {k: np.asarray(v) for k, v in seen["batch"].items()}
    assert not set(data.TRAINING_ONLY) & set(out[0.03])
    np.testing.assert_array_equal(out[0.0]["points"], batch["points"])
    moved = out[0.03]["points"] - out[0.0]["points"]
    assert np.abs(moved[:, 7:11]).max() > 0.005 and np.all(moved[:, [0, 1, 2, 11]] == 0)
