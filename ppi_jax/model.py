"""The staged PPI denoiser: pointflow -> keypose -> continuous actions.

One Linen module serves every ablation variant; ``cfg.variant`` switches
stages on and off (``presets.VARIANTS``). All positions the module sees are
already normalised by the one isotropic workspace normaliser (normalize.py).

Token groups (B = batch, D = width):
  cloud:      the full point cloud, features through an MLP (no xyz in the
              feature), positions = point xyz; keys/values of the first
              cross-attention layers, projected once in ``encode`` (they
              do not change across denoising steps).          (B, N, D)
  scene:      PointNet++ tokens with their centroid xyz.      (B, M, D)
  pointflow:  one token per query point (MLP of its xyz).     (B, Nq, D)
  keypose:    noisy keyposes, 2 arms x K.                     (B, 2K, D)
  continuous: noisy continuous actions, 2 arms x H.           (B, 2H, D)
  language:   one token (MLP of a sentence embedding), seen by action
              tokens only, without position encoding; its key and value
              are projected once in ``encode`` (``lang_kv``), and with one
              key the cross-attention reduces to adding its projected value
              (``RelativeAttention``: exact, gradients included). (B, 1, D)

Forward pass (REFERENCE.md section 2):
  1. pointflow, keypose and continuous tokens cross-attend the cloud
     (``num_cross_layers`` layers; cross-attention and FFN act per query, so
     computing the groups together mixes nothing between them);
  2. action tokens cross-attend the language token (one layer, no FFN);
  3. pointflow stage: self-attention over [pointflow ; scene] -> pointflow head;
  4. keypose stage: self-attention over [keypose ; stage-3 output] -> heads;
  5. continuous stage: self-attention over [continuous ; stop_gradient(stage-4
     output)] -> heads.
  Because each stage only sees the previous stages' outputs, pointflow never
  depends on keypose or continuous tokens and keyposes never depend on
  continuous tokens (tests check this by perturbation and by gradients).

Heads: a position head (``num_head_layers`` self-attention layers over the
stage's sequence, then per-arm MLPs to 3 noise values + 1 openness logit) and
a rotation head (same, to 4 noise values), shared between the keypose and the
continuous stage, and computed together (``PoseHeads``: separate parameters,
one batched pass). Their attention layers are shared by the two arms; the final
MLPs are per arm, so "shared between keypose and continuous tokens of the same
arm" holds.

Conditioning: every attention and FFN layer is AdaLN-modulated by
``MLP(sinusoidal(t)) + MLP(proprio)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from ppi_jax import layers, pointnet2, presets

ACTIVATIONS = {name: getattr(nn, name) for name in presets.MLP_ACTIVATIONS}


def activation_fn(name: str):
    """``model.mlp_activation`` -> the function; unknown names raise."""
    if name not in ACTIVATIONS:
        raise ValueError(
            f"model.mlp_activation={name!r}: expected one of {presets.MLP_ACTIVATIONS}"
        )
    return ACTIVATIONS[name]


class MLP(nn.Module):
    """Dense -> activation -> ... -> Dense. x: (..., C) -> (..., features[-1]).

    GELU by default: with ReLU the pointflow head's hidden layer was seen to die
    entirely early in training (every unit <= 0 on every input after ~100 steps
    of the ``cpu`` preset at learning rate 1e-3, seed 0), which freezes the
    predicted pointflow at a constant offset for the rest of the run.
    """

    features: Sequence[int]
    activation: str = "gelu"

    @nn.compact
    def __call__(self, x):
        act = activation_fn(self.activation)
        for i, f in enumerate(self.features):
            x = nn.Dense(f, name=f"dense_{i}")(x)
            if i < len(self.features) - 1:
                x = act(x)
        return x


class PerArmMLP(nn.Module):
    """Two-layer MLPs with separate weights for each head and each arm.

    x: (Hd, B, 2, L, D) -> (Hd, B, 2, L, out), Hd = ``num_heads`` (one weight
    set per head and arm; the heads run as one batched computation).
    """

    hidden: int
    out: int
    num_heads: int = 1
    activation: str = "gelu"

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        init = nn.initializers.lecun_normal()

        def stacked(shape):
            def make(key):
                keys = jax.random.split(key, self.num_heads * 2)
                return jax.vmap(lambda k: init(k, shape))(keys).reshape((self.num_heads, 2) + shape)

            return make

        w1 = self.param("w1", stacked((d, self.hidden)))
        b1 = self.param("b1", nn.initializers.zeros, (self.num_heads, 2, self.hidden))
        w2 = self.param("w2", stacked((self.hidden, self.out)))
        b2 = self.param("b2", nn.initializers.zeros, (self.num_heads, 2, self.out))
        h = jnp.einsum("nbald,nadh->nbalh", x, w1) + b1[:, None, :, None]
        h = activation_fn(self.activation)(h)
        return jnp.einsum("nbalh,naho->nbalo", h, w2) + b2[:, None, :, None]


class PoseHeads(nn.Module):
    """The position and the rotation head, evaluated together as one batched pair.

    Each head: ``num_layers`` self-attention layers over the stage's sequence,
    then per-arm MLPs on the arm tokens. Only the arm tokens are read, so the
    last layer computes queries and outputs for those alone
    (``AttentionStack(prefix_outputs=True)``; keys and values from the whole
    sequence): the same result for 2T instead of L queries, which in the
    ``paper`` preset (L = 1232 or 1332, 2T = 8 or 100) removes about an eighth
    of the training step's FLOPs. The two heads have separate
    parameters (stacked on a leading axis of 2) but identical inputs, so
    running them under one ``nn.vmap`` halves the number of GPU kernels they
    launch (each does twice the work), which matters at batch 1 where a
    denoising step is bound by kernel launches, not by arithmetic.

    seq: (B, L, D) whose first 2*T rows are the arm tokens (left T, right T).
    Returns (2, B, 2, T, out): index 0 the position head, 1 the rotation head.
    """

    num_layers: int
    width: int
    num_heads: int
    ffn_hidden: int
    out: int
    layer_kwargs: dict | None = None
    activation: str = "gelu"

    @nn.compact
    def __call__(self, seq, seq_pos, cond, tokens_per_arm: int):
        b = seq.shape[0]
        if self.num_layers > 0:
            pair = nn.vmap(
                layers.AttentionStack,
                variable_axes={"params": 0, "intermediates": 0},
                split_rngs={"params": True},
                in_axes=None,
                out_axes=0,
                axis_size=2,
            )
            seqs = pair(
                num_layers=self.num_layers,
                width=self.width,
                num_heads=self.num_heads,
                ffn_hidden=self.ffn_hidden,
                prefix_outputs=True,
                name="attn",
                **(self.layer_kwargs or {}),
            )(seq, seq_pos, cond, None, 2 * tokens_per_arm)
        else:
            arm_seq = seq[:, : 2 * tokens_per_arm]
            seqs = jnp.broadcast_to(arm_seq, (2,) + arm_seq.shape)
        arm_tokens = seqs.reshape(2, b, 2, tokens_per_arm, self.width)
        return PerArmMLP(self.width, self.out, num_heads=2, activation=self.activation, name="mlp")(
            arm_tokens.astype(jnp.float32)
        )


def compute_dtype(cfg):
    """The layers' compute dtype (parameters stay float32)."""
    return jnp.bfloat16 if cfg.dtype == "bfloat16" else None


def layer_kwargs(cfg) -> dict:
    """dtype / attention kernel settings shared by every attention layer."""
    return dict(
        dtype=compute_dtype(cfg),
        attention_implementation=cfg.get("attention_implementation") or None,
    )


def stack_kwargs(cfg) -> dict:
    """``layer_kwargs`` plus the settings only attention stacks take (remat, scan unroll)."""
    return dict(
        layer_kwargs(cfg), remat=bool(cfg.remat), unroll=int(cfg.get("layer_scan_unroll", 1))
    )


def _stack(cfg, n, name):
    return layers.AttentionStack(
        num_layers=n,
        width=cfg.width,
        num_heads=cfg.num_heads,
        ffn_hidden=cfg.ffn_hidden,
        name=name,
        **stack_kwargs(cfg),
    )


class PPIDenoiser(nn.Module):
    """The staged denoiser. See the module docstring.

    Attributes:
      cfg: a model config from ``presets.model_config`` whose ``sa_levels``
        radii are already in normalised units (``policy.py`` converts them).
    """

    cfg: object

    def setup(self):
        cfg = self.cfg
        self.use_pointflow, self.use_keypose, self.use_continuous = presets.stages(cfg)
        d = cfg.width
        act = cfg.get("mlp_activation", "gelu")
        self.cloud_mlp = MLP((d, d), activation=act, name="cloud_mlp")
        self.scene_encoder = pointnet2.PointNet2Encoder(
            levels=tuple(dict(v) for v in cfg.sa_levels),
            norm=cfg.sa_norm,
            remat=bool(cfg.remat),
            fps_implementation=cfg.get("fps_implementation", "auto"),
            dtype=compute_dtype(cfg),
            gather_grad=cfg.get("sa_gather_grad", "float32"),
            name="pointnet2",
        )
        self.state_mlp = MLP((cfg.state_hidden, d), activation=act, name="state_mlp")
        self.lang_mlp = MLP((d, d), activation=act, name="lang_mlp")
        self.step_mlp = MLP((d, d), activation=act, name="step_mlp")
        self.traj_encoder = nn.Dense(d, name="traj_encoder")
        self.arm_embedding = self.param("arm_embedding", nn.initializers.normal(0.02), (2, d))
        self.cross_layers = [
            layers.AttentionBlock(
                width=d,
                num_heads=cfg.num_heads,
                ffn_hidden=cfg.ffn_hidden,
                name=f"cloud_cross_{i}",
                **layer_kwargs(cfg),
            )
            for i in range(cfg.num_cross_layers)
        ]
        if self.use_keypose or self.use_continuous:
            self.lang_cross = layers.RelativeAttention(
                width=d, num_heads=cfg.num_heads, name="lang_cross", **layer_kwargs(cfg)
            )
            self.pose_heads = PoseHeads(
                cfg.num_head_layers, d, cfg.num_heads, cfg.ffn_hidden, 4, stack_kwargs(cfg),
                activation=act, name="pose_heads",
            )  # fmt: skip
        if self.use_pointflow:
            self.query_mlp = MLP((d, d), activation=act, name="query_mlp")
            self.pointflow_stage = _stack(cfg, cfg.num_stage_layers, "pointflow_stage")
            self.pointflow_head = MLP(
                (d, 3 * cfg.num_keyposes), activation=act, name="pointflow_head"
            )
        if self.use_keypose:
            self.keypose_stage = _stack(cfg, cfg.num_stage_layers, "keypose_stage")
        if self.use_continuous:
            self.continuous_stage = _stack(cfg, cfg.num_stage_layers, "continuous_stage")

    # ------------------------------------------------------------------ encode
    def encode(self, points, features, lang, proprio, query_points):
        """Encodes everything that does not depend on the noisy actions.

        Args:
          points: (B, N, 3) normalised cloud xyz.
          features: (B, N, F) normalised per-point features.
          lang: (B, Dl) sentence embedding.
          proprio: (B, 2, 8) current hand poses, normalised xyz.
          query_points: (B, Nq, 3) normalised query points (unused by variants
            without pointflow).
        Returns:
          dict of context arrays consumed by ``denoise``.
        """
        cfg = self.cfg
        b = points.shape[0]
        chex.assert_shape(points, (b, cfg.num_points, 3))
        chex.assert_shape(features, (b, cfg.num_points, cfg.feature_dim))
        chex.assert_shape(lang, (b, cfg.lang_dim))
        chex.assert_shape(proprio, (b, 2, 8))
        chex.assert_shape(query_points, (b, cfg.num_query, 3))
        scene_pos, scene_tokens = self.scene_encoder(points, features)
        cloud_tokens = self.cloud_mlp(features)
        lang_token = self.lang_mlp(lang)[:, None, :]  # (B, 1, D)
        ctx = dict(
            # Keys and values of the full-cloud cross-attention layers: they depend on
            # neither the noisy actions nor the denoising step, so a sampler computes them
            # once per observation instead of once per step.
            cloud_kv=tuple(
                layer.project_context(cloud_tokens, points) for layer in self.cross_layers
            ),
            scene_pos=scene_pos,
            scene_tokens=scene_tokens,
            proprio_emb=self.state_mlp(proprio.reshape(b, 16)),
            query_pos=query_points,
        )
        if self.use_keypose or self.use_continuous:
            # The language token's key and value, once per observation like cloud_kv.
            ctx["lang_kv"] = self.lang_cross.project_context(lang_token)
        if self.use_pointflow:
            ctx["query_tokens"] = self.query_mlp(query_points)
        else:
            # Keep every variant's parameter tree and outputs well-defined.
            ctx["query_tokens"] = jnp.zeros((b, cfg.num_query, cfg.width), scene_tokens.dtype)
        return ctx

    # ----------------------------------------------------------------- denoise
    def _action_tokens(self, noisy, index_offset):
        """noisy: (B, 2, T, 7) -> tokens (B, 2T, D), positions (B, 2T, 3)."""
        b, _, t, _ = noisy.shape
        d = self.cfg.width
        idx = layers.sinusoidal_embedding(jnp.arange(t, dtype=jnp.float32) + index_offset, d)
        tok = self.traj_encoder(noisy) + idx[None, None] + self.arm_embedding[None, :, None]
        return tok.reshape(b, 2 * t, d), noisy[..., :3].reshape(b, 2 * t, 3)

    def _heads(self, seq, pos, cond, tokens_per_arm):
        p, r = self.pose_heads(seq, pos, cond, tokens_per_arm)
        return p[..., :3], r, p[..., 3]

    def denoise(self, ctx, t, noisy_keyposes=None, noisy_actions=None):
        """One denoising call.

        Args:
          ctx: output of ``encode``.
          t: (B,) int diffusion step.
          noisy_keyposes: (B, 2, K, 7) noisy [xyz, quat] keyposes (variants
            with keyposes).
          noisy_actions: (B, 2, H, 7) noisy continuous actions (variants with
            continuous actions).
        Returns:
          dict with, per enabled stage: ``keypose_eps_pos (B,2,K,3)``,
          ``keypose_eps_rot (B,2,K,4)``, ``keypose_open_logit (B,2,K)``,
          ``action_eps_pos (B,2,H,3)``, ``action_eps_rot (B,2,H,4)``,
          ``action_open_logit (B,2,H)``, ``pointflow (B,K,Nq,3)`` (normalised).
        """
        cfg = self.cfg
        b = ctx["scene_tokens"].shape[0]
        k, h, nq = cfg.num_keyposes, cfg.horizon, cfg.num_query
        t_emb = layers.sinusoidal_embedding(t.astype(jnp.float32), cfg.width)
        cond = self.step_mlp(t_emb) + ctx["proprio_emb"]

        groups, group_pos, sizes = [], [], []
        if self.use_pointflow:
            groups.append(ctx["query_tokens"])
            group_pos.append(ctx["query_pos"])
            sizes.append(nq)
        if self.use_keypose:
            chex.assert_shape(noisy_keyposes, (b, 2, k, 7))
            tok, pos = self._action_tokens(noisy_keyposes, float(h))
            groups.append(tok)
            group_pos.append(pos)
            sizes.append(2 * k)
        if self.use_continuous:
            chex.assert_shape(noisy_actions, (b, 2, h, 7))
            tok, pos = self._action_tokens(noisy_actions, 0.0)
            groups.append(tok)
            group_pos.append(pos)
            sizes.append(2 * h)
        x = jnp.concatenate(groups, axis=1)
        x_pos = jnp.concatenate(group_pos, axis=1)
        for layer, kv in zip(self.cross_layers, ctx["cloud_kv"], strict=True):
            x = layer(x, x_pos, cond, context_kv=kv)
        parts = jnp.split(x, list(_cumsum(sizes[:-1])), axis=1)
        pos_parts = jnp.split(x_pos, list(_cumsum(sizes[:-1])), axis=1)
        i = 0
        pf_tok = kp_tok = ct_tok = None
        if self.use_pointflow:
            pf_tok, pf_pos = parts[i], pos_parts[i]
            i += 1
        if self.use_keypose:
            kp_tok, kp_pos = parts[i], pos_parts[i]
            kp_tok = self.lang_cross(kp_tok, cond=cond, context_kv=ctx["lang_kv"])
            i += 1
        if self.use_continuous:
            ct_tok, ct_pos = parts[i], pos_parts[i]
            ct_tok = self.lang_cross(ct_tok, cond=cond, context_kv=ctx["lang_kv"])

        out = {}
        seq, seq_pos = ctx["scene_tokens"], ctx["scene_pos"]
        if self.use_pointflow:
            seq = jnp.concatenate([pf_tok, seq], axis=1)
            seq_pos = jnp.concatenate([pf_pos, seq_pos], axis=1)
            seq = self.pointflow_stage(seq, seq_pos, cond)
            delta = self.pointflow_head(seq[:, :nq]).reshape(b, nq, k, 3)
            delta = delta.astype(jnp.float32)
            out["pointflow"] = jnp.swapaxes(ctx["query_pos"][:, :, None] + delta, 1, 2)
        if self.use_keypose:
            seq = jnp.concatenate([kp_tok, seq], axis=1)
            seq_pos = jnp.concatenate([kp_pos, seq_pos], axis=1)
            seq = self.keypose_stage(seq, seq_pos, cond)
            eps_pos, eps_rot, open_logit = self._heads(seq, seq_pos, cond, k)
            out.update(
                keypose_eps_pos=eps_pos, keypose_eps_rot=eps_rot, keypose_open_logit=open_logit
            )
        if self.use_continuous:
            if self.use_pointflow or self.use_keypose:
                # The continuous loss must not train the interface stages.
                seq = jax.lax.stop_gradient(seq)
            seq = jnp.concatenate([ct_tok, seq], axis=1)
            seq_pos = jnp.concatenate([ct_pos, seq_pos], axis=1)
            seq = self.continuous_stage(seq, seq_pos, cond)
            eps_pos, eps_rot, open_logit = self._heads(seq, seq_pos, cond, h)
            out.update(action_eps_pos=eps_pos, action_eps_rot=eps_rot, action_open_logit=open_logit)
        return out

    def __call__(
        self,
        points,
        features,
        lang,
        proprio,
        query_points,
        t,
        noisy_keyposes=None,
        noisy_actions=None,
    ):
        """encode + denoise in one call (used by ``init`` and training)."""
        ctx = self.encode(points, features, lang, proprio, query_points)
        return self.denoise(ctx, t, noisy_keyposes, noisy_actions)


def _cumsum(xs):
    total = 0
    for x in xs:
        total += x
        yield total
