"""Parity of ppi-jax with the authors' PyTorch PPI, layer by layer and end to end.

    python -m experiments.parity --authors PATH [--json docs/parity.json]

PATH is a checkout of the authors' repository (github.com/OpenRobotLab/PPI;
the folder holding ``ppi/``); torch must be installed (``pip install torch``;
not a dependency of ppi-jax). Their modules are imported from PATH, never
copied. Packages their modules import but the compared code never runs
(pytorch3d, numba, termcolor, diffusers, torchvision, when absent) are
replaced by empty stand-in modules in ``sys.modules``; their code is not
touched.

What is compared, on the same random inputs, with our parameters copied into
their ``DiffusionHeadPPI`` (``experiments.parity_weights``; every AdaLN
projection randomised, since at its zero initialisation the AdaLN forms agree
trivially), our model in the authors' form at the ``paper`` sizes with 8 heads
of 36 and XLA attention, float32, their modules in ``eval()`` mode:

- one self-attention layer, one cross-attention layer (rotary positions and
  AdaLN) and one feed-forward layer, alone;
- the language layer (one CLIP token);
- inside the whole denoiser for one timestep: the cloud cross-attention
  outputs of the action and of the pointflow tokens, each stage's output
  sequence, and the outputs (position and rotation noise, openness, pointflow);
- the loss of identical predictions and targets (their ``PPI.forward`` with
  its encoder, normaliser, schedulers and denoiser replaced by stand-ins that
  return the same tensors as ours get);
- the padded keyframes and the next-4 targets of synthetic episodes (their
  ``keypoint_discovery_bimanual``).

Each row gives the largest absolute difference, the largest absolute value of
their result, and the ratio; a row passes at a ratio <= 1e-4. The exit status
is 1 when a row fails.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import platform
import sys
import time
import types

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from experiments import parity_weights
from ppi_jax import layers, presets
from ppi_jax import policy as policy_lib
from ppi_jax.labels import keyframe_indices, next_keyframes
from ppi_jax.model import PPIDenoiser

TOLERANCE = 1e-4
STUBBED = (
    "pytorch3d",
    "pytorch3d.ops",
    "numba",
    "termcolor",
    "torchvision",
    "diffusers",
    "diffusers.schedulers",
    "diffusers.schedulers.scheduling_ddpm",
)


# ------------------------------------------------------------------ their code
def _stub(name: str) -> types.ModuleType:
    """An empty module whose attributes are callables that raise when called."""
    module = types.ModuleType(name)

    def missing(attr):
        def fail(*args, **kwargs):
            raise RuntimeError(f"{name}.{attr} is a parity-check stand-in and must not run")

        return fail

    module.__getattr__ = lambda attr: missing(attr)  # module-level __getattr__ (PEP 562)
    module.__path__ = []  # a package, so submodule imports resolve to the other stubs
    return module


def import_authors(path: str) -> dict:
    """Imports the compared modules of the authors' checkout at ``path``.

    Returns {"layers", "head", "policy", "keyframes"} modules. Raises
    FileNotFoundError / ImportError with what is missing.
    """
    if not os.path.isfile(os.path.join(path, "ppi", "model", "diffusion", "diffuser_actor_ppi.py")):
        raise FileNotFoundError(
            f"{path} is not a checkout of the authors' PPI (no ppi/model/diffusion/"
            "diffuser_actor_ppi.py); clone github.com/OpenRobotLab/PPI and pass its folder"
        )
    try:
        import torch  # noqa: F401
    except ImportError as e:
        raise ImportError("the parity check needs torch: pip install torch") from e
    for name in STUBBED:
        if name in sys.modules:
            continue
        try:
            importlib.import_module(name)
        except ImportError:
            sys.modules[name] = _stub(name)
    sys.path.insert(0, os.path.abspath(path))
    return dict(
        layers=importlib.import_module("ppi.model.diffusion.diffuser_actor_utils.layers"),
        pe=importlib.import_module("ppi.model.diffusion.diffuser_actor_utils.position_encodings"),
        head=importlib.import_module("ppi.model.diffusion.diffuser_actor_ppi"),
        policy=importlib.import_module("ppi.policy.ppi"),
        keyframes=importlib.import_module("ppi.common.get_data_keyframe_continuous"),
    )


# ------------------------------------------------------------------ the report
def compare(name: str, ours, theirs, note: str = "") -> dict:
    """One row: max |ours - theirs|, max |theirs| and their ratio."""
    ours = np.asarray(ours, np.float64)
    theirs = np.asarray(theirs, np.float64)
    if ours.shape != theirs.shape:
        raise ValueError(f"{name}: shapes differ, ours {ours.shape} vs theirs {theirs.shape}")
    diff = float(np.max(np.abs(ours - theirs))) if ours.size else 0.0
    scale = float(np.max(np.abs(theirs))) if theirs.size else 0.0
    rel = diff / scale if scale > 0 else diff
    return dict(
        name=name,
        shape=list(ours.shape),
        max_abs_diff=diff,
        max_abs_ref=scale,
        relative=rel,
        passed=bool(rel <= TOLERANCE),
        note=note,
    )


def _verdict(passed) -> str:
    return "info" if passed is None else ("yes" if passed else "**no**")


def format_table(rows: list[dict]) -> str:
    """Markdown table of ``compare`` rows."""
    lines = [
        "| compared | shape | max abs diff | max abs (theirs) | relative | pass |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        shape = "x".join(str(s) for s in r["shape"]) or "scalar"
        lines.append(
            f"| {r['name']} | {shape} | {r['max_abs_diff']:.2e} | {r['max_abs_ref']:.3g} | "
            f"{r['relative']:.2e} | {_verdict(r['passed'])} |"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------ helpers
def _t(x):
    import torch

    return torch.from_numpy(np.ascontiguousarray(np.asarray(x, np.float32)))


def _lbd(x):
    """(B, L, D) numpy -> their (L, B, D) torch layout."""
    return _t(np.swapaxes(np.asarray(x), 0, 1))


def _bld(x):
    """Their (L, B, D) torch -> (B, L, D) numpy."""
    return np.swapaxes(x.detach().numpy(), 0, 1)


def _randomised(params, key, scale=0.05):
    """Every parameter plus N(0, scale^2) noise (zero-initialised AdaLN included)."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(
        tree, [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    )


def random_params(shapes, key):
    """Random parameters of realistic scale for the shapes of a parameter tree.

    Kernels N(0, 1/fan_in) (AdaLN projections included, so every layer's
    conditioning is active), LayerNorm scales 1 + N(0, 0.1^2), biases and other
    vectors N(0, 0.1^2).
    """
    flat, tree = jax.tree_util.tree_flatten_with_path(shapes)
    keys = jax.random.split(key, len(flat))
    leaves = []
    for (path, s), k in zip(flat, keys, strict=True):
        name = str(getattr(path[-1], "key", path[-1]))
        x = jax.random.normal(k, s.shape, s.dtype)
        if name == "scale":
            x = 1.0 + 0.1 * x
        elif len(s.shape) >= 2 and s.shape[-2] > 1 and "bias" not in name and name[0] != "b":
            x = x / np.sqrt(s.shape[-2])
        else:
            x = 0.1 * x
        leaves.append(x)
    return jax.tree_util.tree_unflatten(tree, leaves)


def _load_into(module, state: dict) -> list[str]:
    """Copies ``state`` into a torch module; returns its parameter names left alone."""
    import torch

    own = module.state_dict()
    unknown = sorted(set(state) - set(own))
    if unknown:
        raise KeyError(f"names not in their module: {unknown[:5]}")
    for k, v in state.items():
        if tuple(own[k].shape) != v.shape:
            raise ValueError(f"{k}: their shape {tuple(own[k].shape)}, ours {v.shape}")
    with torch.no_grad():
        for k, v in state.items():
            own[k].copy_(torch.from_numpy(np.array(v, np.float32)))
    return sorted(set(own) - set(state))


def parity_config(num_points=6144, num_scene=1024, num_query=200):
    """The ``paper`` model in the authors' form with their 8 heads of 36."""
    cfg = presets.model_config("paper")
    cfg.num_heads = 8
    cfg.attention_implementation = "xla"
    cfg.num_points = num_points
    cfg.num_query = num_query
    cfg.sa_levels = [dict(lvl) for lvl in cfg.sa_levels]
    cfg.sa_levels[0]["num_centroids"] = min(cfg.sa_levels[0]["num_centroids"], num_points)
    cfg.sa_levels[1]["num_centroids"] = num_scene
    presets.validate(cfg)
    return cfg


# ------------------------------------------------------------------ single layers
def layer_rows(theirs: dict, key, batch=2, lq=60, lk=300, width=288, heads=8) -> list[dict]:
    """One self-attention, cross-attention, feed-forward and language layer, alone."""
    import torch

    tl, pe = theirs["layers"], theirs["pe"]
    rope = pe.RotaryPositionEncoding3D(width)
    k = iter(jax.random.split(key, 32))
    x = np.asarray(jax.random.normal(next(k), (batch, lq, width)))
    ctx = np.asarray(jax.random.normal(next(k), (batch, lk, width)))
    xpos = np.asarray(jax.random.uniform(next(k), (batch, lq, 3), minval=-1, maxval=1))
    cpos = np.asarray(jax.random.uniform(next(k), (batch, lk, 3), minval=-1, maxval=1))
    cond = np.asarray(jax.random.normal(next(k), (batch, width)))
    rows = []
    with torch.no_grad():
        # Self-attention: ours RelativeAttention(context=None); theirs the layer the
        # self-attention stacks call, RelativeCrossAttentionLayer(query, query).
        attn = layers.RelativeAttention(width, heads)
        p = _randomised(attn.init(next(k), x, None, xpos, None, cond), next(k), 0.1)
        ours = attn.apply(p, x, None, xpos, None, cond)
        layer = tl.RelativeCrossAttentionLayer(width, heads, use_adaln=True).eval()
        state = {}
        parity_weights._attention(state, "layer", p["params"])
        _load_into(layer, {kk.removeprefix("layer."): v for kk, v in state.items()})
        out = layer(_lbd(x), _lbd(x), _t(cond), rope(_t(xpos)), rope(_t(xpos)))
        rows.append(compare("self-attention layer (AdaLN, rotary)", ours, _bld(out)))
        # Cross-attention to a context.
        p = _randomised(attn.init(next(k), x, ctx, xpos, cpos, cond), next(k), 0.1)
        ours = attn.apply(p, x, ctx, xpos, cpos, cond)
        state = {}
        parity_weights._attention(state, "layer", p["params"])
        _load_into(layer, {kk.removeprefix("layer."): v for kk, v in state.items()})
        out = layer(_lbd(x), _lbd(ctx), _t(cond), rope(_t(xpos)), rope(_t(cpos)))
        rows.append(compare("cross-attention layer (AdaLN, rotary)", ours, _bld(out)))
        # Feed-forward.
        ffn = layers.FeedForward(width, width)
        p = _randomised(ffn.init(next(k), x, cond), next(k), 0.1)
        ours = ffn.apply(p, x, cond)
        theirs_ffn = tl.FeedforwardLayer(width, width, use_adaln=True).eval()
        state = {}
        parity_weights._ffn(state, "f", p["params"])
        _load_into(theirs_ffn, {kk.removeprefix("f."): v for kk, v in state.items()})
        out = theirs_ffn(_lbd(x), _t(cond))
        rows.append(compare("feed-forward layer (AdaLN)", ours, _bld(out)))
        # The language layer: one token, no positions, no AdaLN.
        lang = np.asarray(jax.random.normal(next(k), (batch, 1, width)))
        tok = layers.TokenAttention(width)
        both = lambda mod, q, token: mod(q, mod.project_context(token))
        p = _randomised(tok.init(next(k), x, lang, method=both), next(k), 0.1)
        ours = tok.apply(p, x, tok.apply(p, lang, method="project_context"))
        par = tl.ParallelAttention(
            num_layers=1,
            d_model=width,
            n_heads=heads,
            self_attention1=False,
            self_attention2=False,
            cross_attention1=True,
            cross_attention2=False,
            rotary_pe=False,
            apply_ffn=False,
        ).eval()
        # Their packed in_proj: keep its own (inert) q and k thirds, ours for v.
        lp, d = p["params"], width
        state = {}
        for leaf, ours_leaf in (("weight", "kernel"), ("bias", "bias")):
            packed = getattr(par.layers[0].cross_12, f"in_proj_{leaf}").detach().numpy().copy()
            v = np.asarray(lp["v_proj"][ours_leaf])
            packed[2 * d :] = v.T if leaf == "weight" else v
            state[f"layers.0.cross_12.in_proj_{leaf}"] = packed
        parity_weights._linear(state, "layers.0.cross_12.out_proj", lp["out_proj"])
        parity_weights._norm(state, "layers.0.norm_12", lp["norm"])
        _load_into(par, state)
        sem = pe.SinusoidalPosEmb(width)(torch.arange(lq))[None].repeat(batch, 1, 1)
        out, _ = par(
            seq1=_t(x),
            seq1_key_padding_mask=None,
            seq2=_t(lang),
            seq2_key_padding_mask=None,
            seq1_sem_pos=sem,
        )
        rows.append(compare("language layer (one token; q/k weights random)", ours, out.numpy()))
        # Sinusoidal embedding of the denoising step (their SinusoidalPosEmb).
        steps = np.array([0, 1, 17, 500, 999])
        ours = layers.sinusoidal_embedding(jnp.asarray(steps), width, shift=1)
        out = pe.SinusoidalPosEmb(width)(torch.from_numpy(steps))
        rows.append(compare("sinusoidal step embedding", ours, out.numpy()))
    return rows


# ------------------------------------------------------------------ the denoiser
def denoiser_rows(theirs: dict, key, cfg, batch=2) -> tuple[list[dict], list[str], dict]:
    """The whole denoiser for one timestep, stage by stage. Returns (rows, their
    parameters left at their own values, the shared inputs and our outputs)."""
    import torch

    d, n, nq = cfg.width, cfg.num_points, cfg.num_query
    m = cfg.sa_levels[-1]["num_centroids"]
    kk, h = cfg.num_keyposes, cfg.horizon
    ks = iter(jax.random.split(key, 16))
    rnd = lambda shape, s=1.0: np.asarray(s * jax.random.normal(next(ks), shape), np.float32)
    uni = lambda shape: np.asarray(jax.random.uniform(next(ks), shape, minval=-1, maxval=1))
    inputs = dict(
        points=uni((batch, n, 3)),
        cloud_tokens=rnd((batch, n, d)),
        lang_token=rnd((batch, 1, d)),
        state_emb=rnd((batch, d)),
        scene_pos=uni((batch, m, 3)),
        scene_tokens=rnd((batch, m, d)),
        query_points=uni((batch, nq, 3)),
        query_tokens=rnd((batch, nq, d)),
    )
    noisy_kp, noisy_ct = rnd((batch, 2, kk, 7)), rnd((batch, 2, h, 7))
    t = np.array([17, 600])[:batch]

    module = PPIDenoiser(policy_lib.module_config(cfg, policy_lib.default_normalizer(cfg)))
    ex = dict(
        points=inputs["points"],
        features=rnd((batch, n, cfg.feature_dim)),
        lang=rnd((batch, cfg.lang_dim)),
        proprio=rnd((batch, 2, 8)),
        query_points=inputs["query_points"],
    )
    shapes = jax.eval_shape(
        lambda: module.init(
            jax.random.PRNGKey(0),
            **ex,
            t=jnp.asarray(t),
            noisy_keyposes=noisy_kp,
            noisy_actions=noisy_ct,
        )
    )
    params = random_params(shapes, next(ks))

    def run(p):
        ctx = module.apply(
            p, **{k: jnp.asarray(v) for k, v in inputs.items()}, method=PPIDenoiser.context
        )
        return module.apply(
            p,
            ctx,
            jnp.asarray(t),
            jnp.asarray(noisy_kp),
            jnp.asarray(noisy_ct),
            method=PPIDenoiser.denoise,
            capture_intermediates=True,
            mutable=["intermediates"],
        )

    ours, inter = jax.jit(run)(params)
    inter = inter["intermediates"]

    head = (
        theirs["head"]
        .DiffusionHeadPPI(
            embedding_dim=d,
            num_attn_heads=cfg.num_heads,
            use_instruction=True,
            rotation_parametrization="quat",
            nhist=1,
            lang_enhanced=False,
            horizon_keyframe=kk,
            horizon_continuous=h,
        )
        .eval()
    )
    state = parity_weights.authors_state_dict(jax.tree.map(np.asarray, params["params"]))
    # The inert q/k thirds of the language layers: keep their own random values.
    own = head.state_dict()
    for arm in ("left", "right"):
        for leaf in ("weight", "bias"):
            name = f"traj_lang_attention_{arm}.0.layers.0.cross_12.in_proj_{leaf}"
            mixed = own[name].detach().numpy().copy()
            mixed[2 * d :] = state[name][2 * d :]
            state[name] = mixed
    untouched = _load_into(head, state)

    captured = {}

    def keep(name):
        def hook(_module, _inputs, output):
            captured.setdefault(name, []).append(output[-1].detach().numpy())

        return hook

    for name in (
        "cross_attn",
        "cross_attn_pointflow",
        "self_attn_point_flow",
        "self_attn_keyframe",
        "self_attn_continuous",
    ):
        getattr(head, name).register_forward_hook(keep(name))
    # Their trajectories per arm: 50 continuous then 4 keyframe tokens, [xyz, quat].
    traj = [_t(np.concatenate([noisy_ct[:, a], noisy_kp[:, a]], axis=1)) for a in (0, 1)]
    fixed = (
        _t(inputs["points"]),
        _t(inputs["cloud_tokens"]),
        _t(inputs["lang_token"]),
        _t(inputs["state_emb"][:, None]),
        _t(inputs["scene_pos"]),
        _t(inputs["scene_tokens"]),
        _t(inputs["query_tokens"]),
        _t(inputs["query_points"]),
    )
    with torch.no_grad():
        left, right, flow = head(traj[0], traj[1], torch.from_numpy(t), fixed)
    left, right, flow = left[0].numpy(), right[0].numpy(), flow[0].numpy()

    rows = []
    # Cloud cross-attention of the action tokens: theirs per arm (54, B, D); ours
    # [keypose L, keypose R, continuous L, continuous R] rows after the last layer.
    last = f"cloud_cross_{cfg.num_cross_layers - 1}"
    x = np.asarray(inter[last]["__call__"][0])
    kp_rows, ct_rows = (
        x[:, : 2 * kk].reshape(batch, 2, kk, d),
        x[:, 2 * kk :].reshape(batch, 2, h, d),
    )
    theirs_arms = [np.swapaxes(c, 0, 1) for c in captured["cross_attn"]]  # (B, 54, D) each
    ours_arms = np.stack([np.concatenate([ct_rows[:, a], kp_rows[:, a]], axis=1) for a in (0, 1)])
    rows.append(
        compare(
            "cloud cross-attention, action tokens (after language)",
            ours_arms,
            np.stack(theirs_arms),
        )
    )
    last_pf = f"pointflow_cross_{cfg.num_cross_layers - 1}"
    rows.append(
        compare(
            "cloud cross-attention, pointflow tokens",
            inter[last_pf]["__call__"][0],
            np.swapaxes(captured["cross_attn_pointflow"][0], 0, 1),
        )
    )
    for ours_name, their_name, label in (
        ("pointflow_stage", "self_attn_point_flow", "pointflow stage output [pointflow; scene]"),
        ("keypose_stage", "self_attn_keyframe", "keypose stage output"),
        ("continuous_stage", "self_attn_continuous", "continuous stage output"),
    ):
        rows.append(
            compare(
                label, inter[ours_name]["__call__"][0], np.swapaxes(captured[their_name][0], 0, 1)
            )
        )
    for a, side, theirs_arm in ((0, "left", left), (1, "right", right)):
        eps_pos = np.concatenate([ours["action_eps_pos"][:, a], ours["keypose_eps_pos"][:, a]], 1)
        eps_rot = np.concatenate([ours["action_eps_rot"][:, a], ours["keypose_eps_rot"][:, a]], 1)
        open_ = np.concatenate([ours["action_open"][:, a], ours["keypose_open"][:, a]], 1)
        rows.append(
            compare(f"position noise, {side} arm (50 + 4 tokens)", eps_pos, theirs_arm[..., :3])
        )
        rows.append(compare(f"rotation noise, {side} arm", eps_rot, theirs_arm[..., 3:7]))
        rows.append(compare(f"openness, {side} arm", open_, theirs_arm[..., 7]))
    rows.append(
        compare(
            f"pointflow ({kk} keyframes x {nq} points)",
            np.asarray(ours["pointflow"]).reshape(batch, -1, 3),
            flow,
        )
    )
    shared = dict(inputs=inputs, t=t, ours=jax.tree.map(np.asarray, ours), cfg=cfg)
    return rows, untouched, shared


# ------------------------------------------------------------------ the loss
class _Identity:
    def normalize(self, x):
        return x

    def __getitem__(self, _key):
        return self


def loss_rows(theirs: dict, key, cfg, batch=3) -> list[dict]:
    """Their ``PPI.forward`` loss vs ``policy.loss_terms`` on the same predictions/targets."""
    import torch

    kk, h, nq = cfg.num_keyposes, cfg.horizon, cfg.num_query
    ks = iter(jax.random.split(key, 8))
    pred_left = np.asarray(jax.random.normal(next(ks), (batch, h + kk, 8)))
    pred_right = np.asarray(jax.random.normal(next(ks), (batch, h + kk, 8)))
    pred_flow = np.asarray(jax.random.normal(next(ks), (batch, kk * nq, 3)))
    openness = np.asarray(jax.random.bernoulli(next(ks), 0.5, (batch, h + kk, 2)), np.float32)
    flow_target = np.asarray(jax.random.uniform(next(ks), (batch, kk, nq, 3), minval=-1, maxval=1))
    action = np.array(jax.random.normal(next(ks), (batch, h + kk, 16)), np.float32)
    # Their action layout [xyz_l, q_l, xyz_r, q_r, open_l, open_r], normalised openness.
    action[..., 14:16] = 2.0 * openness - 1.0
    recorded = []

    class Scheduler:
        def add_noise(self, x, noise, t):
            recorded.append(noise.clone())
            return x

    fixed = tuple(torch.zeros(batch, 1) for _ in range(8))
    stub = types.SimpleNamespace(
        normalizer=_Identity(),
        n_obs_steps=1,
        horizon_keyframe=kk,
        horizon_continuous=h,
        predict_point_flow=True,
        what_condition="ppi",
        obs_encoder=lambda obs: fixed,
        mask_generator=lambda shape: torch.zeros(shape, dtype=torch.bool),
        noise_scheduler_cfg=types.SimpleNamespace(num_train_timesteps=1000),
        position_noise_scheduler=Scheduler(),
        rotation_noise_scheduler=Scheduler(),
        model=lambda *a: ([_t(pred_left)], [_t(pred_right)], [_t(pred_flow)]),
    )
    obs = {"point_cloud": torch.zeros(batch, 1, 4, 6)}
    batch_t = dict(obs=obs, action=_t(action), point_flow=_t(flow_target))
    torch.manual_seed(0)
    with torch.no_grad():
        loss, _ = theirs["policy"].PPI.forward(stub, batch_t)
    # add_noise saw, in order, the noise of left xyz, left quat, right xyz, right quat.
    noise = [r.numpy() for r in recorded[:4]]

    pred = np.stack([pred_left, pred_right], axis=1)  # (B, 2, 54, 8)
    eps_pos = np.stack([noise[0], noise[2]], axis=1)  # (B, 2, 54, 3)
    eps_rot = np.stack([noise[1], noise[3]], axis=1)
    out, targets = {}, {}
    for name, sl in (("action", slice(0, h)), ("keypose", slice(h, h + kk))):
        out[f"{name}_eps_pos"] = pred[:, :, sl, :3]
        out[f"{name}_eps_rot"] = pred[:, :, sl, 3:7]
        out[f"{name}_open"] = pred[:, :, sl, 7]
        targets[f"{name}_eps_pos"] = eps_pos[:, :, sl]
        targets[f"{name}_eps_rot"] = eps_rot[:, :, sl]
        targets[f"{name}_open"] = np.swapaxes(openness, 1, 2)[:, :, sl]
    out["pointflow"] = pred_flow.reshape(batch, kk, nq, 3)
    targets["pointflow"] = flow_target
    ours, _ = policy_lib.loss_terms(cfg, out, targets)
    separate_cfg = ml_collections.ConfigDict(cfg.to_dict())
    separate_cfg.loss_reduction = "separate"
    separate, _ = policy_lib.loss_terms(separate_cfg, out, targets)
    return [
        compare("loss on identical predictions and targets", ours, loss.numpy()),
        dict(
            compare(
                "loss, separate keypose and continuous means (model.loss_reduction)",
                separate,
                loss.numpy(),
            ),
            passed=None,
            note="an alternative form, shown for scale, not a parity row",
        ),
    ]


# ------------------------------------------------------------------ keyframes
def synthetic_episode(rng: np.random.Generator):
    """A bimanual episode of moves, stops and gripper switches.

    Returns joint_vel (T, 2, 7), openness (T, 2). The first 3 steps move, so
    their stop test never reads the wrapped-around steps -1 and -2.
    """
    length = int(rng.integers(40, 260))
    vel = rng.uniform(0.3, 1.0, (length, 2, 7)) * rng.choice([-1, 1], (length, 2, 7))
    for _ in range(int(rng.integers(1, 6))):  # still phases of both arms
        start = int(rng.integers(3, length - 3))
        vel[start : start + int(rng.integers(1, 8))] *= 0.01
    openness = np.ones((length, 2))
    for arm in (0, 1):
        for switch in np.sort(rng.choice(np.arange(4, length - 2), int(rng.integers(0, 4)), False)):
            openness[switch:, arm] = 1.0 - openness[switch, arm]
    return vel, openness


def keyframe_rows(theirs: dict, episodes=200, seed=0, pad_to=10, k=4) -> list[dict]:
    """Their padded keyframes and next-k targets vs ``labels`` with ``padding="linspace"``."""
    finder = theirs["keyframes"].GetDataKeyframeContinuous()
    rng = np.random.default_rng(seed)
    worst_kf = worst_targets = 0
    differ_bisect = 0
    rows_total = 0
    for _ in range(episodes):
        vel, openness = synthetic_episode(rng)
        obs = [
            types.SimpleNamespace(
                left=types.SimpleNamespace(joint_velocities=vel[i, 0], gripper_open=openness[i, 0]),
                right=types.SimpleNamespace(
                    joint_velocities=vel[i, 1], gripper_open=openness[i, 1]
                ),
            )
            for i in range(len(vel))
        ]
        with contextlib.redirect_stdout(None):
            their_kf, _ = finder.keypoint_discovery_bimanual(obs, 0, 0.1, pad_to)
        their_kf = np.asarray(their_kf, np.int64)
        ours = keyframe_indices(vel, openness, cooldown=10, pad_to=pad_to, padding="linspace")
        if ours.shape != their_kf.shape:
            worst_kf = max(worst_kf, len(vel))
        else:
            worst_kf = max(worst_kf, int(np.max(np.abs(ours - their_kf))))
        theirs_next = next_keyframes(their_kf, len(vel), k)
        ours_next = next_keyframes(ours, len(vel), k)
        worst_targets = max(worst_targets, int(np.max(np.abs(ours_next - theirs_next))))
        bisect = next_keyframes(
            keyframe_indices(vel, openness, cooldown=10, pad_to=pad_to, padding="bisect"),
            len(vel),
            k,
        )
        differ_bisect += int(np.sum(np.any(bisect != theirs_next, axis=1)))
        rows_total += len(vel)
    note = (
        f"{episodes} synthetic episodes; with padding='bisect' "
        f"{100 * differ_bisect / rows_total:.1f} % of the next-{k} target rows differ"
    )
    return [
        _step_row(f"padded keyframes ({pad_to}), steps", episodes, worst_kf, note),
        _step_row(f"next-{k} keyframe targets, steps", episodes, worst_targets, ""),
    ]


def _step_row(name: str, episodes: int, worst: int, note: str) -> dict:
    """A ``compare``-style row of integer steps: passes only when no step differs."""
    return dict(name=name, shape=[episodes], max_abs_diff=float(worst), max_abs_ref=0.0,
                relative=float(worst), passed=worst == 0, note=note)  # fmt: skip


# ------------------------------------------------------------------ main
def run(authors: str, seed: int = 0, num_points=6144, num_scene=1024, num_query=200) -> dict:
    """Runs every comparison; returns the report (rows, counts, environment)."""
    import torch

    torch.set_grad_enabled(False)
    theirs = import_authors(authors)
    key = jax.random.PRNGKey(seed)
    k_layer, k_model, k_loss = jax.random.split(key, 3)
    cfg = parity_config(num_points, num_scene, num_query)
    start = time.time()
    rows = layer_rows(theirs, k_layer, width=cfg.width, heads=cfg.num_heads)
    model_rows, untouched, _ = denoiser_rows(theirs, k_model, cfg)
    rows += model_rows
    rows += loss_rows(theirs, k_loss, cfg)
    rows += keyframe_rows(theirs)
    head = theirs["head"].DiffusionHeadPPI(
        embedding_dim=cfg.width,
        num_attn_heads=cfg.num_heads,
        horizon_keyframe=4,
        horizon_continuous=50,
    )
    total = sum(p.numel() for p in head.parameters())
    dead = sum(
        v.numel()
        for k, v in head.state_dict().items()
        if k.startswith(parity_weights.DEAD_PREFIXES)
    )
    inert = 2 * 2 * cfg.width * (cfg.width + 1)  # q and k of the two language layers
    nrm = policy_lib.default_normalizer(cfg)
    pol = policy_lib.make_policy(cfg, nrm)
    obs = policy_lib.example_batch(cfg, 1, with_targets=False)
    shapes = jax.eval_shape(pol.init, jax.random.PRNGKey(0), obs)["params"]
    ours_total = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
    encoders = ("pointnet2", "cloud_mlp", "state_mlp", "lang_mlp", "query_mlp")
    ours_enc = sum(int(np.prod(s.shape)) for n in encoders for s in jax.tree.leaves(shapes[n]))
    return dict(
        rows=rows,
        passed=all(r["passed"] is not False for r in rows),
        tolerance=TOLERANCE,
        parameters=dict(
            authors_denoiser_total=total,
            authors_denoiser_dead=dead,
            authors_denoiser_inert=inert,
            authors_denoiser_live=total - dead - inert,
            ours_denoiser=ours_total - ours_enc,
            ours_encoders=ours_enc,
            ours_total=ours_total,
        ),
        their_parameters_not_copied=[
            u for u in untouched if not u.startswith(parity_weights.DEAD_PREFIXES)
        ],
        sizes=dict(
            points=num_points,
            scene_tokens=num_scene,
            query=num_query,
            width=cfg.width,
            heads=cfg.num_heads,
            keyposes=cfg.num_keyposes,
            horizon=cfg.horizon,
        ),
        machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        versions=dict(
            jax=jax.__version__, torch=torch.__version__, python=platform.python_version()
        ),
        seconds=round(time.time() - start, 1),
    )


def format_report(report: dict) -> str:
    """The whole report as Markdown: the table, its notes, parameter counts, provenance."""
    c = report["parameters"]
    sizes = report["sizes"]
    lines = [
        format_table(report["rows"]),
        "",
        *(f"- {r['name']}: {r['note']}" for r in report["rows"] if r["note"]),
        "",
        "| parameters | authors | ppi-jax |",
        "|---|---|---|",
        f"| denoiser, all | {c['authors_denoiser_total']:,} | {c['ours_denoiser']:,} |",
        f"| of which never run (dead modules) | {c['authors_denoiser_dead']:,} | 0 |",
        f"| of which inert (language q/k) | {c['authors_denoiser_inert']:,} | 0 |",
        f"| denoiser, can reach an output | {c['authors_denoiser_live']:,} | "
        f"{c['ours_denoiser']:,} |",
        f"| encoders | | {c['ours_encoders']:,} |",
        f"| total | | {c['ours_total']:,} |",
        "",
        f"{'PASS' if report['passed'] else 'FAIL'} at relative tolerance {report['tolerance']:g}. "
        f"Sizes: {sizes['points']} cloud points, {sizes['scene_tokens']} scene tokens, "
        f"{sizes['query']} query points, width {sizes['width']}, {sizes['heads']} heads, "
        f"{sizes['keyposes']} keyposes, horizon {sizes['horizon']}. Machine: {report['machine']}; "
        f"jax {report['versions']['jax']}, torch {report['versions']['torch']}; "
        f"{report['seconds']} s. Command: `{report.get('command', '')}`.",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--authors", required=True, help="checkout of OpenRobotLab/PPI")
    parser.add_argument("--json", default="", help="write the report here")
    parser.add_argument("--markdown", default="", help="write the report as Markdown here")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num_points", type=int, default=6144)
    parser.add_argument("--num_scene", type=int, default=1024)
    parser.add_argument("--num_query", type=int, default=200)
    args = parser.parse_args(argv)
    report = run(args.authors, args.seed, args.num_points, args.num_scene, args.num_query)
    flags = [
        f"--{k}={v}" for k, v in vars(args).items() if k not in ("authors", "json", "markdown")
    ]
    report["command"] = "python -m experiments.parity --authors PATH " + " ".join(flags)
    text = format_report(report)
    print(text)
    for path, content in ((args.json, json.dumps(report, indent=1)), (args.markdown, text)):
        if path:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            with open(path, "w") as f:
                f.write(content)
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
