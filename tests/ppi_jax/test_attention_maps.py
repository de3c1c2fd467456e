"""Attention maps: the sown attention weights, their scene slices, the figure and the CLI.

Layer tests run one ``RelativeAttention`` op by op. Model tests use a micro
config (width 12, two stage layers, no head layers) with random parameters
drawn over ``jax.eval_shape`` of ``init`` (nothing compiles the init), and
share two compiled functions: ``maps_from_context`` and the normal denoise.
The CLI runs on the pure-JAX toy env of tests/envs_mjx/test_rollout.py with
the micro config in place of the ``cpu`` training model.
"""

from __future__ import annotations

import functools
import math
import os
import sys

import jax
import jax.numpy as jnp
import matplotlib.image
import numpy as np
import pytest

from ppi_jax import attention_maps as maps
from ppi_jax import diffusion, layers, presets
from ppi_jax import policy as policy_lib
from ppi_jax.model import PPIDenoiser

sys.path.insert(0, os.path.dirname(__file__))
from test_layers import _np_adaln, _np_dense, _np_layernorm, _np_rotary  # noqa: E402

B, LQ, LK, D, H = 2, 5, 7, 12, 2
STEP = 7


def micro_config(variant="ppi"):
    """The tiny preset narrowed further, with two stage layers and no head layers."""
    c = presets.model_config("tiny", variant)
    c.update(width=12, ffn_hidden=12, state_hidden=8, num_points=24, num_query=4,
             num_keyposes=2, horizon=3, lang_dim=4, num_stage_layers=2,
             num_head_layers=0)  # fmt: skip
    c.sa_levels = [dict(num_centroids=6, radius=0.4, nsample=4, mlp=(12,))]
    c.diffusion.num_train_steps = 20
    c.diffusion.num_inference_steps = 2
    presets.validate(c)
    return c


def _np_batch(cfg, b, seed):
    """Observation and pose targets of ``policy.expected_shapes`` from numpy (no eager JAX)."""
    rng = np.random.default_rng(seed)
    batch = {}
    for name, shape in policy_lib.expected_shapes(cfg, b, with_targets=True).items():
        x = rng.uniform(-0.5, 0.5, shape)
        if name in ("proprio", "actions", "keyposes"):
            q = rng.normal(size=shape[:-1] + (4,))
            x = np.concatenate([x[..., :3], q / np.linalg.norm(q, axis=-1, keepdims=True),
                                x[..., 7:] > 0], axis=-1)  # fmt: skip
        batch[name] = jnp.asarray(x + 0.5 if name == "features" else x, jnp.float32)
    return batch


def _random_like(tree, seed, scale=0.3):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda a: jnp.asarray(scale * rng.normal(size=a.shape), a.dtype), tree)


# ------------------------------------------------------------------ one layer


@pytest.fixture(scope="module")
def layer():
    """A cross RelativeAttention with random params (AdaLN too), rotary and a key mask."""
    module = layers.RelativeAttention(D, H)
    rng = np.random.default_rng(0)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    inputs = dict(
        query=f(B, LQ, D),
        context=f(B, LK, D),
        query_pos=rng.uniform(-1, 1, (B, LQ, 3)).astype(np.float32),
        context_pos=rng.uniform(-1, 1, (B, LK, 3)).astype(np.float32),
        cond=f(B, 7),
        context_mask=np.arange(LK)[None].repeat(B, 0) < np.array([[LK], [LK - 2]]),
    )
    abstract = jax.eval_shape(lambda: module.init(jax.random.key(0), **inputs))
    return module, _random_like(abstract, 1, scale=0.5), inputs


def _sown(module, variables, inputs):
    out, state = module.apply(variables, **inputs, mutable=["intermediates"])
    (w,) = state["intermediates"]["attention_weights"]
    return out, np.asarray(w)


def test_layer_sows_the_softmax_of_its_own_q_and_k(layer):
    module, variables, x = layer
    out, w = _sown(module, variables, x)
    assert w.shape == (B, H, LQ, LK) and w.dtype == np.float32
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
    # softmax(q k^T / sqrt(Dh)) from the layer's own projections and rotary, in float64.
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), variables["params"])
    h = _np_adaln(x["query"], x["cond"], p["adaln"])
    q = _np_rotary(_np_dense(h, p["q_proj"]), x["query_pos"])
    k = _np_rotary(_np_dense(x["context"], p["k_proj"]), x["context_pos"])
    v = _np_dense(x["context"], p["v_proj"])
    split = lambda t: t.reshape(B, t.shape[1], H, -1).transpose(0, 2, 1, 3)
    logits = split(q) @ split(k).transpose(0, 1, 3, 2) / math.sqrt(D // H)
    logits = np.where(x["context_mask"][:, None, None, :], logits, -np.inf)
    ref = np.exp(logits - logits.max(-1, keepdims=True))
    ref /= ref.sum(-1, keepdims=True)
    np.testing.assert_allclose(w, ref, atol=2e-5)
    assert np.all(w[1, :, :, LK - 2 :] == 0)  # masked keys get no weight
    # The sown weights are the ones the output was computed with.
    attended = (w.astype(np.float64) @ split(v)).transpose(0, 2, 1, 3).reshape(B, LQ, D)
    rebuilt = _np_layernorm(x["query"] + _np_dense(attended, p["out_proj"]), p["norm"])
    np.testing.assert_allclose(out, rebuilt, atol=5e-5)
    np.testing.assert_array_equal(w, module.apply(variables, **x, method="attention_weights"))


def test_layer_output_is_unchanged_and_init_has_no_intermediates(layer):
    module, variables, x = layer
    plain = module.apply(variables, **x)
    captured, _ = _sown(module, variables, x)
    np.testing.assert_array_equal(plain, captured)  # op by op: bit for bit
    assert set(jax.eval_shape(lambda: module.init(jax.random.key(0), **x))) == {"params"}


def test_layer_perturbing_one_key_token_changes_only_its_weight(layer):
    module, variables, x = layer
    _, w0 = _sown(module, variables, x)
    j = 3
    moved = dict(x, context=x["context"].copy())
    moved["context"][:, j] += 2.0
    _, w1 = _sown(module, variables, moved)
    assert np.abs(w1[..., j] - w0[..., j]).max() > 1e-2
    others = [i for i in range(LK) if i != j]
    ratio = lambda w: w[..., others] / w[..., others].sum(-1, keepdims=True)
    np.testing.assert_allclose(ratio(w1), ratio(w0), rtol=1e-4, atol=1e-7)


# ------------------------------------------------------------------ the model


@pytest.fixture(scope="module")
def model():
    cfg = micro_config()
    nrm = policy_lib.default_normalizer(cfg)
    pol = policy_lib.make_policy(cfg, nrm)
    batch = _np_batch(cfg, 2, 1)
    obs = {k: batch[k] for k in policy_lib.OBS_KEYS}
    params = _random_like(jax.eval_shape(pol.init, jax.random.PRNGKey(0), obs), 2)
    encode = lambda p, o: pol.module.apply(
        p, **policy_lib._normalise_obs(cfg, nrm, o), method=PPIDenoiser.encode
    )
    ctx = jax.jit(encode)(params, obs)
    clean = {"keyposes": batch["keyposes"], "actions": batch["actions"]}
    fn = jax.jit(functools.partial(maps.maps_from_context, pol, stage_weights=True))
    run = lambda c: fn(params, c, jax.random.PRNGKey(4), step=jnp.int32(STEP), clean=clean)
    return dict(cfg=cfg, pol=pol, params=params, obs=obs, ctx=ctx, clean=clean, run=run,
                result=run(ctx))  # fmt: skip


def test_capturing_denoise_gives_the_normal_outputs(model):
    cfg, nrm, module = model["cfg"], model["pol"].normalizer, model["pol"].module

    @jax.jit
    def denoise(params, ctx, key, clean):  # the normal path, same noisy inputs
        return module.apply(params, ctx, *maps.denoiser_inputs(cfg, nrm, 2, key, STEP, clean),
                            method="denoise")  # fmt: skip

    plain = denoise(model["params"], model["ctx"], jax.random.PRNGKey(4), model["clean"])
    captured = model["result"]["outputs"]
    assert set(plain) == set(captured)
    for name in plain:
        # Two separately compiled programs: equal up to float32 rounding, as XLA
        # fuses the program with the extra sown outputs differently (measured <= 6e-7).
        np.testing.assert_allclose(captured[name], plain[name], rtol=1e-5, atol=1e-5)


def test_stage_weights_are_softmax_rows_and_groups_slice_the_scene(model):
    cfg, result = model["cfg"], model["result"]
    m = model["ctx"]["scene_pos"].shape[1]
    nq, k, h = cfg.num_query, cfg.num_keyposes, cfg.horizon
    seq = {"pointflow": nq + m, "keypose": 2 * k + nq + m, "continuous": 2 * h + 2 * k + nq + m}
    assert set(result["stage_weights"]) == set(seq)
    for stage, length in seq.items():
        w = np.asarray(result["stage_weights"][stage])
        assert w.shape == (2, cfg.num_stage_layers, cfg.num_heads, length, length)
        assert np.all(w >= 0)
        np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
    assert set(result["weights"]) == set(maps.GROUPS)
    rows = {"pointflow": ("pointflow", 0, nq), "keypose_left": ("keypose", 0, k),
            "keypose_right": ("keypose", k, 2 * k), "continuous_left": ("continuous", 0, h),
            "continuous_right": ("continuous", h, 2 * h)}  # fmt: skip
    assert maps.token_groups(cfg) == rows
    for g, (stage, first, end) in rows.items():
        w = np.asarray(result["stage_weights"][stage])
        expect = w[:, :, :, first:end, -m:].mean(axis=(2, 3))  # heads, the group's tokens
        np.testing.assert_allclose(result["per_layer"][g], expect, atol=1e-6)
        np.testing.assert_allclose(result["weights"][g], expect.mean(1), atol=1e-6)
        share = np.asarray(result["scene_share"][g])
        np.testing.assert_allclose(share, expect.mean(1).sum(-1), atol=1e-6)
        assert np.all((share > 0) & (share < 1)), g  # the rest is on non-scene tokens
    nrm = model["pol"].normalizer
    scene = np.asarray(model["ctx"]["scene_pos"]) * float(nrm.pos_scale) + np.asarray(
        nrm.pos_center
    )
    np.testing.assert_allclose(result["scene_xyz"], scene, atol=1e-6)
    assert np.all(np.asarray(result["step"]) == STEP)


@pytest.mark.parametrize("what", ["feature", "position"])
def test_changing_one_scene_token_changes_its_attention(model, what):
    ctx, nq = model["ctx"], model["cfg"].num_query
    j = 2
    name = "scene_tokens" if what == "feature" else "scene_pos"
    changed = np.array(ctx[name])
    if what == "feature":
        changed[:, j] += 3.0 * np.random.default_rng(9).normal(size=changed[:, j].shape)
    else:  # the token's point moved 5 normalised units away
        changed[:, j] += np.array([5.0, -4.0, 3.0])
    after = model["run"](dict(ctx, **{name: jnp.asarray(changed)}))
    # First pointflow-stage layer, pointflow rows: their queries are untouched, one key moved.
    a = np.asarray(model["result"]["stage_weights"]["pointflow"])[:, 0, :, :nq, nq:]
    b = np.asarray(after["stage_weights"]["pointflow"])[:, 0, :, :nq, nq:]
    assert np.abs(b[..., j] - a[..., j]).max() > 1e-2
    others = [i for i in range(a.shape[-1]) if i != j]
    ratio = lambda w: w[..., others] / w[..., others].sum(-1, keepdims=True)
    np.testing.assert_allclose(ratio(b), ratio(a), rtol=1e-4, atol=1e-7)  # only renormalised
    change = np.abs(after["weights"]["pointflow"] - model["result"]["weights"]["pointflow"])
    assert change[:, j].min() > 0 and change[:, j].max() > 1e-3


def test_denoiser_inputs_noise_the_clean_poses_or_start_from_noise():
    cfg = micro_config()
    nrm = policy_lib.default_normalizer(cfg)
    key = jax.random.PRNGKey(0)
    targets = _np_batch(cfg, 3, 2)
    clean = {"keyposes": targets["keyposes"], "actions": targets["actions"]}
    noise = jax.eval_shape(lambda k: maps.denoiser_inputs(cfg, nrm, 3, k), key)
    assert noise[1].shape == (3, 2, cfg.num_keyposes, 7) and noise[2].shape == (
        3,
        2,
        cfg.horizon,
        7,
    )
    # Steps: the sampler's first without clean poses, 0 with them; the noisy keyposes at step 0.
    steps_and_keyposes = lambda k, c: (
        maps.denoiser_inputs(cfg, nrm, 3, k)[0],
        *maps.denoiser_inputs(cfg, nrm, 3, k, clean=c)[:2],
    )
    t_noise, t_clean, kp0 = jax.jit(steps_and_keyposes)(key, clean)
    assert np.all(np.asarray(t_noise) == cfg.diffusion.num_train_steps - 1)
    assert np.all(np.asarray(t_clean) == 0)
    d = cfg.diffusion
    abar = [float(np.asarray(diffusion.make_schedule(name, d.num_train_steps, d.beta_start,
                                                     d.beta_end).alphas_cumprod)[0])
            for name in (d.pos_schedule, d.rot_schedule)]  # fmt: skip
    center, scale = np.asarray(nrm.pos_center), float(nrm.pos_scale)
    pos = (np.asarray(targets["keyposes"][..., :3]) - center) / scale
    for x, x0, a in ((kp0[..., :3], pos, abar[0]), (kp0[..., 3:], targets["keyposes"][..., 3:7],
                                                     abar[1])):  # fmt: skip
        residual = np.asarray(x) - np.sqrt(a) * np.asarray(x0)  # sqrt(1 - abar_0) * noise
        assert 0 < np.abs(residual).max() < 6 * np.sqrt(1 - a)
    with pytest.raises(ValueError, match="step"):
        maps.denoiser_inputs(cfg, nrm, 1, key, step=cfg.diffusion.num_train_steps)
    with pytest.raises(ValueError, match="keyposes"):
        maps.denoiser_inputs(cfg, nrm, 1, key, clean={"actions": targets["actions"]})
    assert list(maps.token_groups(micro_config("continuous"))) == [
        "continuous_left",
        "continuous_right",
    ]
    kf = micro_config("keyframe")
    assert jax.eval_shape(lambda k: maps.denoiser_inputs(kf, nrm, 1, k), key)[2] is None


def test_plot_writes_a_readable_png(model, tmp_path):
    result = dict(model["result"], cloud_xyz=model["obs"]["points"])
    for view in ("3d", "top"):
        path = maps.plot_attention_maps(result, str(tmp_path / f"a_{view}.png"), view=view)
        image = matplotlib.image.imread(path)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
        assert image.shape[2] in (3, 4)
        assert image[..., :3].std() > 0.01  # not a blank canvas
    with pytest.raises(ValueError, match="view"):
        maps.plot_attention_maps(result, str(tmp_path / "x.png"), view="side")


# ------------------------------------------------------------------ the CLI


def test_cli_random_init_writes_the_figure(monkeypatch, tmp_path, capsys):
    """``--random_init`` end to end on the toy env: reset, adapter, init, sample, maps, PNG.

    The keyframe variant of the micro config stands in for the ``cpu`` training
    model (the cheapest variant to compile; the model tests above cover ``ppi``).
    """
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "envs_mjx"))
    from test_rollout import make_toy_env

    from experiments import attention_maps as cli
    from experiments import bridge

    cfg = micro_config("keyframe")
    real_config = cli.random_init_config

    def micro_run_config(task, preset, variant):
        config = real_config(task, preset, variant)
        config.model = micro_config(variant)
        return config

    monkeypatch.setattr(cli, "random_init_config", micro_run_config)
    toy = make_toy_env(num_points=cfg.num_points + 8)
    monkeypatch.setattr(bridge, "make_env", lambda task, variant="default", run_config=None: toy)
    out = tmp_path / "fig" / "attention.png"
    flags = ["--task", "push_box", "--preset", "cpu", "--variant", "keyframe", "--random_init",
             "--seed", "1", "--step", "3", "--view", "top", "--out", str(out)]  # fmt: skip
    lines = []
    path, result = cli.run(cli.build_parser().parse_args(flags), log=lines.append)
    assert path == str(out) and matplotlib.image.imread(path).shape[2] in (3, 4)
    assert [line.split(":")[0].strip() for line in lines] == ["keypose_left", "keypose_right",
                                                              f"wrote {out}"]  # fmt: skip
    assert int(result["step"][0]) == 3
    cloud, scene = np.asarray(result["cloud_xyz"][0]), np.asarray(result["scene_xyz"][0])
    assert cloud.shape == (cfg.num_points, 3)
    # Scene tokens sit on farthest-point-sampled cloud points.
    assert np.abs(scene[:, None] - cloud[None]).max(-1).min(-1).max() < 1e-5
    assert cli.main(["--random_init"]) == 2  # neither --out nor a workdir
    assert cli.main([]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_random_init_on_lift_ball(tmp_path):
    """The documented command on the real env and the real ``cpu`` model (minutes)."""
    from experiments import attention_maps as cli

    out = tmp_path / "attention.png"
    assert cli.main(["--preset", "cpu", "--random_init", "--out", str(out)]) == 0
    assert matplotlib.image.imread(str(out)).ndim == 3
