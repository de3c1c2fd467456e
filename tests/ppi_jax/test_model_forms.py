"""The authors' forms of the denoiser and the loss, against explicit references.

(``experiments.parity`` compares them with the authors' code itself when torch and
their checkout are present: tests/experiments/test_parity.py.)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_model import _denoise, _noisy_inputs, tiny_config

from ppi_jax import layers, presets
from ppi_jax import policy as policy_lib
from ppi_jax.model import ArmPoseHeads, PPIDenoiser


def _outputs_and_targets(k=4, h=50, b=2, nq=3):
    """Denoiser outputs and targets whose only nonzero residual is the keypose position
    (1 everywhere); openness predictions equal their regression targets 2*open-1."""
    rng = np.random.default_rng(0)
    open_kp = rng.integers(0, 2, (b, 2, k)).astype(np.float32)
    open_ct = rng.integers(0, 2, (b, 2, h)).astype(np.float32)
    targets = dict(
        keypose_eps_pos=rng.normal(size=(b, 2, k, 3)),
        keypose_eps_rot=rng.normal(size=(b, 2, k, 4)),
        keypose_open=open_kp,
        action_eps_pos=rng.normal(size=(b, 2, h, 3)),
        action_eps_rot=rng.normal(size=(b, 2, h, 4)),
        action_open=open_ct,
        pointflow=rng.normal(size=(b, k, nq, 3)),
    )
    out = {key: np.array(v) for key, v in targets.items()}
    out["keypose_eps_pos"] = out["keypose_eps_pos"] + 1.0
    out["keypose_open"] = 2.0 * open_kp - 1.0
    out["action_open"] = 2.0 * open_ct - 1.0
    return out, targets


def test_joint_loss_takes_one_mean_over_keypose_and_continuous_tokens():
    cfg = presets.model_config("paper")  # open_head="regress", loss_reduction="joint"
    out, targets = _outputs_and_targets()
    loss, metrics = policy_lib.loss_terms(cfg, out, targets)
    # Per arm: the 4 keypose tokens of 54 have residual 1 -> mean 4/54; two arms; w_pos 30.
    np.testing.assert_allclose(float(loss), 30.0 * 2 * 4 / 54, rtol=1e-6)
    assert float(metrics["keypose_pos"]) == pytest.approx(2.0)  # unweighted per-group terms
    assert float(metrics["action_open"]) == 0.0
    cfg.loss_reduction = "separate"  # a mean per group: the keypose term weighs 54/4 more
    loss, _ = policy_lib.loss_terms(cfg, out, targets)
    np.testing.assert_allclose(float(loss), 30.0 * 2 * 1.0, rtol=1e-6)


def test_open_heads_regress_and_sigmoid():
    cfg = presets.model_config("paper")
    raw = jnp.array([-3.0, -1.0, 0.0, 1.0, 3.0])
    np.testing.assert_allclose(policy_lib.open_value(cfg, raw), [0, 0, 0.5, 1, 1])
    cfg.open_head = "sigmoid"
    np.testing.assert_allclose(policy_lib.open_value(cfg, raw), jax.nn.sigmoid(raw))
    out, targets = _outputs_and_targets()
    # The regressed openness equals 2*open-1, which as a logit is not the open value.
    _, metrics = policy_lib.loss_terms(cfg, out, targets)
    assert float(metrics["keypose_open"]) > 0.1


def _encode(cfg, batch, params=None):
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    params = params if params is not None else jax.jit(pol.init)(jax.random.PRNGKey(0), batch)
    o = policy_lib._normalise_obs(cfg, pol.normalizer, batch)
    ctx = jax.jit(lambda p: pol.module.apply(p, **o, method=PPIDenoiser.encode))(params)
    return params, ctx


@pytest.mark.slow  # CI time: an equivalence of two forms, 30-55 s
def test_box_frame_with_equal_half_extents_is_the_metres_frame_scaled():
    # PointNet++ in box units u = x_n * scale / h: for equal half-extents h a uniform scaling,
    # under which FPS picks the same points and radius r in u is radius r*h in metres.
    half = 0.4
    box = tiny_config("ppi")
    box.sa_frame, box.sa_box_half = "box", (half, half, half)
    metres = tiny_config("ppi")
    metres.sa_frame = "metres"
    metres.sa_levels = [dict(lvl, radius=lvl["radius"] * half) for lvl in box.sa_levels]
    batch = policy_lib.example_batch(box, 2, jax.random.PRNGKey(1))
    params, a = _encode(box, batch)
    _, b = _encode(metres, batch, params)
    np.testing.assert_allclose(a["scene_pos"], b["scene_pos"], atol=1e-6)
    np.testing.assert_allclose(a["scene_tokens"], b["scene_tokens"], atol=1e-5)
    # A flat box (half-extent 0.1 in z) groups other neighbours: different tokens.
    box.sa_box_half = (half, half, 0.1)
    _, c = _encode(box, batch, params)
    assert float(jnp.max(jnp.abs(c["scene_tokens"] - a["scene_tokens"]))) > 1e-3


@pytest.mark.slow  # CI time: an equivalence of two forms, 30-55 s
def test_arm_pose_heads_equal_four_explicit_stacks():
    # Stack 2*head+arm runs over the whole sequence and reads its own arm's tokens, then a
    # projection and an MLP; openness features are the projected position features.
    b, t, length, d = 2, 3, 9, 24
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    seq = jax.random.normal(keys[0], (b, length, d))
    pos = jax.random.normal(keys[1], (b, length, 3))
    cond = jax.random.normal(keys[2], (b, d))
    heads = ArmPoseHeads(2, d, 4, 16, activation="relu")
    shapes = jax.eval_shape(lambda: heads.init(keys[3], seq, pos, cond, t))["params"]
    leaves, tree = jax.tree.flatten(shapes)
    noise = jax.random.split(jax.random.PRNGKey(4), len(leaves))
    params = jax.tree.unflatten(
        tree, [0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, noise, strict=True)]
    )
    stack = layers.AttentionStack(2, d, 4, 16)

    @jax.jit
    def run(p):
        eps_pos, eps_rot, feats = heads.apply({"params": p}, seq, pos, cond, t)
        expected = {"pos": [], "rot": [], "feats": []}
        for n in range(4):
            arm = n % 2
            attn = layers.full_stack_params(jax.tree.map(lambda a, n=n: a[n], p["attn"]))
            tokens = stack.apply({"params": attn}, seq, pos, cond)[:, arm * t : (arm + 1) * t]
            proj = tokens @ p["proj_kernel"][n] + p["proj_bias"][n]
            hidden = jax.nn.relu(proj @ p["hidden_kernel"][n] + p["hidden_bias"][n])
            kind = "pos" if n < 2 else "rot"
            expected[kind].append(hidden @ p[f"{kind}_kernel"][arm] + p[f"{kind}_bias"][arm])
            if n < 2:
                expected["feats"].append(proj)
        stacked = {k: jnp.stack(v, axis=1) for k, v in expected.items()}
        return (eps_pos, eps_rot, feats), stacked

    (eps_pos, eps_rot, feats), expected = run(params)
    assert eps_pos.shape == (b, 2, t, 3) and eps_rot.shape == (b, 2, t, 4)
    for got, want in ((eps_pos, "pos"), (eps_rot, "rot"), (feats, "feats")):
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected[want]), atol=1e-4)
    assert float(jnp.max(jnp.abs(eps_pos[:, 0] - eps_pos[:, 1]))) > 1e-2  # arms differ


def test_faithful_and_compact_forms_differ_only_by_their_config_keys():
    # Every key of COMPACT_FORM is a model config key with a validated choice; the two
    # forms build different parameter trees of the same model code.
    cfg = tiny_config("ppi")
    for key, value in presets.COMPACT_FORM.items():
        assert key in cfg, key
        bad = tiny_config("ppi")
        if isinstance(value, str):
            bad[key] = "nonsense"
            with pytest.raises(ValueError, match=key):
                presets.validate(bad)
    compact = tiny_config("ppi")
    compact.update(presets.COMPACT_FORM)
    for name in ("cpu", "tiny"):  # the cpu preset and its shrunk copy are the compact form
        assert presets.model_config(name).to_dict() == dict(
            presets.model_config(name).to_dict(), **presets.COMPACT_FORM
        )
    simple = presets.model_config("simple")  # half the layers: one pointflow-head layer
    assert all(
        simple[k] == v for k, v in presets.AUTHORS_FORM.items() if k != "pointflow_head_layers"
    )
    batch = policy_lib.example_batch(cfg, 1, with_targets=False)
    trees = []
    for c in (cfg, compact):
        pol = policy_lib.make_policy(c, policy_lib.default_normalizer(c))
        trees.append(set(jax.eval_shape(pol.init, jax.random.PRNGKey(0), batch)["params"]))
    assert {"pointflow_cross_0", "pointflow_head_stack", "proprio_cond_mlp", "open_keypose",
            "lang_cross_1"} <= trees[0] - trees[1]  # fmt: skip
    assert {"arm_embedding", "lang_cross"} <= trees[1] - trees[0]


def test_rotary_scale_keeps_the_parameters_and_changes_the_denoiser():
    # A checkpoint of either setting loads into the other (same tree); the faster rotation
    # changes what the attention layers compute. Its effect on each layer is asserted in
    # tests/ppi_jax/test_layers.py.
    cfg = tiny_config("ppi")
    fast = tiny_config("ppi")
    fast.rotary_scale = 4.0
    presets.validate(fast)
    batch = policy_lib.example_batch(cfg, 2, jax.random.PRNGKey(3))
    nrm = policy_lib.default_normalizer(cfg)
    plain_policy = policy_lib.make_policy(cfg, nrm)
    fast_policy = policy_lib.make_policy(fast, nrm)
    # jitted: one compile each, faster than the eager dispatch of every operation
    params = jax.jit(plain_policy.init)(jax.random.PRNGKey(0), batch)
    assert jax.tree.structure(params) == jax.tree.structure(
        jax.eval_shape(fast_policy.init, jax.random.PRNGKey(0), batch)
    )
    # One denoiser call each (a forward pass compiles in about half the time of the loss).
    kp, ct = _noisy_inputs(cfg, jax.random.PRNGKey(5))
    t = jnp.array([3, 40])
    a, b = (jax.jit(lambda p, pol=pol: _denoise(pol, p, batch, kp, ct, t))(params)
            for pol in (plain_policy, fast_policy))  # fmt: skip
    for name in ("pointflow", "keypose_eps_pos", "action_eps_pos"):
        assert float(jnp.max(jnp.abs(a[name] - b[name]))) > 1e-4, name
    fast.rotary_scale = 0.0
    with pytest.raises(ValueError, match="rotary_scale"):
        presets.validate(fast)
