"""Tests of the diffusion schedules, update rules and scan samplers."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import diffusion

T = 1000


@pytest.fixture(scope="module")
def schedules():
    return {
        name: diffusion.make_schedule(name, T)
        for name in ("linear", "scaled_linear", "squaredcos_cap_v2")
    }


# ---------------------------------------------------------------- schedules


def test_alphas_cumprod_match_closed_forms(schedules):
    steps = np.arange(T, dtype=np.float64)
    # scaled_linear: abar_t = exp(sum_{s<=t} log(1 - beta_s)), beta_s quadratic in s.
    beta = (np.sqrt(1e-4) + (np.sqrt(0.02) - np.sqrt(1e-4)) * steps / (T - 1)) ** 2
    abar = np.exp(np.cumsum(np.log1p(-beta)))
    np.testing.assert_allclose(
        np.asarray(schedules["scaled_linear"].alphas_cumprod), abar, atol=1e-6
    )
    beta_lin = 1e-4 + (0.02 - 1e-4) * steps / (T - 1)
    abar_lin = np.exp(np.cumsum(np.log1p(-beta_lin)))
    np.testing.assert_allclose(np.asarray(schedules["linear"].alphas_cumprod), abar_lin, atol=1e-6)
    # cosine: the product telescopes to f((t + 1) / T) / f(0) wherever the 0.999 cap is inactive.
    f = lambda s: np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2
    cosine = schedules["squaredcos_cap_v2"]
    np.testing.assert_allclose(
        np.asarray(cosine.alphas_cumprod[:-1]), f((steps[:-1] + 1) / T) / f(0.0), atol=1e-6
    )
    assert float(cosine.betas[-1]) == pytest.approx(0.999)  # capped: 1 - f(1)/f(1 - 1/T) ~ 1
    assert np.all(np.diff(np.asarray(cosine.alphas_cumprod)) < 0)
    for s in schedules.values():
        assert s.betas.dtype == s.alphas.dtype == s.alphas_cumprod.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(s.alphas), 1 - np.asarray(s.betas), atol=1e-7)


def test_make_schedule_errors():
    with pytest.raises(ValueError, match="scaled_linear"):
        diffusion.make_schedule("cosine")
    with pytest.raises(ValueError, match="num_train_steps"):
        diffusion.make_schedule("linear", 0)
    with pytest.raises(ValueError, match="beta_start"):
        diffusion.make_schedule("linear", 10, beta_start=0.1, beta_end=0.01)


# ---------------------------------------------------------------- forward process and posterior


def test_noising_then_predict_x0_recovers_x0(schedules):
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(4, 3, 2)).astype(np.float32)
    noise = rng.normal(size=(4, 3, 2)).astype(np.float32)
    t = jnp.array([0, 10, 500, 900])
    for s in schedules.values():
        xt = diffusion.add_noise(s, x0, noise, t)
        abar = np.asarray(s.alphas_cumprod, np.float64)[np.asarray(t)][:, None, None]
        np.testing.assert_allclose(
            np.asarray(xt), np.sqrt(abar) * x0 + np.sqrt(1 - abar) * noise, atol=1e-6
        )
        np.testing.assert_allclose(np.asarray(diffusion.predict_x0(s, xt, noise, t)), x0, atol=1e-4)


def test_posterior_matches_gaussian_conditioning(schedules):
    """Posterior from Bayes: q(x_{t-1} | x0) N(sqrt(abar') x0, 1 - abar') times
    q(x_t | x_{t-1}) N(sqrt(alpha) x_{t-1}, beta), as precisions and natural means."""
    rng = np.random.default_rng(1)
    x0 = rng.normal(size=(4, 5)).astype(np.float32)
    noise = rng.normal(size=(4, 5)).astype(np.float32)
    t = np.array([1, 20, 400, 998])
    for s in schedules.values():
        xt = diffusion.add_noise(s, x0, noise, jnp.asarray(t))
        x0_hat = diffusion.predict_x0(s, xt, noise, jnp.asarray(t))
        mean, var = diffusion.posterior_mean_variance(s, x0_hat, xt, jnp.asarray(t))
        ac = np.asarray(s.alphas_cumprod, np.float64)
        abar_prev = ac[t - 1][:, None]
        alpha = (ac[t] / ac[t - 1])[:, None]
        beta = 1 - alpha
        precision = 1 / (1 - abar_prev) + alpha / beta
        expected_var = 1 / precision
        expected_mean = expected_var * (
            np.sqrt(abar_prev) * x0 / (1 - abar_prev) + np.sqrt(alpha) * np.asarray(xt) / beta
        )
        assert mean.shape == var.shape == xt.shape
        # float32 1 - abar_t / abar_{t-1} keeps ~3 significant digits of beta ~ 1e-4 at t = 1.
        rtol = np.where(t[:, None] < 10, 2e-3, 1e-4)
        np.testing.assert_array_less(
            np.abs(np.asarray(var) - expected_var),
            np.broadcast_to(rtol * expected_var + 1e-12, xt.shape),
        )
        np.testing.assert_allclose(np.asarray(mean), expected_mean, atol=2e-4)


def test_posterior_at_t0_is_x0_exactly(schedules):
    rng = np.random.default_rng(2)
    x0 = rng.normal(size=(3, 4)).astype(np.float32)
    noise = rng.normal(size=(3, 4)).astype(np.float32)
    t = jnp.zeros((3,), jnp.int32)
    for s in schedules.values():
        xt = diffusion.add_noise(s, x0, noise, t)
        x0_hat = diffusion.predict_x0(s, xt, noise, t)
        np.testing.assert_allclose(np.asarray(x0_hat), x0, atol=1e-5)
        mean, var = diffusion.posterior_mean_variance(s, x0_hat, xt, t)
        np.testing.assert_array_equal(np.asarray(mean), np.asarray(x0_hat))
        np.testing.assert_array_equal(np.asarray(var), 0.0)


def test_bad_timesteps_and_shapes_raise(schedules):
    s = schedules["linear"]
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        diffusion.add_noise(s, jnp.zeros((4, 2)), jnp.zeros((4, 2)), jnp.zeros((3,), jnp.int32))
    with pytest.raises(ValueError, match="integers"):
        diffusion.add_noise(s, jnp.zeros((4, 2)), jnp.zeros((4, 2)), jnp.zeros((4,)))
    with pytest.raises(ValueError, match="shapes differ"):
        diffusion.predict_x0(s, jnp.zeros((4, 2)), jnp.zeros((4, 3)), 3)


# ---------------------------------------------------------------- single steps


def test_ddpm_step_noise_only_above_t0(schedules):
    s = schedules["scaled_linear"]
    rng = np.random.default_rng(3)
    xt, eps = (jnp.asarray(rng.normal(size=(2, 3)), jnp.float32) for _ in range(2))
    k1, k2 = jax.random.key(1), jax.random.key(2)
    at0 = [diffusion.ddpm_step(s, eps, 0, xt, k) for k in (k1, k2)]
    np.testing.assert_array_equal(np.asarray(at0[0]), np.asarray(at0[1]))
    np.testing.assert_allclose(
        np.asarray(at0[0]), np.asarray(diffusion.predict_x0(s, xt, eps, 0)), atol=1e-6
    )
    later = [diffusion.ddpm_step(s, eps, 50, xt, k) for k in (k1, k2)]
    assert np.abs(np.asarray(later[0]) - np.asarray(later[1])).max() > 1e-3
    # Per-sample timesteps: row b equals the scalar-timestep step at t[b] (same noise draw).
    per_sample = diffusion.ddpm_step(s, eps, jnp.array([0, 50]), xt, k1)
    np.testing.assert_allclose(np.asarray(per_sample[0]), np.asarray(at0[0][0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(per_sample[1]), np.asarray(later[0][1]), atol=1e-6)


def test_ddpm_step_clip_sample(schedules):
    s = schedules["scaled_linear"]
    xt = jnp.full((1, 2), 3.0)
    eps = jnp.zeros((1, 2))
    # With eps = 0 the x0 estimate is xt / sqrt(abar) > 1; clipping makes it exactly 1,
    # so at t = 0 the step returns 1.
    out = diffusion.ddpm_step(s, eps, 0, xt, jax.random.key(0), clip_sample=1.0)
    np.testing.assert_allclose(np.asarray(out), 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="clip_sample"):
        diffusion.ddpm_step(s, eps, 0, xt, jax.random.key(0), clip_sample=0.0)


def test_ddim_timesteps_leading_spacing():
    np.testing.assert_array_equal(
        np.asarray(diffusion.ddim_timesteps(1000, 20)), np.arange(950, -1, -50)
    )
    np.testing.assert_array_equal(np.asarray(diffusion.ddim_timesteps(10, 3)), [6, 3, 0])
    assert diffusion.ddim_timesteps(1000, 1000).dtype == jnp.int32
    for bad in (0, 1001):
        with pytest.raises(ValueError, match="num_inference_steps"):
            diffusion.ddim_timesteps(1000, bad)


def test_ddim_eta0_deterministic_and_eta_positive_random(schedules):
    s = schedules["squaredcos_cap_v2"]
    rng = np.random.default_rng(4)
    xt, eps = (jnp.asarray(rng.normal(size=(2, 3)), jnp.float32) for _ in range(2))
    k1, k2 = jax.random.key(1), jax.random.key(2)
    det = [diffusion.ddim_step(s, eps, 600, 400, xt, k) for k in (k1, k2)]
    np.testing.assert_array_equal(np.asarray(det[0]), np.asarray(det[1]))
    noisy = [diffusion.ddim_step(s, eps, 600, 400, xt, k, eta=0.5) for k in (k1, k2)]
    assert np.abs(np.asarray(noisy[0]) - np.asarray(noisy[1])).max() > 1e-3
    # Final step (t_prev < 0) returns the x0 estimate.
    np.testing.assert_allclose(
        np.asarray(diffusion.ddim_step(s, eps, 0, -1, xt, k1)),
        np.asarray(diffusion.predict_x0(s, xt, eps, 0)),
        atol=1e-6,
    )


def test_ddim_eta1_on_consecutive_steps_equals_ddpm(schedules):
    """Song et al.: eta = 1 with t_prev = t - 1 is the DDPM ancestral step."""
    rng = np.random.default_rng(5)
    xt, eps = (jnp.asarray(rng.normal(size=(3, 4)), jnp.float32) for _ in range(2))
    key = jax.random.key(7)
    for s in schedules.values():
        for t in (1, 300, 900):
            ddim = diffusion.ddim_step(s, eps, t, t - 1, xt, key, eta=1.0)
            ddpm = diffusion.ddpm_step(s, eps, t, xt, key)
            np.testing.assert_allclose(np.asarray(ddim), np.asarray(ddpm), atol=1e-4)


# ---------------------------------------------------------------- scan samplers


def _oracle_eps_fn(schedules, x0_star):
    """eps that any x_t would have if it had been noised from the known x0_star."""

    def eps_fn(x, t):
        eps = []
        for s, xi, target in zip(schedules, x, x0_star, strict=True):
            abar = s.alphas_cumprod[t].reshape((-1,) + (1,) * (xi.ndim - 1))
            eps.append((xi - jnp.sqrt(abar) * target) / jnp.sqrt(1 - abar))
        return tuple(eps), {"t": t, "x_in": x[0]}

    return eps_fn


def _run_oracle(schedules, shapes, sampler, num_steps, seed=0, eta=0.0, key_seed=0):
    """Samples with the oracle eps under jit; returns (x0_star, x0, aux)."""
    rng = np.random.default_rng(seed)
    x0_star = tuple(jnp.asarray(rng.uniform(-1, 1, size=sh), jnp.float32) for sh in shapes)
    x_T = tuple(jnp.asarray(rng.normal(size=sh), jnp.float32) for sh in shapes)
    run = jax.jit(
        functools.partial(
            diffusion.sample,
            _oracle_eps_fn(schedules, x0_star),
            schedules,
            sampler=sampler,
            num_steps=num_steps,
            eta=eta,
        )
    )
    x0, aux = run(x_T, jax.random.key(key_seed))
    return x0_star, x0, aux


@pytest.mark.parametrize(
    "sampler,num_steps", [("ddpm", 0), ("ddim", 5), ("ddim", 20), ("ddim", 1000)]
)
def test_samplers_recover_oracle_x0_with_two_schedules(schedules, sampler, num_steps):
    pair = (schedules["scaled_linear"], schedules["squaredcos_cap_v2"])
    x0_star, x0, aux = _run_oracle(pair, [(2, 4, 3), (2, 2, 4)], sampler, num_steps)
    assert isinstance(x0, tuple) and len(x0) == 2
    for got, want in zip(x0, x0_star, strict=True):
        assert got.shape == want.shape
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-3)
    # aux comes from the last eps_fn call, made at t = 0 on the last intermediate sample.
    np.testing.assert_array_equal(np.asarray(aux["t"]), [0, 0])
    assert aux["t"].dtype == jnp.int32 and aux["x_in"].shape == (2, 4, 3)
    assert np.abs(np.asarray(aux["x_in"]) - np.asarray(x0_star[0])).max() < 0.2


def test_ddim_sampler_with_eta_is_random_but_still_recovers_oracle(schedules):
    pair = (schedules["scaled_linear"],)
    x0_star, x0_a, aux_a = _run_oracle(pair, [(3, 5)], "ddim", 10, eta=1.0, key_seed=1)
    _, x0_b, aux_b = _run_oracle(pair, [(3, 5)], "ddim", 10, eta=1.0, key_seed=2)
    for x0 in (x0_a, x0_b):
        np.testing.assert_allclose(np.asarray(x0[0]), np.asarray(x0_star[0]), atol=1e-3)
    # The intermediate samples depend on the key: the last denoiser inputs differ.
    assert np.abs(np.asarray(aux_a["x_in"]) - np.asarray(aux_b["x_in"])).max() > 1e-4
    # With eta = 0 the key is irrelevant: the whole trajectory is identical.
    _, _, det_a = _run_oracle(pair, [(3, 5)], "ddim", 10, eta=0.0, key_seed=1)
    _, _, det_b = _run_oracle(pair, [(3, 5)], "ddim", 10, eta=0.0, key_seed=2)
    np.testing.assert_array_equal(np.asarray(det_a["x_in"]), np.asarray(det_b["x_in"]))


def test_sample_jits_with_eps_fn_closing_over_traced_params():
    """The policy's use: eps_fn closes over parameters that are tracers inside jit/grad."""
    s = diffusion.make_schedule("scaled_linear", 50)
    x_T = (jnp.linspace(-1.0, 1.0, 6).reshape(2, 3),)

    def run(w, key):
        eps_fn = lambda x, t: ((x[0] * w,), {"pf": x[0].sum(-1) * w})
        return diffusion.sample(eps_fn, (s,), x_T, key, sampler="ddim", num_steps=5)

    key = jax.random.key(0)
    (eager_x0,), eager_aux = run(jnp.float32(0.5), key)
    (jit_x0,), jit_aux = jax.jit(run)(jnp.float32(0.5), key)
    np.testing.assert_allclose(np.asarray(jit_x0), np.asarray(eager_x0), atol=1e-5)
    np.testing.assert_allclose(np.asarray(jit_aux["pf"]), np.asarray(eager_aux["pf"]), atol=1e-5)
    grad = jax.jit(jax.grad(lambda w: run(w, key)[0][0].sum()))(jnp.float32(0.5))
    assert np.isfinite(float(grad)) and float(grad) != 0.0


def test_unrolled_sampler_equals_the_loop(schedules):
    # unroll changes the program's shape (no while loop at 0), never the samples.
    pair = (schedules["scaled_linear"], schedules["squaredcos_cap_v2"])
    x_T = tuple(jax.random.normal(jax.random.key(i), s) for i, s in enumerate([(2, 3), (2, 4)]))
    eps_fn = lambda x, t: (tuple(0.3 * xi + 1e-3 * t[:, None] for xi in x), {"t": t})
    run = lambda u: jax.jit(
        functools.partial(
            diffusion.sample, eps_fn, pair, sampler="ddim", num_steps=7, eta=0.5, unroll=u
        )
    )(x_T, jax.random.key(3))
    (ref, ref_aux), *others = [run(u) for u in (1, 0, 3, 100)]
    for x0, aux in others:
        for a, b in zip(x0, ref, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(aux["t"]), np.asarray(ref_aux["t"]))
    loop = jax.make_jaxpr(
        lambda x: diffusion.sample(eps_fn, pair, x, jax.random.key(0), num_steps=7, unroll=0)
    )(x_T)
    assert "scan" not in {e.primitive.name for e in loop.jaxpr.eqns} or all(
        e.params.get("unroll") in (7, True) for e in loop.jaxpr.eqns if e.primitive.name == "scan"
    )
    with pytest.raises(ValueError, match="unroll"):
        diffusion.sample(eps_fn, pair, x_T, jax.random.key(0), unroll=-1)


def test_sample_errors(schedules):
    s = schedules["linear"]
    eps_fn = lambda x, t: (x, None)
    x_T = (jnp.zeros((2, 3)),)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="ddim"):
        diffusion.sample(eps_fn, (s,), x_T, key, sampler="euler")
    with pytest.raises(ValueError, match="2 schedules for 1 arrays"):
        diffusion.sample(eps_fn, (s, s), x_T, key)
    with pytest.raises(ValueError, match="num_train_steps"):
        diffusion.sample(eps_fn, (s, diffusion.make_schedule("linear", 10)), x_T * 2, key)
    with pytest.raises(ValueError, match="batch"):
        diffusion.sample(eps_fn, (s, s), (jnp.zeros((2, 3)), jnp.zeros((3, 3))), key)
    with pytest.raises(ValueError, match="num_inference_steps"):
        diffusion.sample(eps_fn, (s,), x_T, key, num_steps=0)
