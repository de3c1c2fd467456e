"""Generalisation variants: what the policy sees changes, the task and its success check do not.

The paper tests generalisation on real robots with unseen objects, changed lighting and
distractors (its Appendix tables). Here each is an env config value ``variant=<name>``,
applied by `envs_mjx.base.make_env` on top of any task:

=================  ===============  ===========================================================
name               group            what changes
=================  ===============  ===========================================================
default            --               nothing
unseen_color       unseen_object    the manipulated object (the task's tracked object, with its
                                    child parts) is drawn in another colour
unseen_size        unseen_object    the manipulated object's size keys (``TaskDef.size_keys``)
                                    are scaled by ``UNSEEN_SCALE``; the expert and the success
                                    check read the same config, so they follow the new size
lighting_dark      lighting         every rendered colour is darkened by a constant factor
lighting_flicker   lighting         a new random brightness factor every observation
distractors_few    distractors      ``2`` extra objects of other shapes and colours on the table
distractors_many   distractors      ``5`` of them
=================  ===============  ===========================================================

Distractors are visual only (mocap bodies whose geoms have no contacts), placed at random per
episode in slots along the table's two side strips, outside every task's work area, so they
cannot block or disturb the task; they are background (segment 0) in the point cloud. Only
``unseen_size`` changes the physics; in every other variant the expert's trajectories, and
hence its success, are those of the default scene (tests/envs_mjx/test_variants.py checks it).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np

from envs_mjx import quaternions, scene

DEFAULT = "default"
UNSEEN_COLOR_RGB = (0.55, 0.20, 0.80)  # violet: no task object uses it
UNSEEN_SCALE = 0.85
DARK_BRIGHTNESS = 0.45
FLICKER_RANGE = (0.35, 1.0)  # uniform per-observation brightness factor
DISTRACTOR_PREFIX = "distractor/"

# Slots for distractors: 3 along x times 2 sides (|y| in the strip), shuffled per episode,
# each distractor jittered inside its slot. The strip is outside every task's work area
# (objects, fixtures and their randomisation stay within |y| < 0.34 of the table centre).
_SLOT_X = ((0.30, 0.47), (0.49, 0.66), (0.68, 0.85))
_SLOT_ABS_Y = (0.39, 0.53)
NUM_SLOTS = 2 * len(_SLOT_X)
# (type, size, rgba) of the distractor geoms, in order; mjx.ray sees all three types.
_BOX, _SPHERE, _CAPSULE = (
    mujoco.mjtGeom.mjGEOM_BOX,
    mujoco.mjtGeom.mjGEOM_SPHERE,
    mujoco.mjtGeom.mjGEOM_CAPSULE,
)
_DISTRACTOR_GEOMS = (
    (_BOX, (0.030, 0.020, 0.030), (0.10, 0.65, 0.25, 1.0)),
    (_SPHERE, (0.032, 0.0, 0.0), (0.95, 0.80, 0.10, 1.0)),
    (_CAPSULE, (0.018, 0.040, 0.0), (0.10, 0.70, 0.75, 1.0)),  # lying along its local x
    (_BOX, (0.040, 0.040, 0.015), (0.90, 0.45, 0.65, 1.0)),
    (_SPHERE, (0.025, 0.0, 0.0), (0.35, 0.25, 0.15, 1.0)),
)


@dataclasses.dataclass(frozen=True)
class Variant:
    """What a variant changes (the defaults change nothing)."""

    name: str = DEFAULT
    group: str = ""
    object_rgb: tuple[float, float, float] | None = None
    size_scale: float = 1.0
    brightness: float = 1.0
    flicker: tuple[float, float] | None = None
    num_distractors: int = 0


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(),
        Variant("unseen_color", "unseen_object", object_rgb=UNSEEN_COLOR_RGB),
        Variant("unseen_size", "unseen_object", size_scale=UNSEEN_SCALE),
        Variant("lighting_dark", "lighting", brightness=DARK_BRIGHTNESS),
        Variant("lighting_flicker", "lighting", flicker=FLICKER_RANGE),
        Variant("distractors_few", "distractors", num_distractors=2),
        Variant("distractors_many", "distractors", num_distractors=5),
    )
}
ALL_VARIANTS: tuple[str, ...] = tuple(VARIANTS)
GROUPS: dict[str, tuple[str, ...]] = {
    g: tuple(n for n, v in VARIANTS.items() if v.group == g)
    for g in ("unseen_object", "lighting", "distractors")
}


def get(name: str) -> Variant:
    """The Variant called ``name`` (ValueError listing the valid names otherwise)."""
    if name not in VARIANTS:
        raise ValueError(
            f"unknown variant {name!r}; valid variants: {', '.join(ALL_VARIANTS)} "
            f"(groups: {', '.join(f'{g}={list(v)}' for g, v in GROUPS.items())})"
        )
    return VARIANTS[name]


def expand(names) -> tuple[str, ...]:
    """Variant names with group names (``lighting``) expanded and ``all`` meaning every one."""
    out: list[str] = []
    for name in names:
        if name == "all":
            out.extend(ALL_VARIANTS)
        elif name in GROUPS:
            out.extend(GROUPS[name])
        else:
            out.append(get(name).name)
    return tuple(dict.fromkeys(out))


def scaled_config(
    config: ml_collections.ConfigDict, size_keys: tuple[str, ...], variant: Variant
) -> ml_collections.ConfigDict:
    """A copy of ``config`` with the ``size_keys`` values (floats or float tuples) scaled."""
    return scale_sizes(config, size_keys, variant.size_scale, who=f"variant {variant.name!r}")


def scale_sizes(
    config: ml_collections.ConfigDict, size_keys: tuple[str, ...], scale: float,
    who: str = "scaling the object's size",
) -> ml_collections.ConfigDict:  # fmt: skip
    """A copy of ``config`` with the ``size_keys`` values (floats or tuples) times ``scale``
    (``who`` names the caller in the error for a task without size_keys)."""
    config = ml_collections.ConfigDict(config)
    if scale == 1.0:
        return config
    if not size_keys:
        raise ValueError(f"{who} needs the task to name its size_keys")
    for key in size_keys:
        value = config[key]
        if isinstance(value, (tuple, list)):
            config[key] = tuple(float(x) * scale for x in value)
        else:
            config[key] = float(value) * scale
    return config


def add_distractors(spec: mujoco.MjSpec, num: int) -> list[str]:
    """Adds ``num`` contact-free mocap bodies with one geom each; returns their body names."""
    if not 0 <= num <= min(len(_DISTRACTOR_GEOMS), NUM_SLOTS):
        raise ValueError(f"at most {len(_DISTRACTOR_GEOMS)} distractors, got {num}")
    names = []
    for i, (geom_type, size, rgba) in enumerate(_DISTRACTOR_GEOMS[:num]):
        name = f"{DISTRACTOR_PREFIX}{i}"
        body = spec.worldbody.add_body(name=name, mocap=True, pos=[0.5, 0.45, 1.0])
        kw = {"quat": [0.7071068, 0.0, 0.7071068, 0.0]} if geom_type == _CAPSULE else {}
        body.add_geom(
            name=f"{name}_geom",
            type=geom_type,
            size=list(size),
            rgba=list(rgba),
            contype=0,
            conaffinity=0,
            **kw,
        )
        names.append(name)
    return names


def distractor_rest_height(index: int) -> float:
    """Height of distractor ``index``'s body above the table top when it rests on it (m)."""
    geom_type, size, _ = _DISTRACTOR_GEOMS[index]
    if geom_type == _BOX:
        return float(size[2])
    return float(size[0])  # sphere radius, or a lying capsule's radius


def distractor_poses(key: jax.Array, num: int) -> tuple[jax.Array, jax.Array]:
    """Random resting poses of ``num`` distractors in distinct slots.

    Returns:
      positions (num, 3) and wxyz quaternions (num, 4) (a random yaw each).
    """
    k_slot, k_jit, k_yaw = jax.random.split(key, 3)
    slots = jax.random.permutation(k_slot, NUM_SLOTS)[:num]
    x_lo = jnp.asarray([lo for lo, _ in _SLOT_X])[slots % len(_SLOT_X)]
    x_hi = jnp.asarray([hi for _, hi in _SLOT_X])[slots % len(_SLOT_X)]
    side = jnp.where(slots < len(_SLOT_X), 1.0, -1.0)
    u = jax.random.uniform(k_jit, (num, 2))
    x = x_lo + (x_hi - x_lo) * u[:, 0]
    y = side * (_SLOT_ABS_Y[0] + (_SLOT_ABS_Y[1] - _SLOT_ABS_Y[0]) * u[:, 1])
    z = scene.TABLE_TOP_Z + jnp.asarray([distractor_rest_height(i) for i in range(num)])
    yaw = jax.random.uniform(k_yaw, (num,), minval=-jnp.pi, maxval=jnp.pi)
    return jnp.stack([x, y, z], axis=-1), quaternions.yaw_quat_wxyz(yaw)


def recolor(m: mujoco.MjModel, geom_segment: np.ndarray, segment: int, rgb) -> np.ndarray:
    """Paints every geom of entity ``segment`` with ``rgb`` (in place); returns their ids."""
    geoms = np.flatnonzero(np.asarray(geom_segment) == segment)
    if geoms.size == 0:
        raise ValueError(f"no geom has segment {segment}")
    m.geom_rgba[geoms, :3] = rgb
    m.geom_matid[geoms] = -1  # the geom colour, not a material's, is what cameras see
    return geoms


def brightness(variant: Variant, key: jax.Array) -> float | jax.Array:
    """The brightness factor of one observation (a constant unless the variant flickers)."""
    if variant.flicker is None:
        return variant.brightness
    lo, hi = variant.flicker
    return jax.random.uniform(key, (), minval=lo, maxval=hi) * variant.brightness
