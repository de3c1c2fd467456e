"""The staged denoiser and the policy bundle: unidirectional attention, variants, sampling."""

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ppi_jax import normalize, presets
from ppi_jax import policy as policy_lib
from ppi_jax.model import PPIDenoiser


def tiny_config(variant="ppi"):
    """The tiny preset in the authors' form (radii in metres), with two PointNet++ levels
    and sizes of its own (48 points, 6 query points, 2 keyposes, a 5-step chunk, DDIM 5)."""
    c = presets.model_config("tiny", variant)
    c.update(presets.AUTHORS_FORM)
    c.sa_frame = "metres"
    c.update(num_points=48, num_query=6, num_keyposes=2, horizon=5, lang_dim=4)
    c.sa_levels = [
        dict(num_centroids=16, radius=0.3, nsample=8, mlp=(16, 16)),
        dict(num_centroids=8, radius=0.6, nsample=8, mlp=(24, 24)),
    ]
    c.diffusion.num_inference_steps = 5
    presets.validate(c)
    return c


@pytest.fixture(scope="module")
def full():
    cfg = tiny_config("ppi")
    nrm = policy_lib.default_normalizer(cfg)
    pol = policy_lib.make_policy(cfg, nrm)
    batch = policy_lib.example_batch(cfg, 2, jax.random.PRNGKey(1))
    params = jax.jit(pol.init)(jax.random.PRNGKey(0), batch)
    return cfg, pol, params, batch


def _denoise(pol, params, batch, kp, ct, t):
    o = policy_lib._normalise_obs(pol.config, pol.normalizer, batch)
    return pol.module.apply(params, **o, t=t, noisy_keyposes=kp, noisy_actions=ct)


@pytest.fixture(scope="module")
def denoise(full):
    """One jitted denoiser call of the fixture's policy, compiled once for the module's
    perturbation tests (a new jit per call, or eager apply, costs a compile each)."""
    pol = full[1]
    return jax.jit(lambda params, batch, kp, ct, t: _denoise(pol, params, batch, kp, ct, t))


def _noisy_inputs(cfg, key, b=2):
    k1, k2 = jax.random.split(key)
    kp = jax.random.normal(k1, (b, 2, cfg.num_keyposes, 7))
    ct = jax.random.normal(k2, (b, 2, cfg.horizon, 7))
    return kp, ct


def test_continuous_tokens_do_not_affect_keyposes_or_pointflow(full, denoise):
    cfg, pol, params, batch = full
    kp, ct = _noisy_inputs(cfg, jax.random.PRNGKey(2))
    t = jnp.array([3, 40])
    a = denoise(params, batch, kp, ct, t)
    b = denoise(params, batch, kp, ct + 5.0 * jax.random.normal(jax.random.PRNGKey(3), ct.shape), t)
    for name in ("keypose_eps_pos", "keypose_eps_rot", "keypose_open", "pointflow"):
        np.testing.assert_allclose(a[name], b[name], atol=1e-6, err_msg=name)
    # ... while the continuous outputs do change (the test can fail).
    assert float(jnp.max(jnp.abs(a["action_eps_pos"] - b["action_eps_pos"]))) > 1e-3


def test_keypose_tokens_do_not_affect_pointflow(full, denoise):
    cfg, pol, params, batch = full
    kp, ct = _noisy_inputs(cfg, jax.random.PRNGKey(4))
    t = jnp.array([7, 7])
    a = denoise(params, batch, kp, ct, t)
    b = denoise(params, batch, kp + 3.0, ct, t)
    np.testing.assert_allclose(a["pointflow"], b["pointflow"], atol=1e-6)
    assert float(jnp.max(jnp.abs(a["keypose_eps_pos"] - b["keypose_eps_pos"]))) > 1e-3
    # Keyposes feed the continuous stage.
    assert float(jnp.max(jnp.abs(a["action_eps_pos"] - b["action_eps_pos"]))) > 1e-4


def test_geometry_only_features_make_the_outputs_colour_blind(full, denoise):
    cfg, pol, params, batch = full
    kp, ct = _noisy_inputs(cfg, jax.random.PRNGKey(5))
    t = jnp.array([3, 40])
    recoloured = {**batch, "features": jax.random.uniform(jax.random.PRNGKey(6),
                                                         batch["features"].shape)}  # fmt: skip
    # With colours, other colours change every output (the test can fail) ...
    a, b = denoise(params, batch, kp, ct, t), denoise(params, recoloured, kp, ct, t)
    assert float(jnp.max(jnp.abs(a["action_eps_pos"] - b["action_eps_pos"]))) > 1e-3
    # ... with point_features="none" (same parameter tree) no output does.
    cfg_none = cfg.copy_and_resolve_references()
    cfg_none.point_features = "none"
    pol_none = policy_lib.make_policy(cfg_none, pol.normalizer)
    blind = jax.jit(lambda x: _denoise(pol_none, params, x, kp, ct, t))  # one compile, two calls
    a, b = blind(batch), blind(recoloured)
    for name in a:
        np.testing.assert_allclose(a[name], b[name], atol=1e-6, err_msg=name)


def test_relative_colours_make_the_outputs_blind_to_the_light_only(full, denoise):
    cfg, pol, params, batch = full
    kp, ct = _noisy_inputs(cfg, jax.random.PRNGKey(7))
    t = jnp.array([3, 40])
    colours = jax.random.uniform(jax.random.PRNGKey(8), batch["features"].shape)
    lit, dark = ({**batch, "features": colours * f} for f in (1.0, 0.45))
    # A darker light changes the outputs of the colour model (the test can fail) ...
    a, b = denoise(params, lit, kp, ct, t), denoise(params, dark, kp, ct, t)
    assert float(jnp.max(jnp.abs(a["action_eps_pos"] - b["action_eps_pos"]))) > 1e-3
    # ... not those of point_features="relative_colors" (same parameter tree) ...
    cfg_rel = cfg.copy_and_resolve_references()
    cfg_rel.point_features = "relative_colors"
    pol_rel = policy_lib.make_policy(cfg_rel, pol.normalizer)
    rel = jax.jit(lambda x: _denoise(pol_rel, params, x, kp, ct, t))
    a, b = rel(lit), rel(dark)
    for name in a:
        np.testing.assert_allclose(a[name], b[name], atol=1e-5, err_msg=name)
    # ... while another colour of some points still changes them.
    recoloured = {**lit, "features": lit["features"].at[:, :8].set(jnp.array([0.55, 0.2, 0.8]))}
    c = rel(recoloured)
    assert float(jnp.max(jnp.abs(a["action_eps_pos"] - c["action_eps_pos"]))) > 1e-3


def test_relative_brightness_divides_by_the_cloud_mean():
    colours = jnp.array([[[0.2, 0.4, 0.6], [0.0, 0.0, 0.6]], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    out = normalize.relative_brightness(colours)
    # Cloud 0: mean 0.3, so each colour is scaled by 0.5 / 0.3; cloud 1 (black) stays 0.
    np.testing.assert_allclose(out[0], colours[0] * (0.5 / 0.3), rtol=1e-6)
    np.testing.assert_array_equal(out[1], 0.0)
    np.testing.assert_allclose(normalize.relative_brightness(0.45 * colours[:1]), out[:1],
                               rtol=1e-6)  # fmt: skip


def _perturbed(params, seed=0):
    """Randomises every parameter so zero-initialised AdaLN layers are active (the noise
    drawn by NumPy on the host: JAX's random draws compile once per parameter shape)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(
        lambda x: np.asarray(x) + 0.05 * rng.standard_normal(x.shape, np.float32), params
    )


def test_continuous_loss_has_no_gradient_into_interface_stages(full):
    cfg, pol, params, batch = full
    params = _perturbed(params)
    kp, ct = _noisy_inputs(cfg, jax.random.PRNGKey(5))
    t = jnp.array([10, 20])

    @jax.jit
    def loss_gradients(p):
        """Gradients of sum(continuous eps^2) and of sum(keypose position eps^2): one
        forward pass pulled back twice (one compile instead of two)."""
        out, pullback = jax.vjp(lambda q: _denoise(pol, q, batch, kp, ct, t), p)
        zeros = jax.tree.map(jnp.zeros_like, out)
        continuous = dict(zeros, action_eps_pos=2.0 * out["action_eps_pos"],
                          action_eps_rot=2.0 * out["action_eps_rot"])  # fmt: skip
        keypose = dict(zeros, keypose_eps_pos=2.0 * out["keypose_eps_pos"])
        return pullback(continuous)[0]["params"], pullback(keypose)[0]["params"]

    g, gk = loss_gradients(params)
    norms = jax.jit(lambda tree: {name: optax.tree.norm(x) for name, x in tree.items()})
    g, gk = jax.device_get((norms(g), norms(gk)))  # per module, one compile for both
    for name in ("pointflow_stage", "keypose_stage", "pointflow_head", "pointflow_head_stack",
                 "pointflow_cross_0", "query_mlp", "open_keypose"):  # fmt: skip
        norm = g[name]
        assert float(norm) == 0.0, f"continuous loss leaks gradient into {name}: {norm}"
    # Shared parts do receive gradient from the continuous loss.
    for name in ("continuous_stage", "pose_heads", "traj_encoder", "cloud_cross_0",
                 "lang_cross_0", "proprio_cond_mlp"):  # fmt: skip
        assert float(g[name]) > 0.0, name
    # The keypose loss trains the keypose and pointflow stages (the check is not vacuous).
    assert float(gk["keypose_stage"]) > 0.0
    assert float(gk["pointflow_stage"]) > 0.0


# CI time: the full model runs by default; the other variants (one compile each, 35-40 s)
# are slow. The continuous-only variant's training (loss falling, its stages' terms only)
# is also asserted by test_train.py's runs of the tiny continuous model.
FAST_OVERFIT_VARIANTS = ("ppi",)


@pytest.mark.parametrize(
    "variant",
    [v if v in FAST_OVERFIT_VARIANTS else pytest.param(v, marks=pytest.mark.slow)
     for v in presets.VARIANTS],
)  # fmt: skip
def test_variant_initialises_and_overfits_one_batch(variant, full):
    cfg = tiny_config(variant)
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    batch = policy_lib.example_batch(cfg, 4, jax.random.PRNGKey(11))
    # The full model starts from the module's initialisation (the same init key; the
    # parameters do not depend on the batch size), the others from their own.
    params = full[2] if variant == "ppi" else jax.jit(pol.init)(jax.random.PRNGKey(0), batch)
    key = jax.random.PRNGKey(3)  # fixed noise and steps: a deterministic objective
    opt = optax.adam(3e-3)
    state = jax.jit(opt.init)(params)  # one compile, not one eager zeros per leaf

    @jax.jit
    def step(p, s):
        (lval, m), g = jax.value_and_grad(pol.loss, has_aux=True)(p, batch, key)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, lval, m

    first = None
    for _ in range(60):
        params, state, loss, metrics = step(params, state)
        first = float(loss) if first is None else first
        assert np.isfinite(float(loss))
    assert float(loss) < 0.5 * first, (variant, first, float(loss))
    stages = presets.VARIANTS[variant]
    assert ("pointflow" in metrics) == stages[0]
    assert ("keypose_pos" in metrics) == stages[1]
    assert ("action_pos" in metrics) == stages[2]


def _vmapped_ddim(pol):
    """``(params, obs (3, 1, ...), keys (3,)) -> samples``: DDIM 5 of each observation
    under jit(vmap)."""
    return jax.jit(
        jax.vmap(lambda p, o, k: pol.sample(p, o, k, sampler="ddim", steps=5), (None, 0, 0))
    )


@pytest.fixture(scope="module")
def ddim_full(full):
    """The full policy's vmapped DDIM sampler, compiled once for the sampling tests."""
    return _vmapped_ddim(full[1])


def _stacked_obs(cfg):
    """Three observations of batch 1, the points of two moved by +-1 cm."""
    obs = policy_lib.example_batch(cfg, 1, jax.random.PRNGKey(2), with_targets=False)
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, x, x]), obs)
    stacked["points"] = stacked["points"] + jnp.array([0.0, 0.01, -0.01])[:, None, None, None]
    return stacked


@pytest.mark.parametrize("variant", ["ppi", "keyframe"])
def test_jit_vmap_sample_returns_unit_quaternions(variant, full, ddim_full):
    cfg = tiny_config(variant)
    stacked = _stacked_obs(cfg)
    keys = jax.random.split(jax.random.PRNGKey(9), 3)
    if variant == "ppi":  # the module's policy and its compiled sampler
        out = ddim_full(full[2], stacked, keys)
    else:
        pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
        params = jax.jit(pol.init)(jax.random.PRNGKey(0), jax.tree.map(lambda x: x[0], stacked))
        out = _vmapped_ddim(pol)(params, stacked, keys)
    assert out["actions"].shape == (3, 1, 2, cfg.horizon, 8)
    q = out["actions"][..., 3:7]
    np.testing.assert_allclose(jnp.linalg.norm(q, axis=-1), 1.0, atol=1e-5)
    o = out["actions"][..., 7]
    assert float(o.min()) >= 0.0 and float(o.max()) <= 1.0
    assert np.all(np.isfinite(out["actions"]))
    if variant == "ppi":
        assert out["keyposes"].shape == (3, 1, 2, cfg.num_keyposes, 8)
        assert out["pointflow"].shape == (3, 1, cfg.num_keyposes, cfg.num_query, 3)
    else:
        # Keyframe-only: the chunk starts at the current pose and ends at the keypose.
        np.testing.assert_allclose(
            out["actions"][..., 0, :3], stacked["proprio"][..., :3], atol=1e-5
        )
        np.testing.assert_allclose(
            out["actions"][..., -1, :3], out["keyposes"][..., 0, :3], atol=1e-5
        )


def test_ddim_eta0_sample_is_deterministic_and_ddpm_runs(full, ddim_full):
    cfg, pol, params, batch = full
    stacked = _stacked_obs(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    a = ddim_full(params, stacked, keys)
    b = ddim_full(params, stacked, keys)
    np.testing.assert_array_equal(a["actions"], b["actions"])
    # Other keys give other samples of the same observations.
    d = ddim_full(params, stacked, jax.random.split(jax.random.PRNGKey(1), 3))
    assert float(jnp.max(jnp.abs(a["actions"] - d["actions"]))) > 1e-4
    obs = {k: batch[k] for k in policy_lib.OBS_KEYS}
    c = jax.jit(lambda p, o, k: pol.sample(p, o, k, sampler="ddpm"))(
        params, obs, jax.random.PRNGKey(0)
    )
    assert np.all(np.isfinite(c["actions"]))


def _dot_shapes(jaxpr, inside_loop=False, found=None):
    """(lhs shape, rhs shape, inside a scan/while body) of every dot_general of a jaxpr."""
    found = [] if found is None else found
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            found.append((eqn.invars[0].aval.shape, eqn.invars[1].aval.shape, inside_loop))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            loop = inside_loop or eqn.primitive.name in ("scan", "while")
            _dot_shapes(sub, loop, found)
    return found


def test_sampler_projects_the_cloud_once_not_once_per_step(full):
    # The full-cloud keys/values do not depend on the step or the noisy actions: encode
    # computes them, and no (B, N, D) x (D, D) projection of the N cloud points is left
    # inside the sampler's loop.
    cfg, pol, params, batch = full
    obs = {k: batch[k] for k in policy_lib.OBS_KEYS}
    jaxpr = jax.make_jaxpr(lambda p, o, k: pol.sample(p, o, k, sampler="ddim", steps=3))(
        params, obs, jax.random.PRNGKey(0)
    )
    cloud_proj = [
        (lhs, inside)
        for lhs, rhs, inside in _dot_shapes(jaxpr.jaxpr)
        if lhs[-2:] == (cfg.num_points, cfg.width) and rhs == (cfg.width, cfg.width)
    ]
    # cloud_mlp's second layer and the k and v projections of each cross layer (those of the
    # action tokens and, pointflow_cross="separate", the pointflow tokens'), all outside.
    stacks = 2 if cfg.pointflow_cross == "separate" else 1
    assert len(cloud_proj) == 1 + 2 * cfg.num_cross_layers * stacks
    assert not any(inside for _, inside in cloud_proj)
    assert any(inside for *_, inside in _dot_shapes(jaxpr.jaxpr))  # the loop has the denoiser


def test_wrong_shapes_fail_at_the_boundary_with_expected_and_actual(full):
    cfg, pol, params, batch = full
    bad = dict(batch)
    bad["points"] = bad["points"][:, :10]
    with pytest.raises(ValueError, match=r"points: expected \(2, 48, 3\), got \(2, 10, 3\)"):
        pol.loss(params, bad, jax.random.PRNGKey(0))
    bad = dict(batch)
    del bad["lang"]
    with pytest.raises(ValueError, match="lang: missing"):
        pol.sample(params, bad, jax.random.PRNGKey(0))


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="unknown variant"):
        presets.model_config("cpu", "nope")
    with pytest.raises(ValueError, match="unknown preset"):
        presets.model_config("huge")
    c = presets.model_config("cpu")
    c.num_heads = 5
    with pytest.raises(ValueError, match="divisible by num_heads"):
        presets.validate(c)
    for key, value, match in (("mlp_activation", "tanh", "mlp_activation"),
                              ("layer_scan_unroll", -1, "layer_scan_unroll"),
                              ("sa_gather_grad", "bf16", "sa_gather_grad"),
                              ("point_features", "rgb", "point_features")):  # fmt: skip
        c = presets.model_config("cpu")
        c[key] = value
        with pytest.raises(ValueError, match=match):
            presets.validate(c)
    c = presets.model_config("cpu")
    c.point_features, c.feature_dim = "relative_colors", 384  # brightness of RGB only
    with pytest.raises(ValueError, match="needs model.feature_dim=3"):
        presets.validate(c)
    c.feature_dim = 3
    presets.validate(c)
    c = presets.model_config("cpu")
    c.diffusion.sample_unroll = True  # a bool is not an unroll count
    with pytest.raises(ValueError, match="sample_unroll"):
        presets.validate(c)


def test_paper_preset_parameter_count_is_the_authors_live_count():
    """The authors' model: 805,728 encoder parameters and 23,513,502 denoiser parameters
    that can reach an output (their 26,177,790 less 2,331,360 in modules that never run
    and 332,928 in the language layers' query/key projections, inert with one token;
    ``python -m experiments.parity`` counts them in their code)."""
    cfg = presets.model_config("paper")
    cfg.num_points = 64
    cfg.sa_levels = [dict(lvl) for lvl in cfg.sa_levels]
    cfg.sa_levels[0]["num_centroids"] = 32
    cfg.sa_levels[1]["num_centroids"] = 16
    cfg.num_query = 8
    nrm = policy_lib.default_normalizer(cfg)
    pol = policy_lib.make_policy(cfg, nrm)
    batch = policy_lib.example_batch(cfg, 1, with_targets=False)
    shapes = jax.eval_shape(pol.init, jax.random.PRNGKey(0), batch)
    n = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    # Parameter count does not depend on the number of points or tokens.
    assert n == 805_728 + 23_513_502, n
    assert isinstance(pol.module, PPIDenoiser)


def _loss_and_grads(**overrides):
    """(loss, gradients) of the tiny ``ppi`` model with ``overrides`` set on its config."""
    cfg = tiny_config("ppi")
    cfg.update(overrides)
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    batch = policy_lib.example_batch(cfg, 2, jax.random.PRNGKey(1))
    params = jax.jit(pol.init)(jax.random.PRNGKey(0), batch)
    grad_fn = jax.jit(jax.value_and_grad(pol.loss, has_aux=True))
    (loss, _), grads = grad_fn(params, batch, jax.random.PRNGKey(3))
    return float(loss), grads


@pytest.mark.slow
def test_pallas_fps_gives_the_same_loss_and_gradients():
    # The model with its FPS as the Pallas kernel (interpreted on CPU; the default "auto"
    # picks it on a GPU) differentiates like the XLA loop: the sampled indices are data,
    # so the loss and every gradient are bit-identical. About a minute on 2 cores.
    results = {impl: _loss_and_grads(fps_implementation=impl) for impl in ("xla", "pallas")}
    assert results["xla"][0] == results["pallas"][0]
    for a, b in zip(
        jax.tree.leaves(results["xla"][1]), jax.tree.leaves(results["pallas"][1]), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_the_keyframe_chunk_reaches_the_keypose_at_planner_speed_and_then_grasps():
    current = jnp.array([[[0.0, 0.0, 0.0, 0, 0, 0, 1, 1.0], [0.0, 0.0, 0.0, 0, 0, 0, 1, 1.0]]])
    # Left keypose 10 cm away (4 steps at 3 cm), right one 1 mm away (1 step); both close.
    target = jnp.array([[[0.1, 0.0, 0.0, 0, 0, 0, 1, 0.0], [0.0, 0.001, 0.0, 0, 0, 0, 1, 0.0]]])
    chunk = np.asarray(policy_lib.interpolate_to_keypose(current, target, 16))
    assert chunk.shape == (1, 2, 16, 8)
    np.testing.assert_allclose(chunk[0, :, 0], current[0], atol=1e-6)  # index 0: now
    np.testing.assert_allclose(chunk[0, 0, :5, 0], [0.0, 0.025, 0.05, 0.075, 0.1], atol=1e-6)
    held = np.broadcast_to(target[0, :, None, :3], (2, 12, 3))
    np.testing.assert_allclose(chunk[0, :, 4:, :3], held, atol=1e-6)
    # The hand closes when it arrives (step 4 left, 1 right), inside an 8-step replan.
    np.testing.assert_array_equal(chunk[0, 0, :, 7], [1.0] * 4 + [0.0] * 12)
    np.testing.assert_array_equal(chunk[0, 1, :, 7], [1.0] + [0.0] * 15)
