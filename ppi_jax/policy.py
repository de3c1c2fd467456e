"""The policy bundle a user touches: ``init``, ``loss``, ``sample``.

Everything here is a pure function of ``(params, inputs, key)``; jittable and
``vmap``-able. Inputs and outputs are in world units; normalisation happens
inside.

Observation dict (``obs``), batch-first:
  points        (B, N, 3)   world xyz of the scene cloud
  features      (B, N, F)   per-point features (colours, or DINOv2 features)
  proprio       (B, 2, 8)   current [xyz, qxyzw, open] of both hands
  query_points  (B, Nq, 3)  points on the manipulated object at frame 0
  lang          (B, Dl)     one sentence embedding (or a one-hot instruction)
Training targets (added to ``obs`` to make a ``batch``):
  actions       (B, 2, H, 8)  the next H poses, index 0 = current pose
  keyposes      (B, 2, K, 8)  the next K keyposes
  pointflow     (B, K, Nq, 3) query points at the next K keyframes

``sample`` returns ``{"actions": (B,2,H,8), "keyposes": (B,2,K,8),
"pointflow": (B,K,Nq,3)}`` (the keys the variant predicts; ``actions`` always)
with unit quaternions and openness in [0, 1], and ``inputs_finite`` (B,) bool.
A NaN or inf in an observation raises ValueError naming the input when
``sample`` is called eagerly; under jit / vmap it sets that row's
``inputs_finite`` to False (``check_finite_inputs``).
"""

from __future__ import annotations

import json
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections

from ppi_jax import diffusion, errors, geometry, normalize, presets
from ppi_jax.model import PPIDenoiser

OBS_KEYS = ("points", "features", "proprio", "query_points", "lang")
TARGET_KEYS = ("actions", "keyposes", "pointflow")


class Policy(NamedTuple):
    """Pure functions of one model config and normaliser."""

    config: Any
    normalizer: normalize.Normalizer
    module: PPIDenoiser
    init: Any
    loss: Any
    sample: Any


def expected_shapes(cfg, batch_size: int, with_targets: bool) -> dict:
    """The shapes ``loss``/``sample`` expect, by key."""
    b, n, nq = batch_size, cfg.num_points, cfg.num_query
    k, h = cfg.num_keyposes, cfg.horizon
    shapes = {
        "points": (b, n, 3),
        "features": (b, n, cfg.feature_dim),
        "proprio": (b, 2, 8),
        "query_points": (b, nq, 3),
        "lang": (b, cfg.lang_dim),
    }
    if with_targets:
        shapes.update(actions=(b, 2, h, 8), keyposes=(b, 2, k, 8), pointflow=(b, k, nq, 3))
    return shapes


def check_batch(cfg, batch: dict, with_targets: bool) -> int:
    """Raises ValueError listing every missing key or wrong shape; returns B."""
    if "points" not in batch:
        raise ValueError(f"batch lacks 'points'; has keys {sorted(batch)}")
    if len(batch["points"].shape) != 3:
        raise ValueError(
            f"points: expected (B, {cfg.num_points}, 3), batch first, got "
            f"{tuple(batch['points'].shape)}; one observation needs a leading batch axis "
            "(e.g. points[None])"
        )
    b = batch["points"].shape[0]
    problems = []
    for key, shape in expected_shapes(cfg, b, with_targets).items():
        if key not in batch:
            problems.append(f"{key}: missing")
        elif tuple(batch[key].shape) != shape:
            problems.append(f"{key}: expected {shape}, got {tuple(batch[key].shape)}")
    if problems:
        raise ValueError("batch does not match the model config: " + "; ".join(problems))
    return b


def module_config(cfg, normalizer: normalize.Normalizer):
    """Copy of ``cfg`` with the PointNet++ frame resolved for the normaliser.

    ``sa_frame="metres"``: radii converted to normalised units (``r / pos_scale``).
    ``"box"``: radii stay in per-axis box units and ``sa_axis_scale`` (3,) maps
    normalised positions into them (``u = x_n * pos_scale / sa_box_half``, up to a
    translation, which PointNet++ does not see).
    """
    scale = float(normalizer.pos_scale)
    mc = ml_collections.ConfigDict(cfg.to_dict())
    if cfg.sa_frame == "box":
        mc.sa_axis_scale = [scale / float(h) for h in cfg.sa_box_half]
    else:
        mc.sa_levels = [dict(lvl, radius=float(lvl["radius"]) / scale) for lvl in cfg.sa_levels]
        mc.sa_axis_scale = []
    mc.lock()
    return mc


def _normalise_obs(cfg, nrm, obs):
    """The model's inputs from policy inputs, the features as ``cfg.point_features`` says."""
    choice = presets.point_features(cfg)
    features = obs["features"]
    if choice == "relative_colors":
        features = normalize.relative_brightness(features)
    features = normalize.normalize_features(nrm, features)
    if choice == "none":
        features = jnp.zeros_like(features)  # geometry only
    return dict(
        points=normalize.normalize_positions(nrm, obs["points"]),
        features=features,
        lang=obs["lang"],
        proprio=normalize.normalize_pose(nrm, obs["proprio"]),
        query_points=normalize.normalize_positions(nrm, obs["query_points"]),
    )


def _l1(x):
    """Mean absolute value over all but the arm axis (axis 1), summed over arms."""
    per_arm = jnp.mean(jnp.abs(x), axis=tuple(i for i in range(x.ndim) if i != 1))
    return jnp.sum(per_arm)


def _l1_joint(*xs):
    """``_l1`` of the residuals of several token groups taken as one group.

    xs: arrays (B, 2, T_i, ...) with equal trailing dims; per arm one mean over
    all sum(T_i) tokens (the authors' reduction over 50 continuous + 4 keypose
    tokens), summed over arms.
    """
    return _l1(jnp.concatenate(xs, axis=2))


def open_value(cfg, raw):
    """Openness in [0, 1] from the model's raw openness output (``model.open_head``)."""
    if cfg.open_head == "regress":
        return jnp.clip((raw + 1.0) / 2.0, 0.0, 1.0)
    return jax.nn.sigmoid(raw)


def loss_terms(cfg, out, targets) -> tuple[jax.Array, dict]:
    """The weighted loss of a denoiser output and its targets.

    Args:
      cfg: model config (``loss`` weights, ``loss_reduction``, ``open_head``).
      out: ``PPIDenoiser.denoise`` output.
      targets: per predicted group ``name`` in ("keypose", "action"): ``name_eps_pos``
        (B,2,T,3), ``name_eps_rot`` (B,2,T,4), ``name_open`` (B,2,T) in [0, 1]; and
        ``pointflow`` (B,K,Nq,3) normalised, when predicted.
    Returns:
      (loss, metrics): per-term L1 values (unweighted) and ``loss``.
    """
    w = cfg.loss
    regress = cfg.open_head == "regress"
    names = [n for n in ("keypose", "action") if f"{n}_eps_pos" in out]
    res = {}
    metrics = {}
    for name in names:
        open_pred = out[f"{name}_open"]
        open_res = (
            open_pred - (2.0 * targets[f"{name}_open"] - 1.0)
            if regress
            else jax.nn.sigmoid(open_pred) - targets[f"{name}_open"]
        )
        res[name] = dict(
            pos=out[f"{name}_eps_pos"] - targets[f"{name}_eps_pos"],
            rot=out[f"{name}_eps_rot"] - targets[f"{name}_eps_rot"],
            open=open_res,
        )
        metrics.update({f"{name}_{k}": _l1(v) for k, v in res[name].items()})
    total = 0.0
    if cfg.loss_reduction == "joint" and names:
        for term, weight in (("pos", w.w_pos), ("rot", w.w_rot), ("open", w.w_open)):
            total = total + weight * _l1_joint(*(res[n][term] for n in names))
    else:
        for name in names:
            total = total + sum(
                weight * metrics[f"{name}_{term}"]
                for term, weight in (("pos", w.w_pos), ("rot", w.w_rot), ("open", w.w_open))
            )
    if "pointflow" in out:
        l_pf = jnp.mean(jnp.abs(out["pointflow"] - targets["pointflow"]))
        metrics["pointflow"] = l_pf
        total = total + w.w_pointflow * l_pf
    metrics["loss"] = total
    return total, metrics


def make_policy(cfg, normalizer: normalize.Normalizer) -> Policy:
    """Builds the policy functions of a model config (``presets.model_config``)."""
    presets.validate(cfg)
    mcfg = module_config(cfg, normalizer)
    module = PPIDenoiser(mcfg)
    use_pf, use_kp, use_ct = presets.stages(cfg)
    dcfg = cfg.diffusion
    pos_sched = diffusion.make_schedule(
        dcfg.pos_schedule, dcfg.num_train_steps, dcfg.beta_start, dcfg.beta_end
    )
    rot_sched = diffusion.make_schedule(
        dcfg.rot_schedule, dcfg.num_train_steps, dcfg.beta_start, dcfg.beta_end
    )
    nrm = normalizer

    def init(key, example_batch):
        b = check_batch(cfg, example_batch, with_targets=False)
        o = _normalise_obs(cfg, nrm, example_batch)
        kp = jnp.zeros((b, 2, cfg.num_keyposes, 7))
        ct = jnp.zeros((b, 2, cfg.horizon, 7))
        t = jnp.zeros((b,), jnp.int32)
        return module.init(key, **o, t=t, noisy_keyposes=kp, noisy_actions=ct)

    def _noisy(x, key, t):
        """x: (B, 2, T, 8) world -> (noisy (B,2,T,7), eps_pos, eps_rot, open target)."""
        pos0 = normalize.normalize_positions(nrm, x[..., :3])
        rot0 = x[..., 3:7]
        k1, k2 = jax.random.split(key)
        eps_pos = jax.random.normal(k1, pos0.shape)
        eps_rot = jax.random.normal(k2, rot0.shape)
        noisy = jnp.concatenate(
            [
                diffusion.add_noise(pos_sched, pos0, eps_pos, t),
                diffusion.add_noise(rot_sched, rot0, eps_rot, t),
            ],
            axis=-1,
        )
        return noisy, eps_pos, eps_rot, x[..., 7]

    def loss(params, batch, key):
        """Diffusion + regression loss. Returns (loss, metrics)."""
        b = check_batch(cfg, batch, with_targets=True)
        o = _normalise_obs(cfg, nrm, batch)
        key_t, key_kp, key_ct = jax.random.split(key, 3)
        t = jax.random.randint(key_t, (b,), 0, dcfg.num_train_steps)
        kp_noisy, kp_eps_pos, kp_eps_rot, kp_open = _noisy(batch["keyposes"], key_kp, t)
        ct_noisy, ct_eps_pos, ct_eps_rot, ct_open = _noisy(batch["actions"], key_ct, t)
        out = module.apply(
            params,
            **o,
            t=t,
            noisy_keyposes=kp_noisy if use_kp else None,
            noisy_actions=ct_noisy if use_ct else None,
        )
        targets = dict(
            keypose_eps_pos=kp_eps_pos, keypose_eps_rot=kp_eps_rot, keypose_open=kp_open,
            action_eps_pos=ct_eps_pos, action_eps_rot=ct_eps_rot, action_open=ct_open,
        )  # fmt: skip
        if use_pf:
            targets["pointflow"] = normalize.normalize_positions(nrm, batch["pointflow"])
        return loss_terms(cfg, out, targets)

    def sample(params, obs, key, *, sampler=None, steps=None, eta=0.0):
        """Samples actions (and interfaces) for a batch of observations.

        Non-finite inputs: called eagerly (concrete arrays), a NaN or inf in any
        observation raises ValueError naming the input; under jit / vmap (a
        rollout) the output's ``inputs_finite`` (B,) is False for such rows, whose
        predictions are then NaN too.
        """
        b = check_batch(cfg, obs, with_targets=False)
        inputs_finite = check_finite_inputs(obs)
        sampler = sampler or dcfg.sampler
        steps = steps or dcfg.num_inference_steps
        o = _normalise_obs(cfg, nrm, obs)
        ctx = module.apply(params, **o, method=PPIDenoiser.encode)
        k, h = cfg.num_keyposes, cfg.horizon
        shapes, scheds = [], []
        if use_kp:
            shapes += [(b, 2, k, 3), (b, 2, k, 4)]
            scheds += [pos_sched, rot_sched]
        if use_ct:
            shapes += [(b, 2, h, 3), (b, 2, h, 4)]
            scheds += [pos_sched, rot_sched]
        key_init, key_loop = jax.random.split(key)
        x_T = tuple(
            jax.random.normal(kk, s)
            for kk, s in zip(jax.random.split(key_init, len(shapes)), shapes, strict=True)
        )

        def eps_fn(x, t):
            x = list(x)
            kp = jnp.concatenate(x[:2], -1) if use_kp else None
            ct = jnp.concatenate(x[-2:], -1) if use_ct else None
            out = module.apply(params, ctx, t, kp, ct, method=PPIDenoiser.denoise)
            eps = []
            aux = {}
            if use_kp:
                eps += [out["keypose_eps_pos"], out["keypose_eps_rot"]]
                aux["keypose_open"] = out["keypose_open"]
            if use_ct:
                eps += [out["action_eps_pos"], out["action_eps_rot"]]
                aux["action_open"] = out["action_open"]
            if use_pf:
                aux["pointflow"] = out["pointflow"]
            return tuple(eps), aux

        clip = float(dcfg.clip_sample) or None
        x0, aux = diffusion.sample(
            eps_fn,
            tuple(scheds),
            x_T,
            key_loop,
            sampler=sampler,
            num_steps=steps,
            eta=eta,
            clip_sample=clip,
            unroll=int(dcfg.get("sample_unroll", 1)),
        )
        x0 = list(x0)

        def to_pose(pos, rot, open_raw):
            return jnp.concatenate(
                [
                    normalize.unnormalize_positions(nrm, pos),
                    geometry.quat_normalize(rot),
                    open_value(cfg, open_raw)[..., None],
                ],
                axis=-1,
            )

        result = {}
        if use_kp:
            result["keyposes"] = to_pose(x0[0], x0[1], aux["keypose_open"])
        if use_ct:
            result["actions"] = to_pose(x0[-2], x0[-1], aux["action_open"])
        else:
            result["actions"] = interpolate_to_keypose(
                obs["proprio"], result["keyposes"][:, :, 0], h
            )
        if use_pf:
            result["pointflow"] = normalize.unnormalize_positions(nrm, aux["pointflow"])
        result["inputs_finite"] = inputs_finite
        return result

    return Policy(cfg, normalizer, module, init, loss, sample)


def check_finite_inputs(obs: dict) -> jax.Array:
    """(B,) bool: every observation input of the row is finite (``OBS_KEYS``).

    With concrete inputs (an eager call) a non-finite value raises ValueError
    naming the input; traced inputs (jit, vmap) are only flagged, for the caller
    to count (the evaluation harness does).
    """
    names = [k for k in OBS_KEYS if k in obs]
    per_input = {
        k: jnp.all(jnp.isfinite(obs[k]).reshape(obs[k].shape[0], -1), axis=-1) for k in names
    }
    if not any(isinstance(obs[k], jax.core.Tracer) for k in names):
        bad = [k for k in names if not bool(jnp.all(per_input[k]))]
        if bad:
            rows = sorted({int(i) for k in bad for i in jnp.flatnonzero(~per_input[k])})
            raise ValueError(
                f"sample: non-finite values (NaN or inf) in {bad} (batch rows {rows}); "
                "the policy needs finite observations"
            )
    return jnp.all(jnp.stack([per_input[k] for k in names]), axis=0)


# Speed of the keyframe-only ablation's stand-in planner, metres of hand target per control
# step: the experts' fastest (lift_ball's stored actions: median 1.4 cm, at most 3.1 cm).
KEYPOSE_STEP = 0.03


def interpolate_to_keypose(current, target, horizon: int, step: float = KEYPOSE_STEP):
    """A chunk that moves each hand from its current pose to a keypose and holds it there.

    The keyframe-only ablation has no continuous head; this chunk is the stand-in for the
    motion planner keyframe policies use. Each arm arrives after ``ceil(distance / step)``
    control steps (at least 1, at most ``horizon - 1``), interpolating its position
    linearly and its orientation by slerp, then holds the keypose; its openness switches to
    the keypose's at arrival, so a closed-loop rollout that executes only the first steps
    of each chunk still grasps once the hand is there. Index 0 is the current pose.

    Args:
      current: (B, 2, 8) current poses. target: (B, 2, 8) keyposes.
    Returns:
      (B, 2, horizon, 8).
    """
    dist = jnp.linalg.norm(target[..., :3] - current[..., :3], axis=-1)  # (B, 2)
    arrival = jnp.clip(jnp.ceil(dist / step), 1.0, float(max(horizon - 1, 1)))
    t = jnp.arange(horizon, dtype=current.dtype)
    s = jnp.minimum(t / arrival[..., None], 1.0)[..., None]  # (B, 2, horizon, 1)
    pos = current[..., None, :3] * (1 - s) + target[..., None, :3] * s
    rot = geometry.quat_slerp(current[..., None, 3:7], target[..., None, 3:7], s)
    open_now = jnp.clip(current[..., None, 7], 0.0, 1.0)
    open_ = jnp.where(s[..., 0] < 1.0, open_now, target[..., None, 7])
    return jnp.concatenate([pos, rot, open_[..., None]], axis=-1)


def example_batch(cfg, batch_size: int = 2, key=None, with_targets: bool = True) -> dict:
    """A random batch of the right shapes in a 1 m workspace (tests, benchmarks)."""
    key = jax.random.PRNGKey(0) if key is None else key
    shapes = expected_shapes(cfg, batch_size, with_targets)
    keys = dict(zip(shapes, jax.random.split(key, len(shapes)), strict=True))
    batch = {}
    for name, shape in shapes.items():
        x = jax.random.uniform(keys[name], shape, minval=-0.5, maxval=0.5)
        if name in ("proprio", "actions", "keyposes"):
            q = geometry.quat_normalize(jax.random.normal(keys[name], shape[:-1] + (4,)))
            x = jnp.concatenate([x[..., :3], q, (x[..., 7:] > 0).astype(jnp.float32)], -1)
        if name == "features":
            x = x + 0.5
        batch[name] = x
    return batch


def default_normalizer(cfg) -> normalize.Normalizer:
    """A normaliser for a 1 m workspace centred at the origin with features in [0, 1]."""
    f = cfg.feature_dim
    return normalize.from_bounds([-0.5] * 3, [0.5] * 3, [0.0] * f, [1.0] * f)


def save_policy_spec(directory: str, cfg, normalizer: normalize.Normalizer) -> None:
    """Writes ``model_config.json`` and ``normalizer.json`` (no pickle), each atomically."""
    os.makedirs(directory, exist_ok=True)
    cfg_dict = json.loads(json.dumps(cfg.to_dict(), default=list))
    errors.write_json_atomic(os.path.join(directory, "model_config.json"), cfg_dict, indent=2)
    errors.write_json_atomic(os.path.join(directory, "normalizer.json"), normalizer.to_dict())


def load_policy_spec(directory: str):
    """Reads what ``save_policy_spec`` wrote; returns (cfg, normalizer).

    Raises errors.MissingRunError (a FileNotFoundError) for a missing file and
    errors.RunDirError naming the file for one that does not parse.
    """
    paths = [os.path.join(directory, n) for n in ("model_config.json", "normalizer.json")]
    for p in paths:
        if not os.path.exists(p):
            raise errors.MissingRunError(
                f"{p} not found: is {directory} a ppi-jax policy directory?"
            )
    cfg_dict = errors.read_json(paths[0], "the policy's model config")
    nrm_dict = errors.read_json(paths[1], "the policy's normaliser")
    try:
        nrm = normalize.Normalizer.from_dict(nrm_dict)
    except (KeyError, TypeError, ValueError) as e:
        raise errors.RunDirError(f"{paths[1]}: not a normaliser ({errors.one_line(e)})") from e
    base = presets.model_config(cfg_dict.get("preset", "paper"), cfg_dict.get("variant", "ppi"))
    # A config without these keys describes the compact form of the denoiser.
    base.update({k: v for k, v in presets.COMPACT_FORM.items() if k not in cfg_dict})
    base.update(cfg_dict)
    return base, nrm


def load_policy(workdir: str, which: str | int = "best", ema: bool = True):
    """:func:`load_policy_at` without the step: ``(policy, params)``."""
    policy, params, _ = load_policy_at(workdir, which, ema)
    return policy, params


def load_policy_at(workdir: str, which: str | int = "best", ema: bool = True):
    """Rebuilds a ready-to-sample policy from a training run directory alone.

    Reads ``model_config.json`` and ``normalizer.json`` (``save_policy_spec``)
    and restores the weights from ``workdir/checkpoints`` against the abstract
    parameters of ``jax.eval_shape(policy.init, ...)`` (nothing is initialised).

    Args:
      workdir: a directory written by ``ppi_jax.train.train_and_evaluate``.
      which: ``"best"`` (lowest validation loss), ``"best_success"`` (highest
        closed-loop success, when the trainer evaluated it), ``"latest"`` or a step.
      ema: the EMA weights (what is deployed) or the raw ones.
    Returns:
      (policy, params, step): ``policy.sample(params, obs, key)`` is ready to call;
      ``step`` is the checkpoint step the weights came from.
    A ``which`` step that does not restore (a damaged checkpoint) gives way to the
    newest step that does, with a warning naming it (``checkpoint.restore_params``).
    """
    from ppi_jax import checkpoint  # Orbax is needed only when reading checkpoints.

    cfg, nrm = load_policy_spec(workdir)
    policy = make_policy(cfg, nrm)
    obs = example_batch(cfg, 1, with_targets=False)
    abstract = jax.eval_shape(policy.init, jax.random.PRNGKey(0), obs)
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), abstract
    )
    params, step = checkpoint.restore_params(workdir, abstract, which=which, ema=ema)
    return policy, params, int(step)
