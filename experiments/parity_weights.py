"""ppi-jax parameters -> the state dict of the authors' ``DiffusionHeadPPI``.

Pure numpy: ``authors_state_dict(params)`` returns ``{their name: array}`` for
every parameter of theirs that can reach an output, from the ``params`` of a
``PPIDenoiser`` in the authors' form (``arm_modules="separate"``,
``pointflow_cross="separate"``, ``pointflow_head_layers=2``,
``proprio_cond_mlp=True``). ``DEAD_PREFIXES`` names their parameters that no
output depends on (kept at their own initial values by the parity check).

Conventions: a Flax ``Dense`` kernel is (in, out), a torch ``Linear`` weight
(out, in); their attention packs q, k, v into ``in_proj_weight`` (3D, D) and
``in_proj_bias`` (3D,); stacks of ours carry their layers on a leading axis
(``nn.scan``), with the last layer apart when it computes a prefix of the
tokens only (``AttentionStack(prefix_outputs=True)``).
"""

from __future__ import annotations

import numpy as np

# Their parameters that cannot reach an output (the parity check reports them):
DEAD_PREFIXES = (
    "point_flow_encoder.",  # Linear(3, D), never called in forward
    "point_flow_lang_attention.",  # a language layer for pointflow tokens, never called
    # the language layers' FFN and its LayerNorm (built, but apply_ffn=False)
    "traj_lang_attention_left.0.layers.0.ffn_12.",
    "traj_lang_attention_left.0.layers.0.norm_122.",
    "traj_lang_attention_right.0.layers.0.ffn_12.",
    "traj_lang_attention_right.0.layers.0.norm_122.",
)
# Parameters that exist and run but cannot change the output: the language layers'
# query and key projections (one language token: every softmax weight is 1). They are
# the first two thirds of ``cross_12.in_proj_*``; the check leaves them random.
INERT = ("query and key thirds of traj_lang_attention_{left,right}.0.layers.0.cross_12.in_proj_*",)


def _np(x) -> np.ndarray:
    return np.asarray(x, np.float32)


def _linear(out: dict, name: str, p: dict) -> None:
    out[f"{name}.weight"] = _np(p["kernel"]).T
    out[f"{name}.bias"] = _np(p["bias"])


def _norm(out: dict, name: str, p: dict) -> None:
    out[f"{name}.weight"] = _np(p["scale"])
    out[f"{name}.bias"] = _np(p["bias"])


def _attention(out: dict, name: str, p: dict) -> None:
    """RelativeAttention -> their RelativeCrossAttentionLayer (``name`` = that layer)."""
    mha = f"{name}.multihead_attn"
    out[f"{mha}.in_proj_weight"] = np.concatenate(
        [_np(p[k]["kernel"]).T for k in ("q_proj", "k_proj", "v_proj")], axis=0
    )
    out[f"{mha}.in_proj_bias"] = np.concatenate(
        [_np(p[k]["bias"]) for k in ("q_proj", "k_proj", "v_proj")]
    )
    _linear(out, f"{mha}.out_proj", p["out_proj"])
    _norm(out, f"{name}.norm", p["norm"])
    _linear(out, f"{name}.adaln.modulation.1", p["adaln"]["modulation"])


def _ffn(out: dict, name: str, p: dict) -> None:
    """FeedForward -> their FeedforwardLayer."""
    _linear(out, f"{name}.linear1", p["dense_in"])
    _linear(out, f"{name}.linear2", p["dense_out"])
    _norm(out, f"{name}.norm", p["norm"])
    _linear(out, f"{name}.adaln.modulation.1", p["adaln"]["modulation"])


def _block(out: dict, module: str, i: int, p: dict) -> None:
    """AttentionBlock -> layer ``i`` of their FFWRelative{Self,Cross}AttentionModule."""
    _attention(out, f"{module}.attn_layers.{i}", p["attention"])
    _ffn(out, f"{module}.ffw_layers.{i}", p["ffn"])


def _index(tree, i):
    """Layer ``i`` of a stacked parameter tree."""
    if isinstance(tree, dict):
        return {k: _index(v, i) for k, v in tree.items()}
    return np.asarray(tree)[i]


def stack_layers(p: dict) -> list[dict]:
    """The per-layer parameter trees of an ``AttentionStack``, first to last."""
    result = []
    if "layers" in p:
        stacked = p["layers"]["block"]
        n = np.asarray(next(iter(_leaves(stacked)))).shape[0]
        result += [_index(stacked, i) for i in range(n)]
    if "last" in p:
        result.append(p["last"]["block"])
    return result


def _leaves(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _leaves(v)
    else:
        yield tree


def _stack(out: dict, module: str, p: dict) -> None:
    for i, layer in enumerate(stack_layers(p)):
        _block(out, module, i, layer)


def _mlp2(out: dict, name: str, p: dict, first: int = 0, second: int = 2) -> None:
    """Two-layer ``model.MLP`` -> their ``nn.Sequential(Linear, act, Linear)``."""
    _linear(out, f"{name}.{first}", p["dense_0"])
    _linear(out, f"{name}.{second}", p["dense_1"])


def authors_state_dict(params: dict) -> dict[str, np.ndarray]:
    """Our denoiser ``params`` (the ``"params"`` collection) -> their parameter names.

    Encoders (PointNet++, cloud/state/language/query MLPs) belong to their
    ``ObservationEncoder`` and are not part of ``DiffusionHeadPPI``; the check
    feeds both models the encoded tokens instead.
    """
    out: dict[str, np.ndarray] = {}
    _linear(out, "traj_encoder", params["traj_encoder"])
    _mlp2(out, "time_emb", params["step_mlp"], 1, 3)  # Sequential(SinusoidalPosEmb, ...)
    _mlp2(out, "curr_gripper_emb", params["proprio_cond_mlp"])
    for arm, side in enumerate(("left", "right")):
        lang = params[f"lang_cross_{arm}"]
        cross = f"traj_lang_attention_{side}.0.layers.0"
        d = _np(lang["v_proj"]["kernel"]).shape[0]
        # q and k thirds: inert with one key; zeros here, the check overwrites them.
        w = np.zeros((3 * d, d), np.float32)
        b = np.zeros((3 * d,), np.float32)
        w[2 * d :] = _np(lang["v_proj"]["kernel"]).T
        b[2 * d :] = _np(lang["v_proj"]["bias"])
        out[f"{cross}.cross_12.in_proj_weight"] = w
        out[f"{cross}.cross_12.in_proj_bias"] = b
        _linear(out, f"{cross}.cross_12.out_proj", lang["out_proj"])
        _norm(out, f"{cross}.norm_12", lang["norm"])
    for i in range(len([k for k in params if k.startswith("cloud_cross_")])):
        _block(out, "cross_attn", i, params[f"cloud_cross_{i}"])
        _block(out, "cross_attn_pointflow", i, params[f"pointflow_cross_{i}"])
    _stack(out, "self_attn_point_flow", params["pointflow_stage"])
    _stack(out, "self_attn_keyframe", params["keypose_stage"])
    _stack(out, "self_attn_continuous", params["continuous_stage"])
    _stack(out, "position_self_attn_point_flow", params["pointflow_head_stack"])
    _linear(out, "position_proj_point_flow", params["pointflow_head_proj"])
    _mlp2(out, "position_predictor_point_flow", params["pointflow_head"])
    heads = params["pose_heads"]
    for n in range(4):  # ArmPoseHeads' stack index: 2 * head + arm
        side = ("left", "right")[n % 2]
        base = "position" if n < 2 else "rotation"
        _stack(out, f"{base}_self_attn_{side}", _index(heads["attn"], n))
        out[f"{base}_proj_{side}.weight"] = _np(heads["proj_kernel"][n]).T
        out[f"{base}_proj_{side}.bias"] = _np(heads["proj_bias"][n])
        out[f"{base}_predictor_{side}.0.weight"] = _np(heads["hidden_kernel"][n]).T
        out[f"{base}_predictor_{side}.0.bias"] = _np(heads["hidden_bias"][n])
        kind = "pos" if n < 2 else "rot"
        out[f"{base}_predictor_{side}.2.weight"] = _np(heads[f"{kind}_kernel"][n % 2]).T
        out[f"{base}_predictor_{side}.2.bias"] = _np(heads[f"{kind}_bias"][n % 2])
    for stage, suffix in (("open_keypose", "kf"), ("open_continuous", "cn")):
        p = params[stage]
        for arm, side in enumerate(("left", "right")):
            name = f"openess_predictor_{side}_{suffix}"
            out[f"{name}.0.weight"] = _np(p["w1"][0, arm]).T
            out[f"{name}.0.bias"] = _np(p["b1"][0, arm])
            out[f"{name}.2.weight"] = _np(p["w2"][0, arm]).T
            out[f"{name}.2.bias"] = _np(p["b2"][0, arm])
    return out
