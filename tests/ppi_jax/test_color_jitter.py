"""Colour jitter: hue rotations about the grey axis, per-sample light, the identity default."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import augment


def _batch(b=4, n=64, seed=0):
    colors = jax.random.uniform(jax.random.PRNGKey(seed), (b, n, 3))
    return {"features": colors, "points": jnp.zeros((b, n, 3))}


def test_hue_rotation_is_a_rotation_that_keeps_grey_and_brightness():
    r = np.asarray(augment.hue_rotation(jnp.array(0.7)))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-6)
    grey = np.array([0.3, 0.3, 0.3])
    np.testing.assert_allclose(r @ grey, grey, atol=1e-6)
    red = np.array([0.9, 0.1, 0.1])
    assert (r @ red).mean() == pytest.approx(red.mean(), abs=1e-6)


def test_a_third_of_a_turn_maps_red_to_green_and_a_turn_is_identity():
    red = jnp.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(augment.hue_rotation(jnp.array(2 * np.pi / 3)) @ red,
                               [0.0, 1.0, 0.0], atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(augment.hue_rotation(jnp.array(2 * np.pi)), np.eye(3), atol=1e-6)


def test_defaults_return_the_batch_itself():
    batch = _batch()
    assert augment.jitter_colors(batch, jax.random.PRNGKey(1)) is batch


def test_brightness_scales_each_sample_by_one_factor_in_range():
    batch = _batch()
    out = augment.jitter_colors(batch, jax.random.PRNGKey(1), brightness=(0.3, 0.6))
    ratio = np.asarray(out["features"] / batch["features"])  # no clipping: factors < 1
    per_sample = ratio.reshape(4, -1)
    np.testing.assert_allclose(
        per_sample, np.broadcast_to(per_sample[:, :1], per_sample.shape), rtol=1e-5
    )  # one factor per sample
    assert np.all((per_sample[:, 0] >= 0.3) & (per_sample[:, 0] <= 0.6))
    assert len(np.unique(np.round(per_sample[:, 0], 5))) == 4  # drawn per sample
    assert out["points"] is batch["points"]


def test_hue_jitter_keeps_brightness_and_stays_in_range():
    batch = _batch()
    out = augment.jitter_colors(batch, jax.random.PRNGKey(2), max_hue=np.pi, point_std=0.02)
    f = np.asarray(out["features"])
    assert f.min() >= 0.0 and f.max() <= 1.0
    assert not np.allclose(f, batch["features"])
    # Without clipping and point noise, a hue rotation keeps each point's brightness.
    plain = augment.jitter_colors(batch, jax.random.PRNGKey(2), max_hue=0.2)
    np.testing.assert_allclose(np.asarray(plain["features"]).mean(-1),
                               np.asarray(batch["features"]).mean(-1), atol=0.02)  # fmt: skip


@pytest.mark.parametrize("kw", [dict(brightness=(0.0, 1.0)), dict(brightness=(0.8, 0.5)),
                                dict(max_hue=-0.1), dict(point_std=-1.0)])  # fmt: skip
def test_bad_settings_are_refused(kw):
    with pytest.raises(ValueError):
        augment.jitter_colors(_batch(), jax.random.PRNGKey(0), **kw)


BAD_JITTER = [("color_brightness_min", 0.0), ("color_brightness_min", 1.5),
              ("color_max_hue", -1.0), ("color_point_std", -0.1)]  # fmt: skip


@pytest.mark.parametrize("key, value", BAD_JITTER)
def test_trainer_refuses_bad_jitter_settings(key, value):
    from ppi_jax import errors, train

    config = train.default_config()
    config.data.path = "demos.zarr"  # validation only: never opened
    config.train[key] = value
    with pytest.raises(errors.ConfigError, match=f"train.{key}"):
        train.validate_config(config)


def test_trainer_defaults_jitter_nothing():
    from ppi_jax import train

    t = train.default_config().train
    assert (t.color_brightness_min, t.color_max_hue, t.color_point_std) == (1.0, 0.0, 0.0)


def _object_batch(b=6, n=64, seed=0):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    colors = jax.random.uniform(k1, (b, n, 3), minval=0.3, maxval=0.6)
    return {"features": colors, "points": jnp.zeros((b, n, 3)),
            "object_mask": jax.random.bernoulli(k2, 0.3, (b, n))}  # fmt: skip


def test_object_jitter_recolours_the_object_alone_one_hue_per_sample():
    batch = _object_batch()
    out = augment.jitter_object_colors(batch, jax.random.PRNGKey(3), max_hue=np.pi)
    f, f0, m = (np.asarray(out["features"]), np.asarray(batch["features"]),
                np.asarray(batch["object_mask"]))  # fmt: skip
    np.testing.assert_array_equal(f[~m], f0[~m])  # every other point exactly as it was
    assert not np.allclose(f[m], f0[m])
    # Colours near grey stay in range, so the hue turn keeps each object point's brightness
    # and turns all of one sample's object points by the same rotation.
    np.testing.assert_allclose(f[m].mean(-1), f0[m].mean(-1), atol=1e-5)
    for i in range(f.shape[0]):
        rot, *_ = np.linalg.lstsq(f0[i][m[i]], f[i][m[i]], rcond=None)
        np.testing.assert_allclose(f0[i][m[i]] @ rot, f[i][m[i]], atol=1e-5)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-4)


def test_object_brightness_is_one_factor_per_sample_and_may_brighten():
    batch = _object_batch()
    out = augment.jitter_object_colors(batch, jax.random.PRNGKey(4), brightness=(1.2, 1.6))
    m = np.asarray(batch["object_mask"])
    ratio = np.asarray(out["features"] / batch["features"])  # colours <= 0.6: no clipping
    for i in range(ratio.shape[0]):
        r = ratio[i][m[i]]
        np.testing.assert_allclose(r, np.full_like(r, r[0, 0]), rtol=1e-5)
        assert 1.2 <= r[0, 0] <= 1.6
    np.testing.assert_array_equal(ratio[~m], 1.0)


def test_object_jitter_defaults_and_errors():
    batch = _object_batch()
    assert augment.jitter_object_colors(batch, jax.random.PRNGKey(0)) is batch
    no_mask = {k: v for k, v in batch.items() if k != "object_mask"}
    with pytest.raises(ValueError, match="object_mask"):
        augment.jitter_object_colors(no_mask, jax.random.PRNGKey(0), max_hue=1.0)
    with pytest.raises(ValueError, match="brightness"):
        augment.jitter_object_colors(batch, jax.random.PRNGKey(0), brightness=(1.5, 1.2))


def test_trainer_refuses_an_empty_object_brightness_range():
    from ppi_jax import errors, train

    config = train.default_config()
    config.data.path = "demos.zarr"
    config.train.object_brightness_min, config.train.object_brightness_max = 1.5, 1.2
    with pytest.raises(errors.ConfigError, match="object_brightness_min"):
        train.validate_config(config)


def test_train_step_jitters_the_object_and_keeps_the_mask_from_the_loss():
    import optax

    from ppi_jax import train

    seen = {}

    def loss_fn(params, batch, key):
        seen["keys"] = sorted(batch)
        seen["features"] = batch["features"]
        return jnp.sum(params["w"] ** 2), {}

    t = train.default_config().train
    t.object_max_hue, t.object_brightness_min, t.object_brightness_max = 3.0, 0.7, 1.4
    tx = optax.sgd(0.1)
    params = {"w": jnp.ones(2)}
    state = train.TrainState(step=jnp.int32(0), params=params, ema_params=params,
                             opt_state=tx.init(params))  # fmt: skip
    batch = _object_batch()
    train.make_train_step(loss_fn, tx, t, jax.random.PRNGKey(0))(state, batch)
    assert "object_mask" not in seen["keys"]
    m = np.asarray(batch["object_mask"])
    f, f0 = np.asarray(seen["features"]), np.asarray(batch["features"])
    np.testing.assert_array_equal(f[~m], f0[~m])
    assert not np.allclose(f[m], f0[m])


def test_an_object_jitter_fraction_recolours_whole_samples_with_the_same_draws():
    batch = _object_batch(b=400, n=16)
    key = jax.random.PRNGKey(5)
    full = np.asarray(augment.jitter_object_colors(batch, key, max_hue=2.0)["features"])
    half = np.asarray(
        augment.jitter_object_colors(batch, key, max_hue=2.0, fraction=0.5)["features"]
    )
    f0, m = np.asarray(batch["features"]), np.asarray(batch["object_mask"])
    has_object = m.any(-1)
    kept = np.all(half == f0, axis=(1, 2))
    recoloured = np.all(half == full, axis=(1, 2))
    # Every sample is either untouched or recoloured exactly as with fraction 1 (same keys).
    assert np.all(kept | recoloured)
    share = (has_object & ~kept).sum() / has_object.sum()
    assert 0.42 < share < 0.58, share  # 400 samples: a binomial(400, 0.5) share
    # fraction 1 uses the key as the recolouring did before the knob: split into the hue's
    # and the light's keys, nothing drawn for the choice.
    hue_key, light_key = jax.random.split(key)
    turned = augment._turn_and_light(batch["features"], hue_key, light_key, 2.0, 1.0, 1.0)
    expected = np.where(m[..., None], np.clip(np.asarray(turned), 0.0, 1.0), f0)
    np.testing.assert_array_equal(full, expected)
    assert augment.jitter_object_colors(batch, key, max_hue=2.0, fraction=0.0) is batch
    with pytest.raises(ValueError, match="fraction"):
        augment.jitter_object_colors(batch, key, max_hue=2.0, fraction=1.5)


def test_trainer_refuses_an_object_jitter_fraction_outside_0_1():
    from ppi_jax import errors, train

    config = train.default_config()
    config.data.path = "demos.zarr"
    config.train.object_jitter_fraction = 1.2
    with pytest.raises(errors.ConfigError, match="object_jitter_fraction"):
        train.validate_config(config)
