"""Attention maps: how much the pointflow, keypose and continuous tokens look at the scene.

The paper's visualisation: for one observation, the attention weights of each
action-side token group over the PointNet++ scene tokens, drawn as a coloured
point cloud. In ``ppi_jax.model.PPIDenoiser.denoise`` the groups meet the scene
tokens in the stage self-attention stacks, whose sequences all end with the
scene tokens and start with the stage's own tokens:

  pointflow_stage:  [pointflow (Nq) ; scene (M)]
  keypose_stage:    [keypose (2K) ; pointflow (Nq) ; scene (M)]
  continuous_stage: [continuous (2H) ; keypose ; pointflow ; scene (M)]

(the pose heads' attention layers and the first cross-attention layers, which
attend the raw cloud rather than the scene tokens, are not used here).

``attention_maps`` runs the denoiser once with the Flax ``intermediates``
collection mutable, so every ``RelativeAttention`` sows its softmax weights
(``layers.softmax_weights``, the same rotary q and k, scaling and mask as the
attention it runs), and slices, for each group, the rows of its tokens and the
columns of the scene tokens. Keypose and continuous tokens are arm-major
(left K then right K), so those groups are split per arm. Weights are averaged
over heads and over the group's tokens, kept per stage layer and also averaged
over layers. They are the raw softmax weights: a group's weights over the scene
sum to its ``scene_share`` (the rest goes to its own and earlier stages' tokens).
``plot_attention_maps`` draws one scatter per group; matplotlib is imported
only there, object API only (no pyplot, no global backend switch).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ppi_jax import diffusion, normalize, presets
from ppi_jax import policy as policy_lib
from ppi_jax.model import PPIDenoiser

GROUPS = ("pointflow", "keypose_left", "keypose_right", "continuous_left", "continuous_right")


def token_groups(cfg) -> dict[str, tuple[str, int, int]]:
    """``{group: (stage, first row, end row)}`` of a model config's variant.

    The rows index the stage's sequence; ``stage`` names the stack
    ``f"{stage}_stage"`` of ``PPIDenoiser``.
    """
    use_pf, use_kp, use_ct = presets.stages(cfg)
    k, h, nq = int(cfg.num_keyposes), int(cfg.horizon), int(cfg.num_query)
    groups = {}
    if use_pf:
        groups["pointflow"] = ("pointflow", 0, nq)
    if use_kp:
        groups.update(keypose_left=("keypose", 0, k), keypose_right=("keypose", k, 2 * k))
    if use_ct:
        groups.update(
            continuous_left=("continuous", 0, h), continuous_right=("continuous", h, 2 * h)
        )
    return groups


def stage_attention(intermediates: dict, stage: str) -> jax.Array:
    """The sown weights of one stage stack: (num_stage_layers, B, heads, S, S)."""
    sown = intermediates[f"{stage}_stage"]["layers"]["block"]["attention"]["attention_weights"]
    if len(sown) != 1:
        raise ValueError(f"expected one call of {stage}_stage, found {len(sown)}")
    return sown[0]


def scene_columns(weights: jax.Array, rows: tuple[int, int], num_scene: int) -> jax.Array:
    """Weights of a token group over the scene tokens (the last ``num_scene`` keys).

    Args:
      weights: (L, B, heads, S, S) of ``stage_attention``.
      rows: (first, end) rows of the group.
    Returns:
      (B, L, M): mean over heads and over the group's tokens, per layer.
    """
    w = weights[:, :, :, rows[0] : rows[1], weights.shape[-1] - num_scene :]
    return jnp.moveaxis(w.mean(axis=(2, 3)), 0, 1)


def _schedules(cfg):
    d = cfg.diffusion
    return tuple(
        diffusion.make_schedule(name, d.num_train_steps, d.beta_start, d.beta_end)
        for name in (d.pos_schedule, d.rot_schedule)
    )


def noisy_poses(cfg, nrm, clean, key, t) -> jax.Array:
    """World poses (B, 2, T, 8) -> the model's noisy input (B, 2, T, 7) at steps ``t`` (B,).

    Normalised xyz and the quaternion are noised with the position and rotation
    schedules, as the training loss does.
    """
    pos_sched, rot_sched = _schedules(cfg)
    k_pos, k_rot = jax.random.split(key)
    pos = normalize.normalize_positions(nrm, clean[..., :3])
    rot = clean[..., 3:7]
    return jnp.concatenate(
        [
            diffusion.add_noise(pos_sched, pos, jax.random.normal(k_pos, pos.shape), t),
            diffusion.add_noise(rot_sched, rot, jax.random.normal(k_rot, rot.shape), t),
        ],
        axis=-1,
    )


def denoiser_inputs(cfg, nrm, batch_size: int, key, step=None, clean=None):
    """The noisy keyposes / actions and steps of one denoiser call.

    With ``clean`` (a dict with ``keyposes (B,2,K,8)`` / ``actions (B,2,H,8)`` in
    world units, e.g. ``policy.sample``'s output) the poses are noised to
    ``step`` (default 0); without it they are pure Gaussian noise, the
    sampler's starting point, at ``step`` (default ``num_train_steps - 1``).

    Returns:
      (t (B,) int32, keyposes (B,2,K,7) or None, actions (B,2,H,7) or None).
    """
    _, use_kp, use_ct = presets.stages(cfg)
    num_train = int(cfg.diffusion.num_train_steps)
    if step is None:
        step = 0 if clean is not None else num_train - 1
    if isinstance(step, int) and not 0 <= step < num_train:
        raise ValueError(f"step={step} must be in [0, num_train_steps={num_train})")
    t = jnp.full((batch_size,), step, jnp.int32)
    shapes = {"keyposes": (cfg.num_keyposes, use_kp), "actions": (cfg.horizon, use_ct)}
    out = []
    for (name, (length, used)), k in zip(shapes.items(), jax.random.split(key), strict=True):
        if not used:
            out.append(None)
        elif clean is None:
            out.append(jax.random.normal(k, (batch_size, 2, length, 7)))
        else:
            if name not in clean:
                raise ValueError(f"clean lacks {name!r}; has {sorted(clean)}")
            out.append(noisy_poses(cfg, nrm, clean[name], k, t))
    return t, *out


def capture(module, params, ctx, t, keyposes, actions):
    """One ``PPIDenoiser.denoise`` call with the ``intermediates`` collection mutable.

    Returns:
      (denoiser outputs, intermediates dict): the outputs equal those of the
      normal call; the intermediates hold every attention layer's weights.
    """
    out, state = module.apply(
        params, ctx, t, keyposes, actions, method=PPIDenoiser.denoise, mutable=["intermediates"]
    )
    return out, state["intermediates"]


def scene_attention(cfg, intermediates: dict, num_scene: int) -> dict[str, jax.Array]:
    """``{group: (B, L, M)}`` weights over the scene tokens per stage layer."""
    per_stage = {}
    maps = {}
    for group, (stage, first, end) in token_groups(cfg).items():
        if stage not in per_stage:
            per_stage[stage] = stage_attention(intermediates, stage)
        maps[group] = scene_columns(per_stage[stage], (first, end), num_scene)
    return maps


def maps_from_context(
    policy, params, ctx: dict, key, *, step=None, clean: dict | None = None, stage_weights=False
) -> dict:
    """``attention_maps`` from an encoded context (``PPIDenoiser.encode``'s output).

    Returns:
      the dict of ``attention_maps`` without ``cloud_xyz``.
    """
    cfg, nrm = policy.config, policy.normalizer
    b = ctx["scene_pos"].shape[0]
    t, keyposes, actions = denoiser_inputs(cfg, nrm, b, key, step, clean)
    outputs, intermediates = capture(policy.module, params, ctx, t, keyposes, actions)
    per_layer = scene_attention(cfg, intermediates, ctx["scene_pos"].shape[1])
    weights = {g: w.mean(axis=1) for g, w in per_layer.items()}
    result = {
        "scene_xyz": normalize.unnormalize_positions(nrm, ctx["scene_pos"]),
        "step": t,
        "per_layer": per_layer,
        "weights": weights,
        "scene_share": {g: w.sum(axis=-1) for g, w in weights.items()},
        "outputs": outputs,
    }
    if stage_weights:
        stages = dict.fromkeys(stage for stage, _, _ in token_groups(cfg).values())
        result["stage_weights"] = {
            stage: jnp.moveaxis(stage_attention(intermediates, stage), 0, 1) for stage in stages
        }
    return result


def attention_maps(
    policy, params, obs: dict, key, *, step=None, clean: dict | None = None, stage_weights=False
) -> dict:
    """The scene attention of every token group for a batch of observations.

    Pure and jittable (``jax.jit(functools.partial(attention_maps, policy))``).

    Args:
      policy: a ``ppi_jax.policy.Policy`` (``make_policy`` / ``load_policy``).
      params: its parameters.
      obs: world-unit observation dict of ``policy.OBS_KEYS`` (as ``policy.sample``
        takes it; normalised inside), batch B.
      key: PRNG key of the noise.
      step, clean: the denoising step and the poses it noises; see
        ``denoiser_inputs``.
      stage_weights: also return the full weights of the stage stacks.
    Returns:
      dict with ``scene_xyz (B, M, 3)`` and ``cloud_xyz (B, N, 3)`` (world),
      ``step (B,)``, and per group (``token_groups``): ``per_layer[group]
      (B, L, M)`` (mean over heads and the group's tokens, one row per stage
      layer), ``weights[group] (B, M)`` (also averaged over the L layers) and
      ``scene_share[group] (B,)`` (``weights`` summed over the scene tokens);
      ``outputs``: the denoiser's outputs of the call (normalised units, equal
      to those of the normal call); with ``stage_weights``, ``stage_weights[stage]
      (B, L, heads, S, S)``, every head's weights over the stage's sequence.
    """
    policy_lib.check_batch(policy.config, obs, with_targets=False)
    o = policy_lib._normalise_obs(policy.config, policy.normalizer, obs)
    ctx = policy.module.apply(params, **o, method=PPIDenoiser.encode)
    result = maps_from_context(
        policy, params, ctx, key, step=step, clean=clean, stage_weights=stage_weights
    )
    return {"cloud_xyz": obs["points"], **result}


def plot_attention_maps(
    result: dict,
    path: str,
    *,
    index: int = 0,
    view: str = "3d",
    show_cloud: bool = True,
    title: str | None = None,
) -> str:
    """Writes one scatter per token group of ``attention_maps``' result as a PNG.

    Scene tokens are coloured (viridis) and sized by their weight, from the
    group's smallest to its largest (a colour bar per group gives the values);
    the full input cloud is drawn in grey behind them when ``show_cloud``.
    ``view``: ``"3d"`` (near true proportions) or ``"top"`` (the x-y plane
    seen from above). ``index`` picks the batch element.
    """
    if view not in ("3d", "top"):
        raise ValueError(f"view must be '3d' or 'top', got {view!r}")
    # The object API (no pyplot): no global backend switch, notebooks keep inline plots.
    import matplotlib.ticker
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)
    from matplotlib.figure import Figure

    # Canonical order (a jitted result's dicts come back sorted by name).
    groups = [g for g in GROUPS if g in result["weights"]]
    if not groups:
        raise ValueError("result has no token groups")
    scene = np.asarray(result["scene_xyz"][index])
    cloud = np.asarray(result["cloud_xyz"][index])
    cols = min(3, len(groups))
    rows = math.ceil(len(groups) / cols)
    fig = Figure(figsize=(4.8 * cols, 4.2 * rows), dpi=110)
    for i, group in enumerate(groups):
        w = np.asarray(result["weights"][group][index])
        share = float(np.asarray(result["scene_share"][group][index]))
        order = np.argsort(w)  # heaviest drawn last, on top
        lo, hi = float(w.min()), float(w.max())
        size = 12 + 60 * (w[order] - lo) / max(hi - lo, 1e-12)
        style = dict(c=w[order], s=size, cmap="viridis", vmin=lo, vmax=max(hi, lo + 1e-12))
        if view == "3d":
            ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
            if show_cloud:
                ax.scatter(*cloud.T, s=2, c="0.7", alpha=0.4, depthshade=False)
            sc = ax.scatter(*scene[order].T, depthshade=False, **style)
            extent = np.ptp(np.concatenate([cloud, scene]), axis=0)
            ax.set_box_aspect(np.maximum(extent, 0.4 * extent.max() + 1e-6))  # near true shape
            for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
                axis.set_major_locator(matplotlib.ticker.MaxNLocator(4))
            ax.set_zlabel("z")
        else:
            ax = fig.add_subplot(rows, cols, i + 1)
            if show_cloud:
                ax.scatter(cloud[:, 0], cloud[:, 1], s=2, c="0.7", alpha=0.4)
            sc = ax.scatter(scene[order, 0], scene[order, 1], **style)
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_title(f"{group} ({100 * share:.0f} % on scene)", fontsize=9)
        fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.12 if view == "3d" else 0.04,
                     label="attention weight")  # fmt: skip
    step = int(np.asarray(result["step"][index]))
    fig.suptitle(title or f"attention over the scene tokens, denoising step {step}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path)
    return path
