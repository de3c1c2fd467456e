"""DDPM / DDIM diffusion with epsilon prediction, as pure functions.

Notation: ``abar_t = prod_{s<=t} (1 - beta_s)`` (``alphas_cumprod``), timesteps
``t = 0 .. T-1`` where ``t = 0`` is the least noisy level. Forward noising is

    x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps,   eps ~ N(0, I).

Several arrays can be diffused together under one shared timestep, each with
its own schedule (PPI: positions with ``scaled_linear``, rotations with
``squaredcos_cap_v2``); ``sample`` runs the whole reverse process as a single
``lax.scan``.

Per-sample timesteps ``t`` are either scalars or ``(B,)`` int arrays; they are
broadcast over the trailing axes of arrays with a leading batch axis B.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
SAMPLERS = ("ddpm", "ddim")


@flax.struct.dataclass
class Schedule:
    """A discrete noise schedule; every field is (T,) float32."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_train_steps(self) -> int:
        return self.betas.shape[0]


def _cosine_alpha_bar(s: np.ndarray) -> np.ndarray:
    """Nichol & Dhariwal's continuous abar(s) for s in [0, 1] (float64)."""
    return np.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def make_schedule(
    name: str,
    num_train_steps: int = 1000,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
) -> Schedule:
    """Builds a named beta schedule (computed in float64, stored as float32).

    Args:
      name: ``"linear"`` (betas linear in [beta_start, beta_end]),
        ``"scaled_linear"`` (betas = linspace(sqrt(beta_start), sqrt(beta_end))**2)
        or ``"squaredcos_cap_v2"`` (cosine abar, betas capped at 0.999; ignores
        beta_start/beta_end).
      num_train_steps: T >= 1.

    Returns:
      Schedule with (T,) betas, alphas = 1 - betas and their cumulative product.
    """
    if name not in SCHEDULES:
        raise ValueError(f"unknown schedule {name!r}; valid: {SCHEDULES}")
    if not isinstance(num_train_steps, int | np.integer) or num_train_steps < 1:
        raise ValueError(f"num_train_steps must be an int >= 1, got {num_train_steps!r}")
    if not 0.0 < beta_start <= beta_end < 1.0:
        raise ValueError(
            f"need 0 < beta_start <= beta_end < 1, got beta_start={beta_start}, beta_end={beta_end}"
        )
    T = int(num_train_steps)
    if name == "linear":
        betas = np.linspace(beta_start, beta_end, T, dtype=np.float64)
    elif name == "scaled_linear":
        betas = np.linspace(math.sqrt(beta_start), math.sqrt(beta_end), T, dtype=np.float64) ** 2
    else:
        grid = np.arange(T + 1, dtype=np.float64) / T
        abar = _cosine_alpha_bar(grid)
        betas = np.minimum(1.0 - abar[1:] / abar[:-1], 0.999)
    alphas = 1.0 - betas
    return Schedule(
        betas=jnp.asarray(betas, jnp.float32),
        alphas=jnp.asarray(alphas, jnp.float32),
        alphas_cumprod=jnp.asarray(np.cumprod(alphas), jnp.float32),
    )


def _per_sample(values: jax.Array, ndim: int, batch: int) -> jax.Array:
    """Reshapes scalar or (B,) per-sample values to broadcast against (B, ...) arrays."""
    values = jnp.asarray(values)
    if values.ndim == 0:
        return values
    if values.shape != (batch,):
        raise ValueError(f"timesteps must be a scalar or have shape ({batch},), got {values.shape}")
    return values.reshape((batch,) + (1,) * (ndim - 1))


def _gather(table: jax.Array, t: jax.Array, x: jax.Array) -> jax.Array:
    """table[t] shaped to broadcast against x: (B, ...)."""
    t = jnp.asarray(t)
    if not jnp.issubdtype(t.dtype, jnp.integer):
        raise ValueError(f"timesteps must be integers, got dtype {t.dtype}")
    if x.ndim < 1:
        raise ValueError(f"arrays must have a leading batch axis, got shape {x.shape}")
    return _per_sample(table[t], x.ndim, x.shape[0])


def _alpha_bar_prev(schedule: Schedule, t_prev: jax.Array) -> jax.Array:
    """abar at t_prev, with abar = 1 (no noise) for t_prev < 0."""
    t_prev = jnp.asarray(t_prev)
    return jnp.where(t_prev >= 0, schedule.alphas_cumprod[jnp.maximum(t_prev, 0)], 1.0)


def add_noise(schedule: Schedule, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """Forward process q(x_t | x_0).

    Args:
      x0, noise: (B, ...).
      t: (B,) int (or a scalar int).

    Returns:
      (B, ...) ``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``.
    """
    if x0.shape != noise.shape:
        raise ValueError(f"x0 and noise shapes differ: {x0.shape} vs {noise.shape}")
    abar = _gather(schedule.alphas_cumprod, t, x0)
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise


def predict_x0(schedule: Schedule, xt: jax.Array, eps: jax.Array, t: jax.Array) -> jax.Array:
    """Inverts the forward process given the noise: (B, ...) x0 estimate."""
    if xt.shape != eps.shape:
        raise ValueError(f"xt and eps shapes differ: {xt.shape} vs {eps.shape}")
    abar = _gather(schedule.alphas_cumprod, t, xt)
    return (xt - jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(abar)


def posterior_mean_variance(
    schedule: Schedule, x0: jax.Array, xt: jax.Array, t: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Exact Gaussian posterior q(x_{t-1} | x_t, x_0).

    ``mean = sqrt(abar_{t-1}) beta_t / (1 - abar_t) x0
           + sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t) xt``,
    ``variance = (1 - abar_{t-1}) / (1 - abar_t) beta_t``, with abar_{-1} = 1.

    beta_t and alpha_t are recomputed as ``1 - abar_t / abar_{t-1}`` from the
    stored float32 ``alphas_cumprod`` (as diffusers does): the reverse step is
    then consistent with the noise levels of ``add_noise`` and with
    ``ddim_step``, and at t = 0 the x0 coefficient is exactly 1 (mean = x0).
    The price is float32 rounding of the ratio: for the smallest betas (~1e-4)
    the variance carries a relative error of up to ~1e-3.

    Args:
      x0, xt: (B, ...).
      t: (B,) int or scalar int.

    Returns:
      (mean, variance), both shaped like xt.
    """
    if x0.shape != xt.shape:
        raise ValueError(f"x0 and xt shapes differ: {x0.shape} vs {xt.shape}")
    t = jnp.asarray(t)
    abar = _gather(schedule.alphas_cumprod, t, xt)
    abar_prev = _per_sample(_alpha_bar_prev(schedule, t - 1), xt.ndim, xt.shape[0])
    alpha = abar / abar_prev
    beta = 1.0 - alpha
    one_minus_abar = 1.0 - abar
    mean = (jnp.sqrt(abar_prev) * beta / one_minus_abar) * x0 + (
        jnp.sqrt(alpha) * (1.0 - abar_prev) / one_minus_abar
    ) * xt
    variance = (1.0 - abar_prev) / one_minus_abar * beta
    return mean, jnp.broadcast_to(variance, xt.shape)


def _maybe_clip(x0: jax.Array, clip_sample: float | None) -> jax.Array:
    if clip_sample is None:
        return x0
    if clip_sample <= 0:
        raise ValueError(f"clip_sample must be > 0 or None, got {clip_sample}")
    return jnp.clip(x0, -clip_sample, clip_sample)


def ddpm_step(
    schedule: Schedule,
    eps: jax.Array,
    t: jax.Array,
    xt: jax.Array,
    key: jax.Array,
    *,
    clip_sample: float | None = None,
) -> jax.Array:
    """One ancestral DDPM step x_t -> x_{t-1} ("fixed_small" variance).

    Args:
      eps: (B, ...) predicted noise.
      t: scalar int or (B,) int current timestep.
      xt: (B, ...) current sample.
      key: PRNG key for the step's noise; no noise is added where t == 0.
      clip_sample: if set, the x0 estimate is clipped to [-clip, clip] first.

    Returns:
      (B, ...) x_{t-1}.
    """
    t = jnp.asarray(t)
    x0 = _maybe_clip(predict_x0(schedule, xt, eps, t), clip_sample)
    mean, variance = posterior_mean_variance(schedule, x0, xt, t)
    noise = jax.random.normal(key, xt.shape, xt.dtype)
    add = _per_sample(t > 0, xt.ndim, xt.shape[0])
    return mean + jnp.where(add, jnp.sqrt(variance), 0.0) * noise


def ddim_timesteps(num_train_steps: int, num_inference_steps: int) -> jax.Array:
    """Descending DDIM timesteps with diffusers' "leading" spacing.

    ``step = T // S``; timesteps ``= [(S-1) step, ..., step, 0]``.

    Returns:
      (S,) int32.
    """
    if not 1 <= num_inference_steps <= num_train_steps:
        raise ValueError(
            f"num_inference_steps must be in [1, num_train_steps={num_train_steps}], "
            f"got {num_inference_steps}"
        )
    step = num_train_steps // num_inference_steps
    return jnp.asarray(np.arange(num_inference_steps)[::-1] * step, jnp.int32)


def ddim_step(
    schedule: Schedule,
    eps: jax.Array,
    t: jax.Array,
    t_prev: jax.Array,
    xt: jax.Array,
    key: jax.Array,
    *,
    eta: float = 0.0,
    clip_sample: float | None = None,
) -> jax.Array:
    """One DDIM step x_t -> x_{t_prev}.

    ``x_prev = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev - sigma^2) eps + sigma z`` with
    ``sigma = eta sqrt((1 - abar_prev) / (1 - abar_t)) sqrt(1 - abar_t / abar_prev)``.

    Args:
      eps: (B, ...) predicted noise.
      t, t_prev: scalar int or (B,) int; t_prev < 0 means abar_prev = 1, so the
        step returns the x0 estimate.
      xt: (B, ...).
      key: PRNG key, used only when eta > 0.
      eta: Python float (static); 0 is deterministic DDIM, 1 matches DDPM's posterior
        variance.
      clip_sample: if set, the x0 estimate is clipped to [-clip, clip]; eps is kept.

    Returns:
      (B, ...) x_{t_prev}.
    """
    if eta < 0:
        raise ValueError(f"eta must be >= 0, got {eta}")
    x0 = _maybe_clip(predict_x0(schedule, xt, eps, t), clip_sample)
    abar = _gather(schedule.alphas_cumprod, t, xt)
    abar_prev = _per_sample(_alpha_bar_prev(schedule, t_prev), xt.ndim, xt.shape[0])
    sigma = eta * jnp.sqrt((1.0 - abar_prev) / (1.0 - abar) * (1.0 - abar / abar_prev))
    # Clamp: rounding can make 1 - abar_prev - sigma^2 slightly negative when eta = 1.
    direction = jnp.sqrt(jnp.maximum(1.0 - abar_prev - sigma**2, 0.0)) * eps
    x_prev = jnp.sqrt(abar_prev) * x0 + direction
    if eta > 0:
        x_prev = x_prev + sigma * jax.random.normal(key, xt.shape, xt.dtype)
    return x_prev


EpsFn = Callable[[tuple[jax.Array, ...], jax.Array], tuple[tuple[jax.Array, ...], Any]]


def sample(
    eps_fn: EpsFn,
    schedules: Sequence[Schedule],
    x_T: Sequence[jax.Array],
    key: jax.Array,
    *,
    sampler: str = "ddim",
    num_steps: int = 20,
    eta: float = 0.0,
    clip_sample: float | None = None,
    unroll: int = 1,
) -> tuple[tuple[jax.Array, ...], Any]:
    """Runs the reverse process from pure noise as one ``lax.scan``.

    Args:
      eps_fn: ``eps_fn(x, t) -> (eps, aux)`` with x and eps tuples shaped like
        ``x_T`` and t (B,) int32, the same timestep for every array.
      schedules: one Schedule per array of ``x_T``, all with the same T.
      x_T: tuple of (B, ...) arrays of initial noise.
      key: PRNG key; step i uses ``fold_in(key, i)``, split once per array.
      sampler: ``"ddpm"`` (all T steps, num_steps ignored) or ``"ddim"``
        (``ddim_timesteps(T, num_steps)``).
      eta: DDIM noise scale (ignored by DDPM).
      clip_sample: clip bound of the x0 estimates, or None.
      unroll: denoising steps per iteration of the scan's loop (0: all of them,
        straight-line code with no loop; same result, longer compile).

    Returns:
      (x_0 tuple, aux of the last eps_fn call).
    """
    if not isinstance(unroll, int) or isinstance(unroll, bool) or unroll < 0:
        raise ValueError(f"unroll must be an int >= 0 (0 = all steps), got {unroll!r}")
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; valid: {SAMPLERS}")
    x_T = tuple(x_T)
    schedules = tuple(schedules)
    if not x_T:
        raise ValueError("x_T must hold at least one array")
    if len(schedules) != len(x_T):
        raise ValueError(f"got {len(schedules)} schedules for {len(x_T)} arrays in x_T")
    num_train = {s.num_train_steps for s in schedules}
    if len(num_train) != 1:
        raise ValueError(f"schedules must share num_train_steps, got {sorted(num_train)}")
    (T,) = num_train
    batch = x_T[0].shape[0] if x_T[0].ndim else None
    if batch is None or any(x.ndim < 1 or x.shape[0] != batch for x in x_T):
        raise ValueError(f"x_T arrays need one leading batch size, got {[x.shape for x in x_T]}")
    _maybe_clip(jnp.zeros(()), clip_sample)  # validates clip_sample early

    if sampler == "ddpm":
        timesteps = jnp.arange(T - 1, -1, -1, dtype=jnp.int32)
    else:
        timesteps = ddim_timesteps(T, num_steps)
    prev_timesteps = jnp.concatenate([timesteps[1:], jnp.array([-1], jnp.int32)])
    step_ids = jnp.arange(timesteps.shape[0], dtype=jnp.int32)

    def batch_t(t):
        return jnp.full((batch,), t, jnp.int32)

    # The scan carry needs aux's structure before the first call; tracing once
    # abstractly costs no compute.
    _, aux_shape = jax.eval_shape(eps_fn, x_T, batch_t(timesteps[0]))
    aux0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux_shape)

    def body(carry, step):
        x, _ = carry
        i, t, t_prev = step
        eps, aux = eps_fn(x, batch_t(t))
        eps = tuple(eps)
        if len(eps) != len(x):
            raise ValueError(f"eps_fn returned {len(eps)} arrays for {len(x)} inputs")
        keys = jax.random.split(jax.random.fold_in(key, i), len(x))
        if sampler == "ddpm":
            new_x = tuple(
                ddpm_step(s, e, t, xi, k, clip_sample=clip_sample)
                for s, e, xi, k in zip(schedules, eps, x, keys, strict=True)
            )
        else:
            new_x = tuple(
                ddim_step(s, e, t, t_prev, xi, k, eta=eta, clip_sample=clip_sample)
                for s, e, xi, k in zip(schedules, eps, x, keys, strict=True)
            )
        # Keep the carry's dtypes fixed (e.g. bfloat16 x with float32 schedules).
        new_x = tuple(n.astype(xi.dtype) for n, xi in zip(new_x, x, strict=True))
        aux = jax.tree.map(lambda a, s: jnp.asarray(a, s.dtype), aux, aux_shape)
        return (new_x, aux), None

    n = int(timesteps.shape[0])
    (x0, aux), _ = jax.lax.scan(
        body,
        (x_T, aux0),
        (step_ids, timesteps, prev_timesteps),
        unroll=n if unroll == 0 else min(unroll, n),
    )
    return x0, aux
