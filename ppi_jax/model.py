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

Forward pass (REFERENCE.md sections 2 and 2c; the defaults are the authors' form,
each alternative a config value of ``presets``):
  1. action tokens: trajectory encoder, then the language cross-attention (one
     layer, no FFN, one per arm: ``lang_first``, ``arm_modules="separate"``),
     then the sinusoidal index embedding;
  2. action tokens cross-attend the cloud (``num_cross_layers``); pointflow
     tokens do so through layers of their own (``pointflow_cross="separate"``;
     ``"shared"`` runs them through the action layers: cross-attention and FFN
     act per query, so computing the groups together mixes nothing);
  3. pointflow stage: self-attention over [pointflow ; scene] -> pointflow head
     (``pointflow_head_layers`` self-attention layers over the same sequence,
     a projection and an MLP to K x xyz);
  4. keypose stage: self-attention over [keypose ; stage-3 output] -> heads;
  5. continuous stage: self-attention over [continuous ; stop_gradient(stage-4
     output)] -> heads.
  Because each stage only sees the previous stages' outputs, pointflow never
  depends on keypose or continuous tokens and keyposes never depend on
  continuous tokens (tests check this by perturbation and by gradients).

Heads (``arm_modules="separate"``, ``ArmPoseHeads``): per arm a position and a
rotation stack (``num_head_layers`` self-attention layers over the stage's
whole sequence), a projection and an MLP; shared between the keypose and the
continuous stage of the same arm. Openness comes from the projected position
features through an MLP per arm and stage. ``"shared"`` (``PoseHeads``): one
position and one rotation stack for both arms, per-arm output MLPs, and a
learned arm embedding on the action tokens.

Conditioning: every attention and FFN layer is AdaLN-modulated by
``MLP(sinusoidal(t)) + MLP(MLP(proprio))`` (the second proprio MLP is
``proprio_cond_mlp``). In self-attention only the queries are modulated
(``adaln_kv=False``) and the FFN's residual is the modulated input
(``ffn_residual="modulated"``), as in the authors' layers.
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
    """The position and the rotation head shared by both arms (``arm_modules="shared"``).

    Each head: ``num_layers`` self-attention layers over the stage's sequence,
    then per-arm MLPs on the arm tokens. Only the arm tokens are read, so the
    last layer computes queries and outputs for those alone
    (``AttentionStack(prefix_outputs=True)``; keys and values from the whole
    sequence): the same result for 2T instead of L queries. The two heads have
    separate parameters (stacked on a leading axis of 2) but identical inputs,
    so they run under one ``nn.vmap``, which halves the number of GPU kernels
    they launch (each does twice the work).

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
            seqs = _stacked_heads(self, 2, seq, seq_pos, cond, 2 * tokens_per_arm)
        else:
            arm_seq = seq[:, : 2 * tokens_per_arm]
            seqs = jnp.broadcast_to(arm_seq, (2,) + arm_seq.shape)
        arm_tokens = seqs.reshape(2, b, 2, tokens_per_arm, self.width)
        return PerArmMLP(self.width, self.out, num_heads=2, activation=self.activation, name="mlp")(
            arm_tokens.astype(jnp.float32)
        )


def _stacked_heads(module, n, seq, seq_pos, cond, num_outputs):
    """``n`` attention stacks with separate parameters over the same input, one ``nn.vmap``.

    Returns (n, B, num_outputs, D): each stack's outputs for the first tokens.
    """
    pair = nn.vmap(
        layers.AttentionStack,
        variable_axes={"params": 0, "intermediates": 0},
        split_rngs={"params": True},
        in_axes=None,
        out_axes=0,
        axis_size=n,
    )
    return pair(
        num_layers=module.num_layers,
        width=module.width,
        num_heads=module.num_heads,
        ffn_hidden=module.ffn_hidden,
        prefix_outputs=True,
        name="attn",
        **(module.layer_kwargs or {}),
    )(seq, seq_pos, cond, None, num_outputs)


class ArmPoseHeads(nn.Module):
    """Per-arm position and rotation heads (``arm_modules="separate"``, the authors' form).

    Four attention stacks with their own parameters, index ``2 * head + arm``
    (0 left position, 1 right position, 2 left rotation, 3 right rotation), each
    ``num_layers`` self-attention layers over the stage's whole sequence; stack
    ``(head, arm)`` reads its arm's tokens. Then per stack a ``Dense(D)``
    projection and an MLP ``D -> D -> 3`` (position) or ``4`` (rotation). The
    projected position features also feed the openness MLPs, which belong to
    the stage (``PPIDenoiser``). The stacks share their input, so they run under
    one ``nn.vmap``; the last layer computes the first 2T tokens only (left and
    right arm; see ``PoseHeads``).

    seq: (B, L, D) whose first 2*T rows are the arm tokens (left T, right T).
    Returns eps_pos (B, 2, T, 3), eps_rot (B, 2, T, 4), pos_features (B, 2, T, D).
    """

    num_layers: int
    width: int
    num_heads: int
    ffn_hidden: int
    layer_kwargs: dict | None = None
    activation: str = "relu"

    @nn.compact
    def __call__(self, seq, seq_pos, cond, tokens_per_arm: int):
        b, t, d = seq.shape[0], tokens_per_arm, self.width
        if self.num_layers > 0:
            seqs = _stacked_heads(self, 4, seq, seq_pos, cond, 2 * t)
        else:
            seqs = jnp.broadcast_to(seq[:, : 2 * t], (4, b, 2 * t, d))
        seqs = seqs.reshape(4, b, 2, t, d).astype(jnp.float32)
        # Stack 2 * head + arm reads its own arm's tokens: (4, B, T, D).
        own = jnp.stack([seqs[i, :, i % 2] for i in range(4)])
        init = nn.initializers.lecun_normal()

        def stacked(n, shape):
            return lambda key: jax.vmap(lambda k: init(k, shape))(jax.random.split(key, n))

        proj_w = self.param("proj_kernel", stacked(4, (d, d)))
        proj_b = self.param("proj_bias", nn.initializers.zeros, (4, d))
        feats = jnp.einsum("nbtd,nde->nbte", own, proj_w) + proj_b[:, None, None]
        w1 = self.param("hidden_kernel", stacked(4, (d, d)))
        b1 = self.param("hidden_bias", nn.initializers.zeros, (4, d))
        hidden = activation_fn(self.activation)(
            jnp.einsum("nbtd,nde->nbte", feats, w1) + b1[:, None, None]
        )
        w_pos = self.param("pos_kernel", stacked(2, (d, 3)))
        b_pos = self.param("pos_bias", nn.initializers.zeros, (2, 3))
        w_rot = self.param("rot_kernel", stacked(2, (d, 4)))
        b_rot = self.param("rot_bias", nn.initializers.zeros, (2, 4))
        eps_pos = jnp.einsum("abtd,ado->bato", hidden[:2], w_pos) + b_pos[None, :, None]
        eps_rot = jnp.einsum("abtd,ado->bato", hidden[2:], w_rot) + b_rot[None, :, None]
        return eps_pos, eps_rot, jnp.swapaxes(feats[:2], 0, 1)


def compute_dtype(cfg):
    """The layers' compute dtype (parameters stay float32)."""
    return jnp.bfloat16 if cfg.dtype == "bfloat16" else None


def layer_kwargs(cfg) -> dict:
    """dtype / attention kernel / AdaLN-form settings shared by every attention layer."""
    return dict(
        dtype=compute_dtype(cfg),
        attention_implementation=cfg.get("attention_implementation") or None,
        adaln_kv=bool(cfg.adaln_kv),
        ffn_residual=cfg.ffn_residual,
        rotary_scale=float(cfg.get("rotary_scale", 1.0)),
    )


def stack_kwargs(cfg) -> dict:
    """``layer_kwargs`` plus the settings only attention stacks take (remat, scan unroll)."""
    return dict(
        layer_kwargs(cfg), remat=bool(cfg.remat), unroll=int(cfg.get("layer_scan_unroll", 1))
    )


def _stack(cfg, n, name, prefix_outputs=False):
    return layers.AttentionStack(
        num_layers=n,
        width=cfg.width,
        num_heads=cfg.num_heads,
        ffn_hidden=cfg.ffn_hidden,
        prefix_outputs=prefix_outputs,
        name=name,
        **stack_kwargs(cfg),
    )


def _cross_layers(cfg, prefix):
    kwargs = layer_kwargs(cfg)
    kwargs.pop("adaln_kv")  # keys and values of a cross-attention are the context's
    return [
        layers.AttentionBlock(
            width=cfg.width,
            num_heads=cfg.num_heads,
            ffn_hidden=cfg.ffn_hidden,
            name=f"{prefix}_{i}",
            **kwargs,
        )
        for i in range(cfg.num_cross_layers)
    ]


class PPIDenoiser(nn.Module):
    """The staged denoiser. See the module docstring.

    Attributes:
      cfg: a model config from ``presets.model_config`` whose ``sa_levels``
        radii are already in the units the encoder sees (``policy.py`` converts
        them).
    """

    cfg: object

    def setup(self):
        cfg = self.cfg
        self.use_pointflow, self.use_keypose, self.use_continuous = presets.stages(cfg)
        self.separate_arms = cfg.arm_modules == "separate"
        self.separate_pf_cross = cfg.pointflow_cross == "separate"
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
        if cfg.proprio_cond_mlp:
            self.proprio_cond_mlp = MLP((d, d), activation=act, name="proprio_cond_mlp")
        self.lang_mlp = MLP((d, d), activation=act, name="lang_mlp")
        self.step_mlp = MLP((d, d), activation=act, name="step_mlp")
        self.traj_encoder = nn.Dense(d, name="traj_encoder")
        if not self.separate_arms:
            self.arm_embedding = self.param("arm_embedding", nn.initializers.normal(0.02), (2, d))
        self.cross_layers = _cross_layers(cfg, "cloud_cross")
        if self.use_pointflow and self.separate_pf_cross:
            self.pointflow_cross_layers = _cross_layers(cfg, "pointflow_cross")
        if self.use_keypose or self.use_continuous:
            if self.separate_arms:
                # One layer per arm, only the parameters that reach the output.
                self.lang_cross = [
                    layers.TokenAttention(d, dtype=compute_dtype(cfg), name=f"lang_cross_{a}")
                    for a in range(2)
                ]
            else:
                lang_kwargs = layer_kwargs(cfg)
                del lang_kwargs["ffn_residual"]  # an attention layer without FFN
                self.lang_cross = [
                    layers.RelativeAttention(
                        width=d, num_heads=cfg.num_heads, name="lang_cross", **lang_kwargs
                    )
                ]
            if self.separate_arms:
                self.pose_heads = ArmPoseHeads(
                    cfg.num_head_layers, d, cfg.num_heads, cfg.ffn_hidden, stack_kwargs(cfg),
                    activation=act, name="pose_heads",
                )  # fmt: skip
            else:
                self.pose_heads = PoseHeads(
                    cfg.num_head_layers, d, cfg.num_heads, cfg.ffn_hidden, 4, stack_kwargs(cfg),
                    activation=act, name="pose_heads",
                )  # fmt: skip
        if self.use_pointflow:
            self.query_mlp = MLP((d, d), activation=act, name="query_mlp")
            self.pointflow_stage = _stack(cfg, cfg.num_stage_layers, "pointflow_stage")
            n_pf_head = int(cfg.pointflow_head_layers)
            if n_pf_head > 0:
                self.pointflow_head_stack = _stack(
                    cfg, n_pf_head, "pointflow_head_stack", prefix_outputs=True
                )
                self.pointflow_head_proj = nn.Dense(d, name="pointflow_head_proj")
            self.pointflow_head = MLP(
                (d, 3 * cfg.num_keyposes), activation=act, name="pointflow_head"
            )
        if self.use_keypose:
            self.keypose_stage = _stack(cfg, cfg.num_stage_layers, "keypose_stage")
            if self.separate_arms:
                self.open_keypose = PerArmMLP(d, 1, activation=act, name="open_keypose")
        if self.use_continuous:
            self.continuous_stage = _stack(cfg, cfg.num_stage_layers, "continuous_stage")
            if self.separate_arms:
                self.open_continuous = PerArmMLP(d, 1, activation=act, name="open_continuous")

    # ------------------------------------------------------------------ encode
    def encode(self, points, features, lang, proprio, query_points):
        """Encodes everything that does not depend on the noisy actions.

        Args:
          points: (B, N, 3) normalised cloud xyz.
          features: (B, N, F) normalised per-point features (as
            ``policy._normalise_obs`` makes them from ``point_features``).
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
        axis_scale = cfg.get("sa_axis_scale")
        if axis_scale:
            # PointNet++ in the per-axis frame its radii are given in (presets: sa_frame);
            # the token positions go back to the shared frame of every other token.
            s = jnp.asarray(axis_scale, points.dtype)
            scene_pos, scene_tokens = self.scene_encoder(points * s, features)
            scene_pos = scene_pos / s
        else:
            scene_pos, scene_tokens = self.scene_encoder(points, features)
        if self.use_pointflow:
            query_tokens = self.query_mlp(query_points)
        else:
            # Keep every variant's parameter tree and outputs well-defined.
            query_tokens = jnp.zeros((b, cfg.num_query, cfg.width), scene_tokens.dtype)
        return self.context(
            points,
            self.cloud_mlp(features),
            self.lang_mlp(lang)[:, None, :],
            self.state_mlp(proprio.reshape(b, 16)),
            scene_pos,
            scene_tokens,
            query_points,
            query_tokens,
        )

    def context(
        self,
        points,
        cloud_tokens,
        lang_token,
        state_emb,
        scene_pos,
        scene_tokens,
        query_points,
        query_tokens,
    ):
        """The per-observation part of the denoiser, from encoded tokens.

        These are the inputs the authors' ``DiffusionHeadPPI`` receives
        (``fixed_inputs``); ``experiments.parity`` feeds both models the same ones.

        Args:
          points: (B, N, 3) cloud xyz; cloud_tokens: (B, N, D).
          lang_token: (B, 1, D); state_emb: (B, D) proprio embedding.
          scene_pos: (B, M, 3), scene_tokens: (B, M, D) PointNet++ tokens.
          query_points: (B, Nq, 3), query_tokens: (B, Nq, D).
        Returns:
          dict of context arrays consumed by ``denoise``.
        """
        proprio_emb = state_emb
        if self.cfg.proprio_cond_mlp:
            proprio_emb = self.proprio_cond_mlp(state_emb)
        ctx = dict(
            # Keys and values of the full-cloud cross-attention layers: they depend on
            # neither the noisy actions nor the denoising step, so a sampler computes them
            # once per observation instead of once per step.
            cloud_kv=tuple(
                layer.project_context(cloud_tokens, points) for layer in self.cross_layers
            ),
            scene_pos=scene_pos,
            scene_tokens=scene_tokens,
            proprio_emb=proprio_emb,
            query_pos=query_points,
            query_tokens=query_tokens,
        )
        if self.use_pointflow and self.separate_pf_cross:
            ctx["pointflow_cloud_kv"] = tuple(
                layer.project_context(cloud_tokens, points) for layer in self.pointflow_cross_layers
            )
        if self.use_keypose or self.use_continuous:
            # The language token's key and value (per arm), once per observation.
            ctx["lang_kv"] = tuple(layer.project_context(lang_token) for layer in self.lang_cross)
        return ctx

    # ----------------------------------------------------------------- denoise
    def _language(self, tok, ctx, cond):
        """tok: (B, 2, T, D) -> the same after the language cross-attention (per arm)."""
        if self.separate_arms:
            return jnp.stack(
                [
                    layer(tok[:, a], kv)
                    for a, (layer, kv) in enumerate(
                        zip(self.lang_cross, ctx["lang_kv"], strict=True)
                    )
                ],
                axis=1,
            )
        b, _, t, d = tok.shape
        out = self.lang_cross[0](tok.reshape(b, 2 * t, d), cond=cond, context_kv=ctx["lang_kv"][0])
        return out.reshape(b, 2, t, d)

    def _action_tokens(self, noisy, index_offset, ctx, cond):
        """noisy: (B, 2, T, 7) -> tokens (B, 2, T, D) before the cloud cross-attention.

        Authors' order (``lang_first``): trajectory encoder -> language -> + index
        embedding; otherwise encoder + index (+ arm embedding), language after the
        cloud.
        """
        cfg = self.cfg
        t = noisy.shape[2]
        idx = layers.sinusoidal_embedding(
            jnp.arange(t, dtype=jnp.float32) + index_offset,
            cfg.width,
            shift=int(cfg.sinusoid_shift),
        )
        tok = self.traj_encoder(noisy)
        if not self.separate_arms:
            tok = tok + self.arm_embedding[None, :, None]
        if cfg.lang_first:
            tok = self._language(tok, ctx, cond)
        return tok + idx[None, None]

    def _heads(self, seq, pos, cond, tokens_per_arm, open_mlp):
        """Pose heads on a stage's output -> eps_pos (B,2,T,3), eps_rot (B,2,T,4),
        open (B,2,T) (a logit or the regressed value, ``model.open_head``)."""
        if self.separate_arms:
            eps_pos, eps_rot, feats = self.pose_heads(seq, pos, cond, tokens_per_arm)
            return eps_pos, eps_rot, open_mlp(feats[None])[0, ..., 0]
        p, r = self.pose_heads(seq, pos, cond, tokens_per_arm)
        return p[..., :3], r, p[..., 3]

    def _pointflow(self, seq, seq_pos, cond, query_pos):
        """Stage-output sequence [pointflow ; scene] -> pointflow (B, K, Nq, 3)."""
        cfg = self.cfg
        b, nq, k = seq.shape[0], cfg.num_query, cfg.num_keyposes
        if int(cfg.pointflow_head_layers) > 0:
            feats = self.pointflow_head_stack(seq, seq_pos, cond, None, nq)
            feats = self.pointflow_head_proj(feats)
        else:
            feats = seq[:, :nq]
        out = self.pointflow_head(feats).reshape(b, nq, k, 3).astype(jnp.float32)
        if cfg.pointflow_output == "offset":
            out = query_pos[:, :, None] + out
        return jnp.swapaxes(out, 1, 2)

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
          ``keypose_eps_rot (B,2,K,4)``, ``keypose_open (B,2,K)``,
          ``action_eps_pos (B,2,H,3)``, ``action_eps_rot (B,2,H,4)``,
          ``action_open (B,2,H)``, ``pointflow (B,K,Nq,3)`` (normalised).
          Openness is a logit (``model.open_head="sigmoid"``) or the regressed
          value of ``2 * open - 1`` (``"regress"``).
        """
        cfg = self.cfg
        b = ctx["scene_tokens"].shape[0]
        k, h, nq = cfg.num_keyposes, cfg.horizon, cfg.num_query
        shift = int(cfg.sinusoid_shift)
        t_emb = layers.sinusoidal_embedding(t.astype(jnp.float32), cfg.width, shift=shift)
        cond = self.step_mlp(t_emb) + ctx["proprio_emb"]

        # Token groups that cross-attend the cloud through the action layers.
        groups, group_pos, sizes = [], [], []
        pf_tok = pf_pos = None
        if self.use_pointflow:
            pf_tok, pf_pos = ctx["query_tokens"], ctx["query_pos"]
            if self.separate_pf_cross:
                for layer, kv in zip(
                    self.pointflow_cross_layers, ctx["pointflow_cloud_kv"], strict=True
                ):
                    pf_tok = layer(pf_tok, pf_pos, cond, context_kv=kv)
            else:
                groups.append(pf_tok)
                group_pos.append(pf_pos)
                sizes.append(nq)
        arm_groups = []
        if self.use_keypose:
            chex.assert_shape(noisy_keyposes, (b, 2, k, 7))
            arm_groups.append(("keypose", k, noisy_keyposes, float(h)))
        if self.use_continuous:
            chex.assert_shape(noisy_actions, (b, 2, h, 7))
            arm_groups.append(("continuous", h, noisy_actions, 0.0))
        for _, n, noisy, offset in arm_groups:
            groups.append(self._action_tokens(noisy, offset, ctx, cond).reshape(b, 2 * n, -1))
            group_pos.append(noisy[..., :3].reshape(b, 2 * n, 3))
            sizes.append(2 * n)
        tokens = {}
        if groups:
            x = jnp.concatenate(groups, axis=1)
            x_pos = jnp.concatenate(group_pos, axis=1)
            for layer, kv in zip(self.cross_layers, ctx["cloud_kv"], strict=True):
                x = layer(x, x_pos, cond, context_kv=kv)
            parts = jnp.split(x, list(_cumsum(sizes[:-1])), axis=1)
            pos_parts = jnp.split(x_pos, list(_cumsum(sizes[:-1])), axis=1)
            if self.use_pointflow and not self.separate_pf_cross:
                pf_tok = parts.pop(0)
                pos_parts.pop(0)
            for (name, n, _, _), tok, pos in zip(arm_groups, parts, pos_parts, strict=True):
                if not cfg.lang_first:
                    tok = self._language(tok.reshape(b, 2, n, -1), ctx, cond).reshape(b, 2 * n, -1)
                tokens[name] = (tok, pos)

        out = {}
        seq, seq_pos = ctx["scene_tokens"], ctx["scene_pos"]
        if self.use_pointflow:
            seq = jnp.concatenate([pf_tok, seq], axis=1)
            seq_pos = jnp.concatenate([pf_pos, seq_pos], axis=1)
            seq = self.pointflow_stage(seq, seq_pos, cond)
            out["pointflow"] = self._pointflow(seq, seq_pos, cond, ctx["query_pos"])
        if self.use_keypose:
            kp_tok, kp_pos = tokens["keypose"]
            seq = jnp.concatenate([kp_tok, seq], axis=1)
            seq_pos = jnp.concatenate([kp_pos, seq_pos], axis=1)
            seq = self.keypose_stage(seq, seq_pos, cond)
            open_mlp = self.open_keypose if self.separate_arms else None
            eps_pos, eps_rot, open_ = self._heads(seq, seq_pos, cond, k, open_mlp)
            out.update(keypose_eps_pos=eps_pos, keypose_eps_rot=eps_rot, keypose_open=open_)
        if self.use_continuous:
            if self.use_pointflow or self.use_keypose:
                # The continuous loss must not train the interface stages.
                seq = jax.lax.stop_gradient(seq)
            ct_tok, ct_pos = tokens["continuous"]
            seq = jnp.concatenate([ct_tok, seq], axis=1)
            seq_pos = jnp.concatenate([ct_pos, seq_pos], axis=1)
            seq = self.continuous_stage(seq, seq_pos, cond)
            open_mlp = self.open_continuous if self.separate_arms else None
            eps_pos, eps_rot, open_ = self._heads(seq, seq_pos, cond, h, open_mlp)
            out.update(action_eps_pos=eps_pos, action_eps_rot=eps_rot, action_open=open_)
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
