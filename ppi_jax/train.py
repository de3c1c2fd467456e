"""The trainer: ``train_and_evaluate(config, workdir)``.

One jitted, donated step updates a :class:`TrainState` and returns metrics
(the loss terms, gradient / update / parameter norms and the learning rate).
Optimiser (REFERENCE.md section 2): AdamW (lr 1e-4, betas 0.95 / 0.999,
weight decay 1e-6, no clipping) on a linear warm-up + cosine decay schedule;
EMA of the weights with the diffusers warm-up rule

    decay(k) = min(ema_max, 1 - (1 + k) ** -ema_power),   ema <- decay * ema + (1 - decay) * params

where k counts the updates made before this one (so the first update copies
the weights). Data parallel over all local devices: a 1-D ``Mesh`` named
``data``, the batch sharded along it, parameters and optimizer state
replicated; XLA inserts the gradient all-reduce.

PRNG: ``key(seed)`` is split into named keys (``init``, ``train``, ``val``)
once; the step's loss noise is ``fold_in(train, step)``. Data order is a pure
function of (seed, step) (``ppi_jax.data``), so resuming from a checkpoint
reproduces the uninterrupted run.

Outputs in ``workdir``: ``config.json``, ``model_config.json`` and
``normalizer.json`` (the policy spec), ``store.json`` (the store's identity),
``metrics.jsonl`` and ``checkpoints/`` (``ppi_jax.checkpoint``). Rerunning with
the same config and workdir resumes: from the newest checkpoint that restores
(a damaged newer one is warned about and set aside), with a last log line cut
short by a crash dropped (warned about), and only on the same store (a store
extended or regenerated since is refused, errors.RunDirError).
"""

from __future__ import annotations

import collections
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from ppi_jax import augment, checkpoint, data, errors, labels, presets
from ppi_jax import policy as policy_lib

TRAIN_SECTIONS = ("seed", "model", "data", "train")
# Config fields that may change between a run and its resumption.
RESUME_MAY_CHANGE = (
    "train.progress",
    "train.log_every",
    "train.async_checkpoint",
    "train.eval_every",
)


def default_config() -> ml_collections.ConfigDict:
    """Trainer defaults (REFERENCE.md section 2); ``model`` is the ``cpu`` preset."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.model = presets.model_config("cpu")
    c.data = ml_collections.ConfigDict(
        dict(
            path="",
            # Further stores of the same task whose episodes join path's (demonstrations
            # of other object sizes, say); the evaluation scene stays path's.
            extra_paths=(),
            episodes_per_store=0,  # > 0: only the first this many episodes of each store
            val_fraction=0.2,  # of the episodes, held out for the validation loss
            # Seed of that split and of the validation loss's frames and noise; < 0: the
            # run's seed (a training seed then also picks which episodes are held out, and
            # val losses of two seeds are two estimators), >= 0: one split and one
            # validation loss for every training seed, so their val losses compare.
            split_seed=-1,
            cooldown=10,  # keyframe stop cooldown (PPI: 10)
            pad_to=10,  # keyframes per episode after padding
            # How the extra frames are placed: "linspace" over the non-keyframe steps (the
            # authors' rule) or "bisect" (split the largest gaps; labels.pad_keyframes).
            keyframe_padding="linspace",
            vel_threshold=0.1,  # joint speed below which an arm counts as stopped
            arm_joints=7,  # arm joints per arm in joint_vel (the rest are fingers)
            normalizer="data",  # "data": fit to the training episodes; "crop": env crop box
            # Policy-input crop box (world units), applied before subsampling;
            # () keeps every stored point. Inference must apply the same box.
            crop_lo=(),
            crop_hi=(),
            prefetch=2,  # batches assembled ahead on a host thread
        )
    )
    c.train = ml_collections.ConfigDict(
        dict(
            batch_size=64,  # global, split over the local devices
            num_steps=100_000,
            learning_rate=1e-4,
            b1=0.95,
            b2=0.999,
            eps=1e-8,
            weight_decay=1e-6,
            warmup_steps=500,
            end_lr_fraction=0.0,  # cosine decays to this fraction of the peak
            ema_power=0.75,
            ema_max=0.9999,
            log_every=100,
            checkpoint_every=2000,  # also the validation interval
            # Closed-loop success every this many steps (a multiple of
            # checkpoint_every; 0: never) through the caller's ``evaluate``.
            eval_every=0,
            val_batches=16,  # cap on validation batches per evaluation
            # Std (world units) of Gaussian noise on the observed hand positions of each
            # training batch (ppi_jax.augment.perturb_proprio); 0: none. Not in validation.
            proprio_noise=0.0,
            # Half-width (world units) of a random horizontal offset per training sample
            # added to all its positions, inputs and targets (ppi_jax.augment.
            # translate_scene); 0: none. Not in validation.
            translate_max=0.0,
            # Half-width (world units) of a random horizontal move of the objects per
            # training sample, the hands' poses and targets moved by the share of it the
            # expert would have followed (ppi_jax.augment.shift_objects); 0: none. Not in
            # validation.
            object_shift_max=0.0,
            # Colour jitter of each training sample (ppi_jax.augment.jitter_colors): a
            # brightness factor in [color_brightness_min, 1], a hue rotation of up to
            # color_max_hue rad, per-point noise of std color_point_std; the defaults
            # change nothing. Not in validation.
            color_brightness_min=1.0,
            color_max_hue=0.0,
            color_point_std=0.0,
            # The same on the tracked object's points alone (ppi_jax.augment.
            # jitter_object_colors): a hue rotation of up to object_max_hue rad and a
            # brightness factor in [object_brightness_min, object_brightness_max] per
            # sample; the defaults change nothing. Not in validation.
            object_max_hue=0.0,
            object_brightness_min=1.0,
            object_brightness_max=1.0,
            # The share of samples whose object is recoloured (the rest keep its colour).
            object_jitter_fraction=1.0,
            progress=True,  # tqdm bar
            async_checkpoint=True,
        )
    )
    return c


# ------------------------------------------------------------------------ validation
def _keys(d) -> set:
    return set(d.keys())


def check_keys(config, reference, prefix: str = "") -> None:
    """Raises ConfigError for any key of ``config`` missing from ``reference`` (recursively)."""
    unknown = sorted(_keys(config) - _keys(reference))
    if unknown:
        where = prefix.rstrip(".") or "config"
        raise errors.ConfigError(
            f"unknown config key(s) {[prefix + k for k in unknown]} in {where}; "
            f"valid: {sorted(_keys(reference))}"
        )
    for key in _keys(config):
        sub, ref = config[key], reference[key]
        if isinstance(ref, ml_collections.ConfigDict | dict) and not key == "sa_levels":
            if not isinstance(sub, ml_collections.ConfigDict | dict):
                raise errors.ConfigError(f"config.{prefix}{key} must be a section, got {sub!r}")
            check_keys(sub, ref, f"{prefix}{key}.")


def _number(value, name: str, *, integer: bool = False, lo=None, hi=None, lo_open=False):
    is_int = isinstance(value, int | np.integer) and not isinstance(value, bool)
    ok_type = is_int if integer else (is_int or isinstance(value, float | np.floating))
    if not ok_type:
        kind = "an int" if integer else "a number"
        raise errors.ConfigError(f"config.{name} must be {kind}, got {value!r}")
    if not math.isfinite(float(value)):
        raise errors.ConfigError(f"config.{name} must be finite, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise errors.ConfigError(f"config.{name}={value!r} must be {'>' if lo_open else '>='} {lo}")
    if hi is not None and value > hi:
        raise errors.ConfigError(f"config.{name}={value!r} must be <= {hi}")


def validate_config(config, num_devices: int | None = None) -> None:
    """Checks the trainer's sections (``seed, model, data, train``) before any work.

    Raises errors.ConfigError (a ValueError) naming the key for unknown keys, wrong types and bad
    values. Other top-level sections (task, eval, ...) belong to the caller.
    """
    for section in TRAIN_SECTIONS:
        if section not in config:
            raise errors.ConfigError(
                f"config lacks the {section!r} section; has {sorted(_keys(config))}"
            )
    ref = default_config()
    _number(config.seed, "seed", integer=True, lo=0)
    m = config.model
    if m.get("preset") not in presets.PRESETS or m.get("variant") not in presets.VARIANTS:
        raise errors.ConfigError(
            f"config.model.preset={m.get('preset')!r} / variant={m.get('variant')!r}; valid "
            f"presets {presets.PRESETS}, variants {tuple(presets.VARIANTS)}"
        )
    check_keys(m, presets.model_config(m.preset, m.variant), "model.")
    check_keys(config.data, ref.data, "data.")
    check_keys(config.train, ref.train, "train.")
    # Sizes first: the PointNet++ checks below would report a zero size as a level's.
    for name in ("num_points", "num_query", "num_keyposes", "horizon", "feature_dim", "lang_dim"):
        _number(m.get(name), f"model.{name}", integer=True, lo=1)
    try:
        presets.validate(m)
    except ValueError as error:
        raise errors.ConfigError(str(error)) from None
    d, t = config.data, config.train
    if not isinstance(d.path, str) or not d.path:
        raise errors.ConfigError(
            f"config.data.path must name a demonstration store, got {d.path!r}"
        )
    extra = d.get("extra_paths", ())
    if not isinstance(extra, tuple | list) or not all(isinstance(p, str) and p for p in extra):
        raise errors.ConfigError(
            f"config.data.extra_paths must be a list of store paths, got {extra!r}"
        )
    _number(d.get("episodes_per_store", 0), "data.episodes_per_store", integer=True, lo=0)
    _number(d.val_fraction, "data.val_fraction", lo=0.0, hi=0.99)
    _number(d.get("split_seed", -1), "data.split_seed", integer=True)
    for name in ("cooldown", "pad_to"):
        _number(d[name], f"data.{name}", integer=True, lo=0)
    _number(d.vel_threshold, "data.vel_threshold", lo=0.0, lo_open=True)
    _number(d.arm_joints, "data.arm_joints", integer=True, lo=1)
    _number(d.prefetch, "data.prefetch", integer=True, lo=1)
    data.input_crop(d)  # raises for a malformed box
    if d.keyframe_padding not in labels.PADDINGS:
        raise errors.ConfigError(
            f"data.keyframe_padding={d.keyframe_padding!r}; valid: {labels.PADDINGS}"
        )
    if d.normalizer not in data.NORMALIZER_MODES:
        raise errors.ConfigError(
            f"config.data.normalizer={d.normalizer!r}; valid {data.NORMALIZER_MODES}"
        )
    for name in ("batch_size", "num_steps", "log_every", "checkpoint_every"):
        _number(t[name], f"train.{name}", integer=True, lo=1)
    for name in ("warmup_steps", "val_batches", "eval_every"):
        _number(t[name], f"train.{name}", integer=True, lo=0)
    if t.eval_every % t.checkpoint_every:
        raise errors.ConfigError(
            f"config.train.eval_every={t.eval_every} must be a multiple of "
            f"checkpoint_every={t.checkpoint_every} (success is stored with the checkpoint)"
        )
    if t.warmup_steps >= t.num_steps:
        raise errors.ConfigError(
            f"config.train.warmup_steps={t.warmup_steps} must be < num_steps={t.num_steps}"
        )
    _number(t.learning_rate, "train.learning_rate", lo=0.0, lo_open=True)
    for name in ("b1", "b2", "ema_max"):
        _number(t[name], f"train.{name}", lo=0.0, hi=1.0)
        if t[name] >= 1.0:
            raise errors.ConfigError(f"config.train.{name}={t[name]} must be < 1")
    _number(t.eps, "train.eps", lo=0.0, lo_open=True)
    _number(t.weight_decay, "train.weight_decay", lo=0.0)
    _number(t.end_lr_fraction, "train.end_lr_fraction", lo=0.0, hi=1.0)
    _number(t.ema_power, "train.ema_power", lo=0.0, lo_open=True)
    _number(t.proprio_noise, "train.proprio_noise", lo=0.0)
    _number(t.get("translate_max", 0.0), "train.translate_max", lo=0.0)
    _number(t.get("object_shift_max", 0.0), "train.object_shift_max", lo=0.0)
    _number(t.color_brightness_min, "train.color_brightness_min", lo=1e-3, hi=1.0)
    _number(t.color_max_hue, "train.color_max_hue", lo=0.0)
    _number(t.color_point_std, "train.color_point_std", lo=0.0)
    _number(t.object_max_hue, "train.object_max_hue", lo=0.0)
    _number(t.object_brightness_min, "train.object_brightness_min", lo=1e-3)
    _number(t.object_brightness_max, "train.object_brightness_max", lo=1e-3)
    _number(t.object_jitter_fraction, "train.object_jitter_fraction", lo=0.0, hi=1.0)
    if t.object_brightness_min > t.object_brightness_max:
        raise errors.ConfigError(
            f"config.train.object_brightness_min={t.object_brightness_min} must be <= "
            f"object_brightness_max={t.object_brightness_max}"
        )
    for name in ("progress", "async_checkpoint"):
        if not isinstance(t[name], bool):
            raise errors.ConfigError(f"config.train.{name} must be a bool, got {t[name]!r}")
    if num_devices is not None and t.batch_size % num_devices:
        raise errors.ConfigError(
            f"config.train.batch_size={t.batch_size} must be divisible by the "
            f"{num_devices} local devices"
        )


# ------------------------------------------------------------------------ the state
@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32, updates made so far
    params: Any
    ema_params: Any
    opt_state: Any


def split_seed(config) -> int:
    """The seed of the train / validation split and of the validation loss's frames and
    noise: ``data.split_seed``, or the run's seed where it is negative (or absent, as in
    the configs of older run directories)."""
    chosen = int(config.data.get("split_seed", -1))
    return int(config.seed) if chosen < 0 else chosen


def validation_key(seed: int) -> jax.Array:
    """The noise key of the validation loss of split seed ``seed`` (batch i folds in i):
    the third of ``split(PRNGKey(seed), 3)``, whose first two initialise and train a run of
    that seed."""
    return jax.random.split(jax.random.PRNGKey(int(seed)), 3)[2]


def learning_rate_schedule(t) -> optax.Schedule:
    """Linear warm-up from 0 to the peak, then cosine decay to ``end_lr_fraction * peak``."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=float(t.learning_rate),
        warmup_steps=int(t.warmup_steps),
        decay_steps=int(t.num_steps),
        end_value=float(t.learning_rate) * float(t.end_lr_fraction),
    )


def make_optimizer(t) -> optax.GradientTransformation:
    return optax.adamw(
        learning_rate_schedule(t),
        b1=float(t.b1),
        b2=float(t.b2),
        eps=float(t.eps),
        weight_decay=float(t.weight_decay),
    )


def ema_decay(step, power: float, max_decay: float):
    """diffusers' EMA warm-up: min(max, 1 - (1 + step) ** -power); 0 at step 0."""
    step = jnp.asarray(step, jnp.float32)
    return jnp.minimum(max_decay, 1.0 - (1.0 + step) ** (-power))


# Folded into a step's key for its input augmentation (the loss keeps the step key itself,
# so runs without augmentation draw exactly the noise they drew before it existed).
AUGMENT_KEY_SALT = 0xA06


def make_train_step(loss_fn: Callable, tx: optax.GradientTransformation, t, train_key):
    """``step(state, batch) -> (state, metrics)``, not yet jitted.

    ``loss_fn(params, batch, key) -> (loss, metrics)`` (``Policy.loss``). With
    ``t.proprio_noise > 0`` the batch's proprio positions are perturbed first
    (``augment.perturb_proprio``), with the ``t.color_*`` settings its colours
    jittered (``augment.jitter_colors``), with the ``t.object_*`` settings its
    tracked object's colours (``augment.jitter_object_colors``), and with
    ``t.translate_max > 0`` every sample moved by a horizontal offset
    (``augment.translate_scene``), with ``t.object_shift_max > 0`` its objects
    (``augment.shift_objects``). The batch's ``data.TRAINING_ONLY`` entries never reach
    ``loss_fn``.
    """
    schedule = learning_rate_schedule(t)
    power, max_decay = float(t.ema_power), float(t.ema_max)
    proprio_noise = float(t.proprio_noise)
    jitter = dict(brightness=(float(t.color_brightness_min), 1.0),
                  max_hue=float(t.color_max_hue), point_std=float(t.color_point_std))  # fmt: skip
    object_jitter = dict(max_hue=float(t.object_max_hue), brightness=(
        float(t.object_brightness_min), float(t.object_brightness_max)),
        fraction=float(t.object_jitter_fraction))  # fmt: skip
    translate_max = float(t.get("translate_max", 0.0))
    object_shift_max = float(t.get("object_shift_max", 0.0))

    def step(state: TrainState, batch: dict):
        key = jax.random.fold_in(train_key, state.step)
        aug_key = jax.random.fold_in(key, AUGMENT_KEY_SALT)
        batch = augment.perturb_proprio(batch, aug_key, proprio_noise)
        # A key of its own, so that the proprio noise draws what it drew without jitter.
        batch = augment.jitter_colors(batch, jax.random.fold_in(aug_key, 1), **jitter)
        batch = augment.jitter_object_colors(batch, jax.random.fold_in(aug_key, 2), **object_jitter)
        batch = augment.translate_scene(batch, jax.random.fold_in(aug_key, 3), translate_max)
        batch = augment.shift_objects(batch, jax.random.fold_in(aug_key, 4), object_shift_max)
        batch = {k: v for k, v in batch.items() if k not in data.TRAINING_ONLY}
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (_, metrics), grads = grad_fn(state.params, batch, key)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        decay = ema_decay(state.step, power, max_decay)
        ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, params)
        metrics = dict(
            metrics,
            grad_norm=optax.tree.norm(grads),
            update_norm=optax.tree.norm(updates),
            param_norm=optax.tree.norm(params),
            lr=schedule(state.step),
            ema_decay=decay,
        )
        new = TrainState(step=state.step + 1, params=params, ema_params=ema, opt_state=opt_state)
        return new, metrics

    return step


def make_mesh(devices=None) -> Mesh:
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("data",))


# --------------------------------------------------------------------------- helpers
def _config_for_resume(config) -> dict:
    """The trainer sections as a plain dict, minus the fields allowed to change."""
    d = {k: config[k].to_dict() if hasattr(config[k], "to_dict") else config[k] for k in
         TRAIN_SECTIONS}  # fmt: skip
    d = json.loads(json.dumps(d, default=list))
    for dotted in RESUME_MAY_CHANGE:
        section, key = dotted.split(".")
        d[section].pop(key, None)
    return d


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _with_defaults(old: dict, reference: dict) -> dict:
    """``old`` with the keys it lacks taken from ``reference`` (nested dicts merged)."""
    out = dict(old)
    for key, value in reference.items():
        if key not in out:
            out[key] = value
        elif isinstance(out[key], dict) and isinstance(value, dict):
            out[key] = _with_defaults(out[key], value)
    return out


def resume_reference(old) -> dict:
    """The trainer's defaults for a stored config's preset and variant, as
    ``_config_for_resume`` lays them out: what a key means in a run whose config was
    written before the key existed (a new key's default keeps the old behaviour)."""
    ref = default_config()
    model = old.get("model", {})
    preset, variant = model.get("preset"), model.get("variant")
    if preset in presets.PRESETS and variant in presets.VARIANTS:
        ref.model = presets.model_config(preset, variant)
    return _config_for_resume(ref)


def write_config(workdir: str, config) -> None:
    """Writes ``config.json``; on resume, refuses a config that changes the run.

    A key that the stored config lacks (written by code older than the key) counts as
    its default, so adding a config key with a behaviour-keeping default does not lock
    earlier runs out of resuming.
    """
    path = os.path.join(workdir, "config.json")
    new = json.loads(config.to_json(sort_keys=True))
    if os.path.exists(path) and os.path.isdir(checkpoint.checkpoint_dir(workdir)):
        old = ml_collections.ConfigDict(errors.read_json(path, "the run's config"))
        stored = _with_defaults(_config_for_resume(old), resume_reference(old))
        changed = _diff_keys(stored, _config_for_resume(config))
        if changed:
            raise errors.ConfigError(
                f"{workdir} holds a run with a different config (changed: {changed}); "
                "use a new --workdir, or the same config to resume"
            )
    errors.write_json_atomic(path, new, indent=2, sort_keys=True)


STORE_RECORD = "store.json"


def _has_checkpoints(workdir: str) -> bool:
    directory = checkpoint.checkpoint_dir(workdir)
    return os.path.isdir(directory) and any(name.isdigit() for name in os.listdir(directory))


def record_store(workdir: str, path: str, identity: dict) -> None:
    """Writes ``workdir/store.json`` (``data.store_identity`` of the training store); a
    run that resumes from a checkpoint refuses a store whose identity changed."""
    file = os.path.join(workdir, STORE_RECORD)
    if _has_checkpoints(workdir) and os.path.exists(file):
        old = errors.read_json(file, "the record of the run's store")
        changed = []
        order = ["task", "num_episodes", "num_frames", "arrays", "episode_ends_sha256"]
        for key in order + sorted((set(old) | set(identity)) - set(order)):
            if key == "path" or old.get(key) == identity.get(key):
                continue
            if key in ("task", "num_episodes", "num_frames"):
                changed.append(f"{key} {old.get(key)!r} -> {identity.get(key)!r}")
            else:
                changed.append(key.removesuffix("_sha256"))
        if changed:
            raise errors.RunDirError(
                f"{path} is not the store {workdir} was trained on (changed: "
                f"{', '.join(changed)}; recorded in {file}): resuming would go on with other "
                "data. Start a new run with a new --workdir, or regenerate the store as it was"
            )
        return
    record = {"path": os.path.abspath(path), **identity}
    errors.write_json_atomic(file, record, indent=2, sort_keys=True)


def _read_jsonl(path: str) -> list[tuple[str, dict]]:
    """(line, record) pairs of a JSON-lines log.

    A last line cut short (a crash or a full disk in mid-write) is dropped with a
    warning; an unreadable line before it raises RunDirError naming file and line.
    """
    with open(path, "rb") as f:
        lines = [(n, ln) for n, ln in enumerate(f.read().decode("utf-8", "replace").split("\n"), 1)
                 if ln.strip()]  # fmt: skip
    out = []
    for i, (number, line) in enumerate(lines):
        try:
            record = json.loads(line)
            if not isinstance(record, dict):
                raise ValueError(f"a JSON {type(record).__name__}, not a record")
        except ValueError as error:
            if i == len(lines) - 1:
                warnings.warn(
                    f"{path}: dropping its last line ({number}), cut short by an interrupted "
                    f"write ({errors.one_line(error)})",
                    stacklevel=3,
                )
                break
            raise errors.RunDirError(
                f"{path}: line {number} is not a JSON record ({errors.one_line(error)}); "
                "delete that line (or the file) to go on"
            ) from error
        out.append((line + "\n", record))
    return out


def _truncate_metrics(path: str, last_step: int) -> None:
    """Drops lines logged after ``last_step`` (by a run that then crashed) and a last line
    cut short; the file is rewritten atomically."""
    if not os.path.exists(path):
        return
    kept = [line for line, record in _read_jsonl(path) if record.get("step", 0) <= last_step]
    tmp = os.path.join(os.path.dirname(os.path.abspath(path)), f".metrics.jsonl.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        f.writelines(kept)
    os.replace(tmp, path)


def _append_jsonl(path: str, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")


# Running sums of the step metrics (one dispatch per step); a NaN anywhere in a
# log interval survives into the sum and is caught at the log step.
_accumulate = jax.jit(lambda a, b: jax.tree.map(jnp.add, a, b))


def _to_host(tree) -> dict:
    return {k: float(v) for k, v in jax.device_get(tree).items()}


def validation_loss(eval_fn, params, batches: list, put, val_key) -> dict | None:
    """Mean metrics over fixed validation batches with fixed noise keys (None if no batch)."""
    if not batches:
        return None
    sums: dict[str, float] = {}
    for i, batch in enumerate(batches):
        metrics = _to_host(eval_fn(params, put(batch), jax.random.fold_in(val_key, i)))
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + v
    return {f"val_{k}": v / len(batches) for k, v in sums.items()}


class Compiled(NamedTuple):
    """The jitted functions of a run (shared by runs of the same config in one process)."""

    policy: policy_lib.Policy
    init: Callable  # example_obs -> TrainState (replicated)
    train_step: Callable  # (state, batch) -> (state, metrics); state donated
    eval_metrics: Callable  # (params, batch, key) -> metrics
    replicated: NamedSharding
    batch_sharding: NamedSharding
    val_key: jax.Array


_COMPILED: collections.OrderedDict = collections.OrderedDict()


def compiled_functions(config, normalizer, mesh: Mesh) -> Compiled:
    """Builds (or reuses) the jitted init / train / eval functions of a config.

    Re-running ``train_and_evaluate`` in the same process (a notebook after an
    interruption, a test) then reuses the compiled programs: the cache key is
    everything they close over (model and optimiser settings, normaliser,
    seed, devices).
    """
    t = config.train
    key = json.dumps(
        {
            "model": json.loads(config.model.to_json(sort_keys=True)),
            "train": {k: t[k] for k in ("batch_size", "num_steps", "learning_rate", "b1", "b2",
                                        "eps", "weight_decay", "warmup_steps", "end_lr_fraction",
                                        "ema_power", "ema_max")},
            "normalizer": normalizer.to_dict(),
            "seed": int(config.seed),
            "split_seed": split_seed(config),
            "devices": [d.id for d in mesh.devices.flat],
        },
        sort_keys=True,
    )  # fmt: skip
    if key in _COMPILED:
        _COMPILED.move_to_end(key)
        return _COMPILED[key]
    policy = policy_lib.make_policy(config.model, normalizer)
    init_key, train_key, _ = jax.random.split(jax.random.PRNGKey(int(config.seed)), 3)
    val_key = validation_key(split_seed(config))
    tx = make_optimizer(t)
    replicated = NamedSharding(mesh, PartitionSpec())
    batch_sharding = NamedSharding(mesh, PartitionSpec("data"))

    def init_state(example_obs):
        params = policy.init(init_key, example_obs)
        return TrainState(
            step=jnp.int32(0), params=params, ema_params=params, opt_state=tx.init(params)
        )

    def eval_metrics(params, batch, key):
        return policy.loss(params, batch, key)[1]

    out = Compiled(
        policy=policy,
        init=jax.jit(init_state, out_shardings=replicated),
        train_step=jax.jit(
            make_train_step(policy.loss, tx, t, train_key),
            in_shardings=(replicated, batch_sharding),
            out_shardings=(replicated, replicated),
            donate_argnums=0,
        ),
        eval_metrics=jax.jit(eval_metrics),
        replicated=replicated,
        batch_sharding=batch_sharding,
        val_key=val_key,
    )
    _COMPILED[key] = out
    while len(_COMPILED) > 2:
        _COMPILED.popitem(last=False)
    return out


# ------------------------------------------------------------------------ the trainer
def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str,
    *,
    callback: Callable[[int, dict], None] | None = None,
    evaluate: Callable[[policy_lib.Policy, Any, int], dict] | None = None,
) -> dict:
    """Trains (or resumes) a PPI policy; validation loss on held-out episodes.

    Args:
      config: sections ``seed, model, data, train`` as in :func:`default_config`.
      workdir: run directory (created); an existing run with the same config resumes.
      callback: called as ``callback(step, record)`` after every log and
        validation record (e.g. for notebooks; tests use it to crash on purpose).
      evaluate: ``evaluate(policy, ema_params, step) -> dict`` with a
        ``success_rate`` in [0, 1], called at every ``train.eval_every``-th step
        and the last (e.g. closed-loop rollouts, ``experiments/train.py``); the
        record goes to ``metrics.jsonl`` as split ``eval`` and the success rate
        ranks the ``best_success`` checkpoint. This library never imports a
        simulator: the caller supplies the function.
    Returns:
      Summary dict: ``step``, ``train_loss``, ``val_loss``, ``best_step``,
      ``success_rate`` (the last evaluation's, or None), ``best_success_step``,
      ``samples_per_s`` (of the last log interval), ``data_wait_fraction`` (share
      of wall time spent waiting for input), ``num_devices``, ``wall_s``.
    """
    start_time = time.perf_counter()
    mesh = make_mesh()
    num_devices = mesh.devices.size
    validate_config(config, num_devices)
    t = config.train
    shift_on = float(config.train.get("object_shift_max", 0.0)) > 0  # its inputs only then
    ds = data.load_dataset(
        config.data.path, config.model, config.data, split_seed(config), with_follow=shift_on
    )
    os.makedirs(workdir, exist_ok=True)
    # The store first: with train_epochs the step budget follows the store, and a changed
    # store would otherwise read as a changed train.num_steps.
    record_store(workdir, config.data.path, ds.identity)
    write_config(workdir, config)
    policy_lib.save_policy_spec(workdir, config.model, ds.normalizer)
    fns = compiled_functions(config, ds.normalizer, mesh)
    replicated, batch_sharding = fns.replicated, fns.batch_sharding
    val_key = fns.val_key
    example = {k: v[:1] for k, v in data.train_batch(ds, 0, t.batch_size, config.seed).items()}
    example_obs = {k: example[k] for k in policy_lib.OBS_KEYS}

    manager = checkpoint.make_manager(workdir, async_save=t.async_checkpoint)
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    if manager.latest_step() is not None:
        abstract = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated),
            jax.eval_shape(fns.init, example_obs),
        )
        restored, _, unreadable = checkpoint.restore_newest_training(
            manager,
            {"params": abstract.params, "opt_state": abstract.opt_state,
             "ema_params": abstract.ema_params},
        )  # fmt: skip
        if unreadable:
            # The run goes on from the newest good step and saves its later steps anew;
            # the damaged ones are kept aside (checkpoint.set_aside) for inspection.
            manager.close()
            checkpoint.set_aside(workdir, unreadable)
            manager = checkpoint.make_manager(workdir, async_save=t.async_checkpoint)
        state = TrainState(
            step=jax.device_put(jnp.int32(restored["step"]), replicated),
            params=restored["params"],
            ema_params=restored["ema_params"],
            opt_state=restored["opt_state"],
        )
        _truncate_metrics(metrics_path, restored["step"])
    else:
        state = fns.init(example_obs)
        _truncate_metrics(metrics_path, 0)
    start_step = int(state.step)
    train_step, eval_fn = fns.train_step, fns.eval_metrics
    val_set = data.val_batches(ds, t.batch_size, t.val_batches, split_seed(config))

    def put(batch):
        return jax.device_put(batch, batch_sharding)

    batches = data.Prefetcher(
        lambda s: data.train_batch(ds, s, t.batch_size, int(config.seed)),
        start=start_step,
        stop=int(t.num_steps),
        size=int(config.data.prefetch),
        put=put,
    )
    bar = tqdm(
        total=int(t.num_steps), initial=start_step, desc="train", unit="step",
        disable=not t.progress, dynamic_ncols=True,
    )  # fmt: skip
    summary: dict[str, Any] = {"num_devices": num_devices, "start_step": start_step}
    acc, count = None, 0
    interval_start, interval_wait, interval_first = time.perf_counter(), 0.0, start_step + 1
    # A run resumed after its last step reports its logged results.
    last_train: dict = _last_record(metrics_path, "train") or {}
    try:
        for step in range(start_step + 1, int(t.num_steps) + 1):
            batch = next(batches)
            state, metrics = train_step(state, batch)
            acc = metrics if acc is None else _accumulate(acc, metrics)
            count += 1
            is_last = step == int(t.num_steps)
            if step % t.log_every == 0 or step % t.checkpoint_every == 0 or is_last:
                means = {k: v / count for k, v in _to_host(acc).items()}
                bad = sorted(k for k, v in means.items() if not math.isfinite(v))
                if bad:
                    raise errors.DivergedError(
                        f"non-finite training metrics {bad} between steps {interval_first} "
                        f"and {step}: {means}; the run diverged (lower "
                        "config.train.learning_rate, or check the data)"
                    )
                elapsed = time.perf_counter() - interval_start
                waited = batches.wait_s - interval_wait
                record = {
                    "step": step,
                    "split": "train",
                    **means,
                    "samples_per_s": count * t.batch_size / max(elapsed, 1e-9),
                    "data_wait_fraction": waited / max(elapsed, 1e-9),
                    "wall_s": time.perf_counter() - start_time,
                }
                _append_jsonl(metrics_path, record)
                last_train = record
                bar.set_postfix(
                    loss=f"{means['loss']:.4f}", samples_s=f"{record['samples_per_s']:.1f}"
                )
                if callback is not None:
                    callback(step, record)
                acc, count = None, 0
                interval_start, interval_wait = time.perf_counter(), batches.wait_s
                interval_first = step + 1
            if step % t.checkpoint_every == 0 or is_last:
                val = validation_loss(eval_fn, state.ema_params, val_set, put, val_key)
                progress = {"train_loss": last_train["loss"]}
                if val is not None:
                    progress.update(val)
                    record = {"step": step, "split": "val", **val}
                    _append_jsonl(metrics_path, record)
                    if callback is not None:
                        callback(step, record)
                # Without validation episodes, rank checkpoints by the training loss.
                progress["val_loss"] = progress.get("val_loss", last_train["loss"])
                every = int(t.eval_every)
                if evaluate is not None and every and (step % every == 0 or is_last):
                    result = dict(evaluate(fns.policy, state.ema_params, step))
                    rate = result.get(checkpoint.SUCCESS_METRIC)
                    if rate is None or not 0.0 <= float(rate) <= 1.0:
                        raise ValueError(
                            f"evaluate() must return a {checkpoint.SUCCESS_METRIC} in [0, 1]; "
                            f"got {result}"
                        )
                    progress[checkpoint.SUCCESS_METRIC] = float(rate)
                    record = {"step": step, "split": "eval", **result}
                    _append_jsonl(metrics_path, record)
                    if callback is not None:
                        callback(step, record)
                checkpoint.save(
                    manager, step, state.params, state.opt_state, state.ema_params, progress
                )
                # The interval clock restarts so validation and saving are not
                # counted as training time.
                interval_start, interval_wait = time.perf_counter(), batches.wait_s
            bar.update(1)
    finally:
        bar.close()
        batches.close()
        manager.wait_until_finished()
    final_step = int(state.step)
    best = manager.best_step()
    last_eval = _last_record(metrics_path, "eval")
    best_success = checkpoint.best_success_step(manager) if last_eval is not None else None
    manager.close()
    summary.update(
        step=final_step,
        train_loss=last_train.get("loss"),
        val_loss=_last_val_loss(metrics_path),
        best_step=best,
        success_rate=None if last_eval is None else last_eval[checkpoint.SUCCESS_METRIC],
        best_success_step=best_success,
        samples_per_s=last_train.get("samples_per_s"),
        data_wait_fraction=last_train.get("data_wait_fraction"),
        wall_s=time.perf_counter() - start_time,
    )
    return summary


def _last_record(path: str, split: str) -> dict | None:
    """The last ``metrics.jsonl`` record of a split (None if there is none)."""
    if not os.path.exists(path):
        return None
    last = None
    for _, rec in _read_jsonl(path):
        if rec.get("split") == split:
            last = rec
    return last


def _last_val_loss(path: str) -> float | None:
    rec = _last_record(path, "val")
    return None if rec is None else rec.get("val_loss")


def read_metrics(workdir: str) -> list[dict]:
    """The records of ``workdir/metrics.jsonl`` in order (a last line cut short is dropped)."""
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        raise errors.MissingRunError(f"{path}: no such file (is {workdir} a training run?)")
    return [record for _, record in _read_jsonl(path)]
