"""Training-time input augmentation (pure, keyed; the trainer applies it, never inference).

``perturb_proprio``: Gaussian noise on the hands' positions in the observation only, not in
the targets. A behaviour-cloning policy that sees the exact current pose can lower its loss by
extrapolating the hand's own motion instead of reading the scene; closed loop, where its own
small errors move the hand off the demonstrated states, that shortcut compounds ("copycat"
behaviour). Noisy proprio makes the scene the reliable cue. Quaternions and openness stay
exact.

``jitter_colors``: per-observation hue rotation and brightness, and per-point noise, on
the colour features. The point features are raw RGB, so a darker scene scales every
feature (a 0.45x light takes the ball's red from 0.59 to 0.27,
``experiments.variant_points``) and a recoloured object moves its features to where no
training point was; training on jittered colours makes neither new.

``jitter_object_colors``: the same hue rotation and brightness on the tracked object's
points only (the batch's ``object_mask``). Jittering every colour also hides what tells the
hands and the table from the object; recolouring the object alone leaves those cues and
teaches that the object is the object whatever its colour. Recolouring only a fraction
of the samples (``fraction``) keeps the object's own colour in the rest.

``translate_scene``: one random horizontal offset per sample added to every position of
it, inputs and targets alike (the points, the query points, the hands, the keyposes, the
actions, the pointflow). The attention sees only relative positions, but the encoders of
the hands' pose, the query points and the noisy actions see absolute ones, so a policy can
learn where an object usually lies instead of reading where it is; when the object's
place varies little across the demonstrations (lift_tray: a 17 mm spread across the
handles), that prior costs the loss little. Under the offsets only the scene tells where
the targets are.

``shift_objects``: a demonstration as the same expert would have made it with every object
moved by one random horizontal offset, the table and the robots' bases staying: the
objects' points, the query points and the pointflow move by the offset, each hand's poses
(measured, keyposes, actions) and its arm's points by the share of it that
``labels.follow_weights`` gives (0 at the episode's start pose, 1 from the hand's first
stop by the objects on). ``translate_scene`` moves the hands' start pose with the scene, so
"the grasp lies at a fixed offset from the start pose" stays as good a cue as the scene; under
this shift only the objects' points tell where the grasp goes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ppi_jax import observation


def perturb_proprio(batch: dict, key: jax.Array, std: float) -> dict:
    """``batch`` with N(0, std^2) added to ``proprio[..., :3]`` (world units).

    Args:
      batch: training batch with ``proprio`` (B, 2, 8) = [xyz, qxyzw, open] per hand.
      key: PRNG key.
      std: noise standard deviation in world units (metres); 0 returns ``batch`` itself.
    Returns:
      A new dict; every other entry is the same array.
    """
    if std < 0:
        raise ValueError(f"proprio noise std must be >= 0, got {std}")
    if std == 0:
        return batch
    proprio = batch["proprio"]
    noise = std * jax.random.normal(key, proprio.shape[:-1] + (3,), proprio.dtype)
    return {**batch, "proprio": proprio.at[..., :3].add(noise)}


# Batch entries holding positions: (key, how many leading components of the last axis).
POSITION_ENTRIES = (("points", 3), ("query_points", 3), ("pointflow", 3), ("proprio", 3),
                    ("keyposes", 3), ("actions", 3))  # fmt: skip


def translate_scene(batch: dict, key: jax.Array, max_shift: float) -> dict:
    """``batch`` with an offset uniform in +-``max_shift`` along x and y (z: 0), one per
    sample, added to the positions of every entry of ``POSITION_ENTRIES`` it has.

    Args:
      batch: a training batch (``points (B, N, 3)``, ``query_points (B, Nq, 3)``,
        ``proprio (B, 2, 8)``, ``keyposes (B, 2, K, 8)``, ``actions (B, 2, H, 8)``,
        ``pointflow (B, K, Nq, 3)``; poses are [xyz, quaternion, open]).
      key: PRNG key.
      max_shift: half-width of the offset range (metres); 0 returns ``batch`` itself.
    Returns:
      A new dict; quaternions, openness and every other entry unchanged.
    """
    if max_shift < 0:
        raise ValueError(f"translation max_shift must be >= 0, got {max_shift}")
    if max_shift == 0:
        return batch
    b = batch["points"].shape[0]
    xy = jax.random.uniform(key, (b, 2), minval=-max_shift, maxval=max_shift)
    offset = jnp.concatenate([xy, jnp.zeros((b, 1))], axis=-1)  # (B, 3)
    out = dict(batch)
    for name, width in POSITION_ENTRIES:
        if name not in batch:
            continue
        x = batch[name]
        shift = offset.reshape((b,) + (1,) * (x.ndim - 2) + (3,)).astype(x.dtype)
        out[name] = x.at[..., :width].add(shift)
    return out


def shift_objects(batch: dict, key: jax.Array, max_shift: float) -> dict:
    """``batch`` as if its objects had lain a random horizontal offset away (module docstring).

    One offset ``d`` uniform in +-``max_shift`` along x and y (z: 0) per sample. Points of
    group 3 (objects, ``point_group``), ``query_points`` and ``pointflow`` move by ``d``;
    points of group 1 / 2 (the left / right arm) by ``follow_proprio[:, arm] * d``; the hands'
    ``proprio``, ``keyposes`` and ``actions`` positions by their ``follow_*`` weights times
    ``d``; the static scene (group 0), quaternions and openness stay.

    Args:
      batch: a training batch with ``point_group (B, N)`` and ``follow_proprio (B, 2)``,
        ``follow_keyposes (B, 2, K)``, ``follow_actions (B, 2, H)`` (``data.make_batch``).
      key: PRNG key.
      max_shift: half-width of the offset range (metres); 0 returns ``batch`` itself.
    """
    if max_shift < 0:
        raise ValueError(f"object shift max_shift must be >= 0, got {max_shift}")
    if max_shift == 0:
        return batch
    needed = ("point_group", "follow_proprio", "follow_keyposes", "follow_actions")
    missing = [name for name in needed if name not in batch]
    if missing:
        raise ValueError(
            f"object shift needs the batch's {missing} (data.make_batch of a store's "
            f"segments and labels); the batch has {sorted(batch)}"
        )
    b = batch["points"].shape[0]
    xy = jax.random.uniform(key, (b, 2), minval=-max_shift, maxval=max_shift)
    d = jnp.concatenate([xy, jnp.zeros((b, 1))], axis=-1)  # (B, 3)
    group = batch["point_group"]
    arm_w = batch["follow_proprio"]  # (B, 2)
    left, right = group == observation.SEGMENT_LEFT_ARM, group == observation.SEGMENT_RIGHT_ARM
    arm_points = jnp.where(left, arm_w[:, :1], jnp.where(right, arm_w[:, 1:], 0.0))
    point_w = jnp.where(group == observation.OBJECT_SEGMENT_OFFSET, 1.0, arm_points)
    out = dict(batch)

    def moved(x, w):  # x (..., >=3) positions first, w broadcast to x[..., 0]
        d_b = d.reshape((b,) + (1,) * (x.ndim - 2) + (3,))
        return x.at[..., :3].add((w[..., None] * d_b).astype(x.dtype))

    out["points"] = moved(batch["points"], point_w)
    for name in ("query_points", "pointflow"):
        if name in batch:
            out[name] = moved(batch[name], jnp.ones(batch[name].shape[:-1]))
    out["proprio"] = moved(batch["proprio"], arm_w)
    for name in ("keyposes", "actions"):
        if name in batch:
            out[name] = moved(batch[name], batch[f"follow_{name}"])
    return out


def hue_rotation(angle: jax.Array) -> jax.Array:
    """(...,) angles (rad) -> (..., 3, 3) rotations of RGB space about the grey axis.

    Rotating a colour about (1, 1, 1)/sqrt(3) turns its hue by ``angle`` and keeps its
    brightness (the mean of R, G, B) and its distance from grey: red goes through
    yellow, green, cyan, blue and magenta back to red over one turn; greys stay.
    """
    cos, sin = jnp.cos(angle)[..., None, None], jnp.sin(angle)[..., None, None]
    axis = jnp.full((3,), 1.0 / jnp.sqrt(3.0), jnp.float32)
    outer = jnp.outer(axis, axis)
    cross = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                       [-axis[1], axis[0], 0.0]])  # fmt: skip
    return cos * jnp.eye(3) + sin * cross + (1.0 - cos) * outer


def _turn_and_light(colors, hue_key, light_key, max_hue: float, lo: float, hi: float):
    """(B, N, 3) colours -> the same, each sample turned by one hue angle U(-max_hue,
    max_hue) (:func:`hue_rotation`) and scaled by one factor U(lo, hi); not clipped."""
    b = colors.shape[0]
    angle = jax.random.uniform(hue_key, (b,), colors.dtype, -max_hue, max_hue)
    factor = jax.random.uniform(light_key, (b, 1, 1), colors.dtype, lo, hi)
    turned = jnp.einsum("bij,bnj->bni", hue_rotation(angle).astype(colors.dtype), colors)
    return turned * factor


def jitter_colors(
    batch: dict, key: jax.Array, brightness: tuple[float, float] = (1.0, 1.0),
    max_hue: float = 0.0, point_std: float = 0.0,
) -> dict:  # fmt: skip
    """``batch`` with its point colours changed per sample (one scene, one light).

    Per sample (one observation): a hue rotation by U(-max_hue, max_hue) rad
    (:func:`hue_rotation`), then a brightness factor U(*brightness) on every point;
    then per point N(0, point_std^2) per channel; clipped to [0, 1]. The defaults
    return ``batch`` itself.

    Args:
      batch: training batch with ``features`` (B, N, 3) colours in [0, 1].
      key: PRNG key.
      brightness: (lo, hi) range of the factor, 0 < lo <= hi.
      max_hue: largest hue rotation (rad), >= 0.
      point_std: per-point colour noise, >= 0.
    """
    lo, hi = float(brightness[0]), float(brightness[1])
    if not 0.0 < lo <= hi:
        raise ValueError(f"brightness range must satisfy 0 < lo <= hi, got {brightness}")
    if max_hue < 0 or point_std < 0:
        raise ValueError(f"max_hue and point_std must be >= 0, got {max_hue}, {point_std}")
    if lo == hi == 1.0 and max_hue == 0 and point_std == 0:
        return batch
    colors = batch["features"]
    if colors.shape[-1] != 3:
        raise ValueError(f"colour jitter needs 3-channel colour features, got {colors.shape}")
    hue_key, light_key, noise_key = jax.random.split(key, 3)
    colors = _turn_and_light(colors, hue_key, light_key, max_hue, lo, hi)
    if point_std:
        colors = colors + point_std * jax.random.normal(noise_key, colors.shape, colors.dtype)
    return {**batch, "features": jnp.clip(colors, 0.0, 1.0)}


def jitter_object_colors(
    batch: dict, key: jax.Array, max_hue: float = 0.0, brightness: tuple[float, float] = (1.0, 1.0),
    fraction: float = 1.0,
) -> dict:  # fmt: skip
    """``batch`` with its tracked object's point colours changed per sample.

    Per sample: a hue rotation by U(-max_hue, max_hue) rad (:func:`hue_rotation`) and a
    brightness factor U(*brightness) (which may exceed 1), applied to the points where
    ``batch["object_mask"]`` is set, then clipped to [0, 1]; every other point keeps its
    colour exactly. With ``fraction`` < 1 each sample is recoloured with that probability
    and otherwise kept as it is, so the object's own colour stays among the training
    inputs. The defaults return ``batch`` itself.

    Args:
      batch: training batch with ``features`` (B, N, 3) colours in [0, 1] and
        ``object_mask`` (B, N) bool (``data.make_batch``).
      key: PRNG key.
      max_hue: largest hue rotation (rad), >= 0.
      brightness: (lo, hi) range of the factor, 0 < lo <= hi.
      fraction: the share of samples recoloured, in [0, 1]; 1 draws exactly what it
        drew before the knob existed (the same keys), 0 returns ``batch`` itself.
    """
    lo, hi = float(brightness[0]), float(brightness[1])
    if not 0.0 < lo <= hi:
        raise ValueError(f"object brightness range must satisfy 0 < lo <= hi, got {brightness}")
    if max_hue < 0:
        raise ValueError(f"object max_hue must be >= 0, got {max_hue}")
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"object jitter fraction must be in [0, 1], got {fraction}")
    if (lo == hi == 1.0 and max_hue == 0) or fraction == 0:
        return batch
    if "object_mask" not in batch:
        raise ValueError(
            "object colour jitter needs the batch's 'object_mask' (the tracked object's "
            f"points, data.make_batch); the batch has {sorted(batch)}"
        )
    colors, mask = batch["features"], batch["object_mask"]
    if colors.shape[-1] != 3 or mask.shape != colors.shape[:-1]:
        raise ValueError(
            f"object colour jitter needs (B, N, 3) colours and a (B, N) mask, got "
            f"{colors.shape} and {mask.shape}"
        )
    hue_key, light_key = jax.random.split(key)
    turned = jnp.clip(_turn_and_light(colors, hue_key, light_key, max_hue, lo, hi), 0.0, 1.0)
    if fraction < 1.0:  # a key of its own, so the angles and factors are the ones above
        chosen = jax.random.bernoulli(jax.random.fold_in(key, 1), fraction, mask.shape[:1])
        mask = mask & chosen[:, None]
    return {**batch, "features": jnp.where(mask[..., None], turned, colors)}
