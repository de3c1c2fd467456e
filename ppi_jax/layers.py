"""Flax Linen building blocks of the PPI denoising transformer.

Post-LayerNorm residual blocks (``LayerNorm(x + f(x))``) as in the authors'
code, dropout 0 (so no dropout layers at all), AdaLN ("FiLM") conditioning on
the denoising step + proprioception, and attention whose queries and keys are
rotated by their 3D positions (``ppi_jax.rotary``) so that logits depend only
on relative positions.

All modules take an optional compute ``dtype`` (e.g. ``jnp.bfloat16``);
parameters stay float32.
"""

from __future__ import annotations

import math
from typing import Any

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp

from ppi_jax import rotary

Dtype = Any


def sinusoidal_embedding(
    x: jax.Array, dim: int, max_period: float = 10000.0, shift: int = 0
) -> jax.Array:
    """Sinusoidal embedding of scalars (denoising steps, token indices).

    ``emb = [sin(x f_0), ..., sin(x f_{h-1}), cos(x f_0), ..., cos(x f_{h-1})]`` with
    ``h = dim / 2`` and ``f_k = max_period ** (-k / (h - shift))``, so ``emb(a) . emb(b)``
    depends only on ``a - b``. ``shift=1`` is the authors' form (their slowest
    frequency is exactly ``1 / max_period``), ``shift=0`` the "Attention is all you
    need" one.

    Args:
      x: (...,) float or int values.
      dim: even embedding size >= 2 (>= 4 when shift=1).
      max_period: period of the slowest frequency, times 2 pi.
      shift: 0 or 1, see above.

    Returns:
      (..., dim) float32.
    """
    if not isinstance(dim, int) or dim < 2 or dim % 2:
        raise ValueError(f"sinusoidal embedding dim must be an even int >= 2, got {dim!r}")
    if max_period <= 0:
        raise ValueError(f"max_period must be > 0, got {max_period}")
    if shift not in (0, 1) or dim // 2 - shift < 1:
        raise ValueError(f"sinusoidal embedding shift must be 0 or 1 below dim/2, got {shift!r}")
    half = dim // 2
    k = jnp.arange(half, dtype=jnp.float32)
    # Each source's expression for the exponent (they round differently in float32): the
    # authors' for shift=1, the original one for shift=0.
    freqs = (
        jnp.exp(k * (-math.log(max_period) / (half - 1)))
        if shift
        else jnp.exp(-math.log(max_period) * k / half)
    )
    angles = jnp.asarray(x, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def _check_tokens(x: jax.Array, width: int, name: str) -> None:
    """Raises ValueError unless ``x`` is a non-empty (B, L, width) array."""
    if x.ndim != 3:
        raise ValueError(f"{name} must have shape (B, L, {width}), got {x.shape}")
    if x.shape[-1] != width:
        raise ValueError(f"{name} feature dim must equal width={width}, got {x.shape}")
    if 0 in x.shape:
        raise ValueError(f"{name} has a zero-length dimension: {x.shape}")


def _check_positions(pos: jax.Array, tokens: jax.Array, name: str) -> None:
    """Raises ValueError unless ``pos`` is (B, L, 3) matching ``tokens`` (B, L, D)."""
    expected = (*tokens.shape[:2], 3)
    if pos.shape != expected:
        raise ValueError(f"{name} must have shape {expected}, got {pos.shape}")


class AdaLN(nn.Module):
    """Adaptive affine modulation ``x * (1 + scale) + shift`` from a condition.

    The projection is zero-initialised, so at init the module is the identity
    and conditioning is learned as a perturbation of an unconditioned net.
    """

    width: int
    dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        """x: (B, L, width), cond: (B, C) -> (B, L, width)."""
        _check_tokens(x, self.width, "AdaLN input")
        if cond.ndim != 2 or cond.shape[0] != x.shape[0]:
            raise ValueError(f"cond must have shape ({x.shape[0]}, C), got {cond.shape}")
        modulation = nn.Dense(
            2 * self.width,
            kernel_init=nn.initializers.zeros,
            bias_init=nn.initializers.zeros,
            dtype=self.dtype,
            name="modulation",
        )(nn.silu(cond))
        scale, shift = jnp.split(modulation[:, None, :], 2, axis=-1)
        return x * (1 + scale) + shift


FFN_RESIDUALS = ("modulated", "raw")


class FeedForward(nn.Module):
    """Post-LN feed-forward block with AdaLN.

    ``residual="modulated"`` (the authors' form): ``a = AdaLN(x)``, output
    ``LayerNorm(a + W2 relu(W1 a))``; ``"raw"``: ``LayerNorm(x + W2 relu(W1 AdaLN(x)))``.
    The two agree while AdaLN is the identity (at initialisation) and without a
    condition.
    """

    width: int
    hidden: int
    use_adaln: bool = True
    dtype: Dtype | None = None
    residual: str = "modulated"

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array | None = None) -> jax.Array:
        """x: (B, L, width), cond: (B, C) or None -> (B, L, width)."""
        _check_tokens(x, self.width, "FeedForward input")
        if self.hidden < 1:
            raise ValueError(f"FeedForward hidden must be >= 1, got {self.hidden}")
        if self.residual not in FFN_RESIDUALS:
            raise ValueError(f"FeedForward residual={self.residual!r}; valid: {FFN_RESIDUALS}")
        a = x
        if self.use_adaln and cond is not None:
            a = AdaLN(self.width, dtype=self.dtype, name="adaln")(x, cond)
        h = nn.Dense(self.hidden, dtype=self.dtype, name="dense_in")(a)
        h = nn.Dense(self.width, dtype=self.dtype, name="dense_out")(nn.relu(h))
        skip = a if self.residual == "modulated" else x
        return nn.LayerNorm(dtype=self.dtype, name="norm")(skip + h)


def attention_kernel(requested: str | None, q: jax.Array, k: jax.Array) -> str | None:
    """The ``implementation`` for ``jax.nn.dot_product_attention`` of one call.

    ``"cudnn"`` is kept only where the fused kernel accepts the shapes (in
    training too): 16-bit inputs, head dim a multiple of 8 and at most 128,
    and even query and key lengths of at least 2. Otherwise XLA's path
    (``None``) runs: e.g. the language cross-attention (one key) or the CPU
    demo model's head dim of 12 (``experiments/configs/ppi.py``). Seen on an
    H200 with jax 0.11.2: the backward pass rejects ``Q 8, KV 1`` and the
    forward pass rejects head dim 12.

    Args:
      requested: the configured implementation (None, "xla" or "cudnn").
      q: (B, Lq, H, Dh) queries; k: (B, Lk, H, Dh) keys.
    """
    if requested == "xla":
        return "xla"
    if requested != "cudnn":
        return None
    lq, dh, lk = q.shape[1], q.shape[3], k.shape[1]
    ok = (
        q.dtype in (jnp.bfloat16, jnp.float16)
        and dh % 8 == 0
        and dh <= 128
        and min(lq, lk) >= 2
        and lq % 2 == 0
        and lk % 2 == 0
    )
    return "cudnn" if ok else None


def softmax_weights(q: jax.Array, k: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Explicit ``softmax(q k^T / sqrt(Dh))`` of the attention ``RelativeAttention`` runs.

    Args:
      q: (B, Lq, H, Dh) rotary-encoded queries; k: (B, Lk, H, Dh) keys.
      mask: (B, 1, 1, Lk) bool (True = attend) or None.

    Returns:
      (B, H, Lq, Lk) float32, rows sum to one.
    """
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
    logits = logits / math.sqrt(q.shape[-1])
    if mask is not None:
        # A finite fill (not -inf) keeps fully masked rows finite, as XLA's path does.
        logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
    return jax.nn.softmax(logits, axis=-1)


class RelativeAttention(nn.Module):
    """Multi-head attention with rotary 3D positions and a post-LN residual.

    ``context=None`` is self-attention: keys and values come from the query
    tokens themselves (``adaln_kv=False``, the authors' form: only the queries
    are AdaLN-modulated) or from the modulated tokens (``adaln_kv=True``), and
    their positions are ``query_pos``.
    Positions are optional (both or neither): without them no rotary encoding
    is applied (the language-token cross-attention).

    Attention runs through ``jax.nn.dot_product_attention`` with
    ``implementation=attention_kernel(attention_implementation, q, k)``; in jax
    0.10 ``None`` means the XLA path on every backend, ``"cudnn"`` asks for the
    fused cuDNN kernel wherever it accepts the shapes (see `attention_kernel`).
    When the ``intermediates`` collection is mutable (``apply(...,
    mutable=["intermediates"])``) the layer also sows its softmax weights
    ``softmax_weights(q, k, mask)`` (B, H, Lq, Lk) as ``attention_weights``;
    otherwise nothing extra is computed.
    """

    width: int
    num_heads: int
    use_adaln: bool = True
    dtype: Dtype | None = None
    attention_implementation: str | None = None
    adaln_kv: bool = False
    rotary_scale: float = 1.0

    def setup(self):
        if self.width < 1 or self.num_heads < 1:
            raise ValueError(
                f"width and num_heads must be >= 1, got width={self.width}, "
                f"num_heads={self.num_heads}"
            )
        if self.width % self.num_heads:
            raise ValueError(f"width={self.width} must be divisible by num_heads={self.num_heads}")
        if (self.width // self.num_heads) % 2:
            raise ValueError(
                f"head dim width/num_heads={self.width // self.num_heads} must be even so "
                "rotary pairs stay inside one head"
            )
        self.adaln = AdaLN(self.width, dtype=self.dtype)
        self.q_proj = nn.Dense(self.width, dtype=self.dtype)
        self.k_proj = nn.Dense(self.width, dtype=self.dtype)
        self.v_proj = nn.Dense(self.width, dtype=self.dtype)
        self.out_proj = nn.Dense(self.width, dtype=self.dtype)
        self.norm = nn.LayerNorm(dtype=self.dtype)

    def _rotary(self, pos: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Rotary cosines and sines of positions (B, L, 3) scaled by ``rotary_scale``."""
        scale = float(self.rotary_scale)
        return rotary.rotary_cos_sin(pos if scale == 1.0 else pos * scale, self.width)

    def _split(self, t: jax.Array) -> jax.Array:
        return einops.rearrange(t, "b l (h d) -> b l h d", h=self.num_heads)

    def project_context(
        self, context: jax.Array, context_pos: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """Keys and values of ``context`` tokens, keys rotated by ``context_pos`` when given.

        They depend on neither the queries nor the AdaLN condition, so a
        cross-attention to a fixed context (the point cloud, across the
        denoising steps of one sample) can compute them once and pass them to
        ``__call__`` as ``context_kv``.

        Args:
          context: (B, Lk, D); context_pos: (B, Lk, 3) or None.

        Returns:
          (k, v), each (B, Lk, H, Dh).
        """
        _check_tokens(context, self.width, "context")
        k = self.k_proj(context)
        v = self.v_proj(context)
        if context_pos is not None:
            _check_positions(context_pos, context, "context_pos")
            k = rotary.apply_rotary(k, *self._rotary(context_pos))
        return self._split(k), self._split(v)

    def _heads(
        self, query, context, query_pos, context_pos, cond, context_mask, num_queries, context_kv
    ):
        """Shared front end of ``__call__`` and ``attention_weights``.

        Returns:
          q: (B, Lq, H, Dh) (Lq = num_queries when given), k and v: (B, Lk, H, Dh),
          mask: (B, 1, 1, Lk) bool or None.
        """
        _check_tokens(query, self.width, "query")
        if num_queries is not None:
            if context is not None or context_kv is not None:
                raise ValueError("num_queries is for self-attention only (context must be None)")
            if not 1 <= num_queries <= query.shape[1]:
                raise ValueError(
                    f"num_queries={num_queries} must be in [1, {query.shape[1]}] "
                    f"(query {query.shape})"
                )
        if context_kv is not None and (context is not None or context_pos is not None):
            raise ValueError(
                "context_kv replaces context and context_pos: pass one or the other "
                "(context_pos goes to project_context)"
            )
        if (query_pos is None) != (context_pos is None) and context is not None:
            raise ValueError(
                "query_pos and context_pos must be given together or both be None, got "
                f"query_pos={'None' if query_pos is None else query_pos.shape}, "
                f"context_pos={'None' if context_pos is None else context_pos.shape}"
            )
        if context is None and context_kv is None and context_pos is not None:
            raise ValueError(
                "self-attention (context=None) takes its positions from query_pos; "
                "context_pos must be None"
            )
        if query_pos is not None:
            _check_positions(query_pos, query, "query_pos")
        if cond is not None and self.use_adaln:
            h = self.adaln(query, cond)
        else:
            h = query
        if context_kv is None:
            if context is None:
                context, context_pos = (h if self.adaln_kv else query), query_pos
            _check_tokens(context, self.width, "context")
            if context.shape[0] != query.shape[0]:
                raise ValueError(
                    f"query and context batch sizes differ: {query.shape} vs {context.shape}"
                )
            k, v = self.project_context(context, context_pos)
        else:
            k, v = context_kv
            head_dim = self.width // self.num_heads
            expected = (query.shape[0], k.shape[1], self.num_heads, head_dim)
            if k.shape != expected or v.shape != expected:
                raise ValueError(
                    f"context_kv must be two arrays of shape (B, Lk, H, Dh) = {expected}, "
                    f"got {k.shape} and {v.shape}"
                )
        if num_queries is not None:
            # Keys and values from every token; queries (and their outputs) only for the first.
            h = h[:, :num_queries]
            query_pos = None if query_pos is None else query_pos[:, :num_queries]
        q = self.q_proj(h)
        if query_pos is not None:
            # Rotate over the full width before the head split (REFERENCE.md §2).
            q = rotary.apply_rotary(q, *self._rotary(query_pos))
        mask = None
        if context_mask is not None:
            expected = k.shape[:2]
            if context_mask.shape != expected:
                raise ValueError(
                    f"context_mask must have shape {expected}, got {context_mask.shape}"
                )
            mask = context_mask.astype(bool)[:, None, None, :]
        return self._split(q), k, v, mask

    def __call__(
        self,
        query: jax.Array,
        context: jax.Array | None = None,
        query_pos: jax.Array | None = None,
        context_pos: jax.Array | None = None,
        cond: jax.Array | None = None,
        context_mask: jax.Array | None = None,
        num_queries: int | None = None,
        context_kv: tuple[jax.Array, jax.Array] | None = None,
    ) -> jax.Array:
        """Attends ``query`` tokens to ``context`` tokens (or to themselves).

        Args:
          query: (B, Lq, D) with D == width.
          context: (B, Lk, D) or None for self-attention.
          query_pos: (B, Lq, 3) or None.
          context_pos: (B, Lk, 3) or None (None for self-attention).
          cond: (B, C) AdaLN condition or None.
          context_mask: (B, Lk) bool, True = attend; None attends to all.
            A query whose context is entirely masked gets uniform weights.
          num_queries: self-attention only: keys and values from all Lq tokens,
            outputs for the first ``num_queries`` only (equal to the first rows of
            the full output, for the cost of the shorter query set).
          context_kv: ``project_context(context, context_pos)`` computed
            beforehand, instead of ``context`` and ``context_pos`` (pass
            ``query_pos`` exactly when ``context_pos`` was given there).

        Returns:
          (B, Lq, D) (Lq = num_queries when given): ``LayerNorm(query + W_o attention)``.
        """
        q, k, v, mask = self._heads(
            query, context, query_pos, context_pos, cond, context_mask, num_queries, context_kv
        )
        if self.is_mutable_collection("intermediates"):
            # Only for inspection (ppi_jax.attention_maps); the output below is unchanged.
            self.sow("intermediates", "attention_weights", softmax_weights(q, k, mask))
        if num_queries is not None:
            query = query[:, :num_queries]
        if k.shape[1] == 1:
            # One key (the language token): its softmax weight is exactly 1 whatever the
            # query or the mask (a fully masked row is uniform), so every query receives v.
            # Project that one token and broadcast instead of running attention per query:
            # the same output and gradients (the weights' gradient is 0: a one-element
            # softmax is constant), and q_proj/AdaLN drop out of the compiled program,
            # which saves a dozen small GPU kernels per denoising step at batch 1.
            return self.norm(query + self.out_proj(einops.rearrange(v, "b l h d -> b l (h d)")))
        attended = jax.nn.dot_product_attention(
            q, k, v, mask=mask, implementation=attention_kernel(self.attention_implementation, q, k)
        )
        attended = einops.rearrange(attended, "b l h d -> b l (h d)")
        return self.norm(query + self.out_proj(attended))

    def attention_weights(
        self,
        query: jax.Array,
        context: jax.Array | None = None,
        query_pos: jax.Array | None = None,
        context_pos: jax.Array | None = None,
        cond: jax.Array | None = None,
        context_mask: jax.Array | None = None,
    ) -> jax.Array:
        """Softmax attention weights of ``__call__`` (same arguments).

        Use with ``module.apply(variables, ..., method="attention_weights")``.

        Returns:
          (B, H, Lq, Lk) float32, rows sum to one.
        """
        q, k, _, mask = self._heads(
            query, context, query_pos, context_pos, cond, context_mask, None, None
        )
        return softmax_weights(q, k, mask)


class TokenAttention(nn.Module):
    """Cross-attention to ONE context token, in closed form: ``LayerNorm(x + W_o v)``.

    With a single key every query's softmax weight is exactly 1, so the
    attention output is the token's projected value for every query, whatever
    the query, its positions or an AdaLN condition; query and key projections
    cannot reach the output. This module keeps only the parameters that can:
    the value and output projections and the LayerNorm (the authors' language
    layer without its inert query/key weights; ``RelativeAttention`` computes the
    same for a one-token context).
    """

    width: int
    dtype: Dtype | None = None

    def setup(self):
        self.v_proj = nn.Dense(self.width, dtype=self.dtype)
        self.out_proj = nn.Dense(self.width, dtype=self.dtype)
        self.norm = nn.LayerNorm(dtype=self.dtype)

    def project_context(self, token: jax.Array) -> jax.Array:
        """token: (B, 1, D) -> its output contribution ``W_o W_v token`` (B, 1, D)."""
        _check_tokens(token, self.width, "context token")
        if token.shape[1] != 1:
            raise ValueError(f"TokenAttention takes one context token, got {token.shape}")
        return self.out_proj(self.v_proj(token))

    def __call__(self, x: jax.Array, context_out: jax.Array) -> jax.Array:
        """x: (B, L, D), context_out: ``project_context(token)`` (B, 1, D) -> (B, L, D)."""
        _check_tokens(x, self.width, "query")
        return self.norm(x + context_out)


class AttentionBlock(nn.Module):
    """One (self- or cross-) ``RelativeAttention`` layer followed by a ``FeedForward``.

    ``adaln_kv`` goes to the attention, ``ffn_residual`` to the feed-forward's
    ``residual``.
    """

    width: int
    num_heads: int
    ffn_hidden: int
    use_adaln: bool = True
    dtype: Dtype | None = None
    attention_implementation: str | None = None
    adaln_kv: bool = False
    ffn_residual: str = "modulated"
    rotary_scale: float = 1.0

    def setup(self):
        self.attention = RelativeAttention(
            self.width,
            self.num_heads,
            use_adaln=self.use_adaln,
            dtype=self.dtype,
            attention_implementation=self.attention_implementation,
            adaln_kv=self.adaln_kv,
            rotary_scale=self.rotary_scale,
        )
        self.ffn = FeedForward(
            self.width,
            self.ffn_hidden,
            use_adaln=self.use_adaln,
            dtype=self.dtype,
            residual=self.ffn_residual,
        )

    def project_context(self, context, context_pos=None):
        """The attention's ``RelativeAttention.project_context``: (k, v), each (B, Lk, H, Dh)."""
        return self.attention.project_context(context, context_pos)

    def __call__(
        self,
        x: jax.Array,
        x_pos: jax.Array | None,
        cond: jax.Array | None,
        context: jax.Array | None = None,
        context_pos: jax.Array | None = None,
        context_mask: jax.Array | None = None,
        num_queries: int | None = None,
        context_kv: tuple[jax.Array, jax.Array] | None = None,
    ) -> jax.Array:
        """x: (B, L, D), x_pos: (B, L, 3) or None, cond: (B, C) or None,
        context: (B, Lk, D) or None (self-attention), context_pos: (B, Lk, 3) or None,
        context_mask: (B, Lk) bool or None (for self-attention it masks the L tokens
        as keys), num_queries: self-attention only, outputs for the first
        ``num_queries`` tokens only (see ``RelativeAttention``), context_kv:
        ``project_context(context, context_pos)`` instead of context and
        context_pos -> (B, L, D) (L = num_queries when given)."""
        x = self.attention(
            x, context, x_pos, context_pos, cond, context_mask, num_queries, context_kv
        )
        return self.ffn(x, cond)


class _StackLayer(nn.Module):
    """One self-attention ``AttentionBlock`` of a stack, with the ``(carry, x) -> (carry, y)``
    signature of ``nn.scan``; ``num_queries`` set: outputs for the first tokens only."""

    width: int
    num_heads: int
    ffn_hidden: int
    use_adaln: bool
    dtype: Dtype | None
    attention_implementation: str | None
    adaln_kv: bool
    ffn_residual: str
    num_queries: int | None = None
    rotary_scale: float = 1.0

    @nn.compact
    def __call__(self, x, x_pos, cond, mask):
        block = AttentionBlock(
            self.width,
            self.num_heads,
            self.ffn_hidden,
            use_adaln=self.use_adaln,
            dtype=self.dtype,
            attention_implementation=self.attention_implementation,
            adaln_kv=self.adaln_kv,
            ffn_residual=self.ffn_residual,
            rotary_scale=self.rotary_scale,
            name="block",
        )
        return block(x, x_pos, cond, context_mask=mask, num_queries=self.num_queries), None


class AttentionStack(nn.Module):
    """``num_layers`` self-attention ``AttentionBlock`` s over the same tokens.

    The layers run under ``nn.scan`` (parameters stacked on a leading layer
    axis: ``params["layers"]["block"][...]`` has shape ``(num_layers, ...)``),
    so the block is traced and compiled once whatever the depth. Measured with
    ``jit(...).lower().compile()`` on the shared 2-core CPU box (width 64, 4
    heads, B=2, L=16; noisy, other jobs running): at 4 layers scan and an
    unrolled Python loop are within noise (forward ~1-2 s, gradient ~2-5 s);
    at 12 layers the scan's forward compile stayed ~1-2.5 s while the loop's
    grew to ~5-7.5 s, so the layers are scanned. ``unroll`` layers run per
    scan iteration (0 or >= ``num_layers``: the whole stack, no loop); the
    parameters are the same whatever it is. ``remat=True`` recomputes each
    layer's activations in the backward pass instead of storing them.

    ``prefix_outputs=True`` (the pose heads, which read only their stage's arm
    tokens): the call takes ``num_outputs`` and the last layer computes queries,
    feed-forward and outputs for the first ``num_outputs`` tokens only (keys
    and values still come from all of them), which gives exactly the first rows
    of the full stack's output. Its parameters then sit apart:
    ``params["layers"]`` holds the first ``num_layers - 1`` (absent for one
    layer) and ``params["last"]["block"]`` the last.
    """

    num_layers: int
    width: int
    num_heads: int
    ffn_hidden: int
    use_adaln: bool = True
    dtype: Dtype | None = None
    attention_implementation: str | None = None
    remat: bool = False
    unroll: int = 1
    prefix_outputs: bool = False
    adaln_kv: bool = False
    ffn_residual: str = "modulated"
    rotary_scale: float = 1.0

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        x_pos: jax.Array | None,
        cond: jax.Array | None,
        mask: jax.Array | None = None,
        num_outputs: int | None = None,
    ) -> jax.Array:
        """x: (B, L, D), x_pos: (B, L, 3) or None, cond: (B, C) or None,
        mask: (B, L) bool key mask or None, num_outputs: int iff ``prefix_outputs``
        -> (B, L, D), or (B, num_outputs, D) with ``prefix_outputs``."""
        if self.num_layers < 1:
            raise ValueError(f"AttentionStack num_layers must be >= 1, got {self.num_layers}")
        if self.prefix_outputs != (num_outputs is not None):
            raise ValueError(
                f"AttentionStack(prefix_outputs={self.prefix_outputs}) needs num_outputs "
                f"{'as an int' if self.prefix_outputs else 'to be None'}, got {num_outputs!r}"
            )
        args = (
            self.width,
            self.num_heads,
            self.ffn_hidden,
            self.use_adaln,
            self.dtype,
            self.attention_implementation,
            self.adaln_kv,
            self.ffn_residual,
        )
        num_scanned = self.num_layers - 1 if self.prefix_outputs else self.num_layers
        layer_cls = nn.remat(_StackLayer) if self.remat else _StackLayer
        if num_scanned > 0:
            scanned = nn.scan(
                layer_cls,
                # Sown attention weights stack on the layer axis too: (num_layers, B, H, L, L).
                variable_axes={"params": 0, "intermediates": 0},
                split_rngs={"params": True},
                in_axes=(nn.broadcast, nn.broadcast, nn.broadcast),
                length=num_scanned,
                unroll=num_scanned if self.unroll <= 0 else min(self.unroll, num_scanned),
            )
            x, _ = scanned(*args, rotary_scale=self.rotary_scale, name="layers")(
                x, x_pos, cond, mask
            )
        if self.prefix_outputs:
            x, _ = layer_cls(*args, num_outputs, rotary_scale=self.rotary_scale, name="last")(
                x, x_pos, cond, mask
            )
        return x


def full_stack_params(params: dict) -> dict:
    """``AttentionStack(prefix_outputs=True)`` parameters -> those of the plain stack.

    Stacks ``params["last"]["block"]`` under ``params["layers"]["block"]`` as layer
    ``num_layers - 1``, so the same weights run as an ordinary ``AttentionStack``
    (outputs for every token). For tests and for inspecting the pose heads.
    """
    last = jax.tree.map(lambda a: a[None], params["last"]["block"])
    if "layers" not in params:
        return {"layers": {"block": last}}
    stacked = jax.tree.map(
        lambda a, b: jnp.concatenate([a, b], axis=0), params["layers"]["block"], last
    )
    return {"layers": {"block": stacked}}
