"""Model size presets and ablation variants, as ``ml_collections.ConfigDict``.

``model_config(preset, variant)`` gives the configuration the model, the
policy and the trainer read. Presets:

- ``paper``: the authors' simulation sizes (REFERENCE.md section 2): width 288,
  6144 cloud points with 384-d features, PointNet++ 3072/0.04/32 then
  1024/0.08/64, 200 query points, 2 cross layers, 4 layers per stage, 2 per
  head, and the authors' layer forms, head structure and loss (section 2c;
  ``experiments.parity`` checks them against their code). 9 heads of 32
  instead of 8 of 36 so cuDNN fused attention applies (a deviation of speed
  only: the parity check runs 8 of 36).
- ``simple``: Simple PPI: 512 scene points, 64 scene tokens, 50 query
  points, half the layers, DDIM 5.
- ``cpu``: the model of the CPU default run (``python -m experiments.train``), which
  trains in minutes on 2 CPU cores: width 48 (4 heads of 12), 256 cloud points,
  PointNet++ 64 -> 16 scene tokens, 32 query points, a 16-step chunk (4 keyposes), one
  layer per stack, 100 diffusion steps with betas ten times the paper's, DDIM 10; in the
  compact form (``COMPACT_FORM``) with GELU MLPs. Tuned choices are listed in
  ``model_config``, each with its reason (measured: docs/cpu_form_runs.json).
- ``tiny``: the ``cpu`` model shrunk until it compiles in seconds (width 24, 32 points,
  one PointNet++ level of 8 centroids, 8 query points, a 6-step chunk, 50 diffusion
  steps, DDIM 3): for tests and the notebooks' smoke mode, it exercises the code and
  learns nothing.

Variants (the paper's ablation table, one model code path):
``ppi`` (pointflow -> keypose -> continuous), ``continuous``, ``keyframe``,
``continuous_on_keypose``, ``continuous_on_pointflow``.
"""

from __future__ import annotations

import ml_collections

from ppi_jax.pointnet2 import GATHER_GRADS

VARIANTS = {
    # name: (use_pointflow, use_keypose, use_continuous)
    "ppi": (True, True, True),
    "continuous": (False, False, True),
    "keyframe": (False, True, False),
    "continuous_on_keypose": (False, True, True),
    "continuous_on_pointflow": (True, False, True),
}
PRESETS = ("paper", "simple", "cpu", "tiny")
MLP_ACTIVATIONS = ("gelu", "relu")  # model.mlp_activation
# The choices of the keys below; the first of each is the authors' form.
CHOICES = {
    "ffn_residual": ("modulated", "raw"),
    "arm_modules": ("separate", "shared"),
    "pointflow_cross": ("separate", "shared"),
    "pointflow_output": ("absolute", "offset"),
    "open_head": ("regress", "sigmoid"),
    "loss_reduction": ("joint", "separate"),
    "sa_frame": ("box", "metres"),
}


# The compact form of the denoiser: one pose-head stack and one language layer for both
# arms (with a learned arm embedding), pointflow tokens through the action tokens' cloud
# layers and an MLP head predicting offsets, AdaLN on queries, keys and values, the FFN's
# residual from the raw input, a sigmoid openness head, separate loss means for keyposes
# and continuous actions, radii in metres. About 7.7 M parameters fewer than the authors'
# form at paper size. Model configs that lack these keys (``policy.load_policy_spec``)
# describe this form; set them on a config to train it.
COMPACT_FORM = dict(
    adaln_kv=True,
    ffn_residual="raw",
    arm_modules="shared",
    lang_first=False,
    pointflow_cross="shared",
    pointflow_head_layers=0,
    pointflow_output="offset",
    proprio_cond_mlp=False,
    open_head="sigmoid",
    sinusoid_shift=0,
    loss_reduction="separate",
    sa_frame="metres",
)


POINT_FEATURES = ("colors", "relative_colors", "none")


def point_features(cfg) -> str:
    """A model config's ``point_features`` ("colors" where an older config lacks the key)."""
    return cfg.get("point_features", "colors")


def _base() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.preset = "paper"
    c.variant = "ppi"
    c.width = 288
    c.num_heads = 9
    c.ffn_hidden = 288
    c.num_points = 6144
    c.feature_dim = 384
    # What the per-point features carry into the model: "colors" (the cloud's colours;
    # authors) | "relative_colors" (the colours over their cloud's mean brightness,
    # normalize.relative_brightness: a light that scales every colour cannot change the
    # input) | "none" (zeros: the policy sees geometry only, so lighting and object
    # colour cannot change its input).
    c.point_features = "colors"
    # Factor on the (normalised) positions that rotate queries and keys (ppi_jax.rotary):
    # 1 is the authors' form, whose fastest frequency turns 1 rad per normalised unit
    # (about 0.6 m here), so positions 1 cm apart differ by about 0.016 rad; a factor s
    # makes every frequency s times faster.
    c.rotary_scale = 1.0
    c.lang_dim = 1024
    c.state_hidden = 128
    c.num_query = 200
    c.num_keyposes = 4
    c.horizon = 50
    # Radii in metres; the policy converts them with the workspace normaliser.
    c.sa_levels = [
        dict(num_centroids=3072, radius=0.04, nsample=32, mlp=(64, 64, 128)),
        dict(num_centroids=1024, radius=0.08, nsample=64, mlp=(128, 128, 288)),
    ]
    c.sa_norm = "layer"
    # Gradient of the PointNet++ feature gather: "float32" accumulates its scatter-add in
    # float32 (bfloat16 accumulation stalls: pointcloud.gather_points_f32_grad), "native"
    # in the compute dtype. Same forward pass.
    c.sa_gather_grad = "float32"
    # Activation of the token-encoder and output-head MLPs ("gelu" | "relu"); the attention
    # blocks' feed-forward and PointNet++ keep ReLU. The authors use ReLU.
    c.mlp_activation = "relu"
    # ---- The authors' forms (REFERENCE.md section 2c), each alternative kept for ablations.
    # Self-attention keys/values: the raw tokens (False, authors) or AdaLN-modulated too.
    c.adaln_kv = False
    # FFN: "modulated" LN(a + FFN(a)) with a = AdaLN(x) (authors) | "raw" LN(x + FFN(a)).
    c.ffn_residual = "modulated"
    # "separate": a language layer, position and rotation head stacks, output and openness
    # MLPs per arm (authors) | "shared": one of each for both arms plus an arm embedding.
    c.arm_modules = "separate"
    # Language cross-attention before (authors) or after the cloud cross-attention.
    c.lang_first = True
    # Pointflow tokens cross-attend the cloud through layers of their own ("separate",
    # authors) or through the action tokens' layers ("shared").
    c.pointflow_cross = "separate"
    # Self-attention layers of the pointflow head over [pointflow ; scene] (authors 2; 0:
    # the MLP reads the stage's pointflow tokens directly).
    c.pointflow_head_layers = 2
    # Pointflow head output: "absolute" normalised positions (authors) | "offset" from the
    # query point.
    c.pointflow_output = "absolute"
    # A second proprio MLP before the proprio embedding joins the step embedding (the
    # authors' curr_gripper_emb).
    c.proprio_cond_mlp = True
    # Openness: "regress" the raw output against 2*open-1 with L1 (authors) | "sigmoid":
    # L1 between sigmoid(logit) and open.
    c.open_head = "regress"
    # Sinusoidal frequencies 10000^(-k / (D/2 - shift)): 1 is the authors', 0 the original.
    c.sinusoid_shift = 1
    # "joint": per arm one L1 mean over the K keypose and H continuous tokens (authors) |
    # "separate": a mean over each group, summed (weighs keyposes H/K times more).
    c.loss_reduction = "joint"
    # PointNet++ radii (and its FPS) in per-axis units of a box of half-extents sa_box_half
    # metres ("box", the authors' per-axis min-max frame: 0.04 is 3.2/2.2/1.8 cm in x/y/z)
    # or in metres ("metres"). Their ball query's padding bug is not reproduced.
    c.sa_frame = "box"
    c.sa_box_half = (0.8, 0.55, 0.45)
    c.remat = False
    # Layers of an attention stack per iteration of its nn.scan: 1 keeps one while loop of
    # num_layers iterations; 0 (or >= num_layers) unrolls the stack into straight-line code
    # (same parameters). Unrolled: paper DDIM 20 at batch 1 on an H100 34.8 ms instead of
    # 38.7 ms (compile 25.4 s vs 24.8 s); paper loss-gradient compile on the 2-core CPU
    # 22.2 s vs 20.6 s (docs/benchmarks.md).
    c.layer_scan_unroll = 0
    c.num_cross_layers = 2
    c.num_stage_layers = 4
    c.num_head_layers = 2
    c.dtype = "float32"  # compute dtype of dense/attention layers: float32 | bfloat16
    # jax.nn.dot_product_attention kernel: "" (XLA), "cudnn" (fused; GPU, bfloat16 only).
    c.attention_implementation = ""
    # Farthest point sampling: "xla" (a loop of small kernels), "pallas" (one GPU kernel per
    # cloud, ppi_jax.fps_pallas) or "auto" (pallas on a GPU, else xla); same indices. On an
    # H100 the kernel is 3.4-5.2x faster than the loop (docs/benchmarks.md,
    # experiments/bench/fps.py).
    c.fps_implementation = "auto"
    c.diffusion = ml_collections.ConfigDict(
        dict(
            num_train_steps=1000,
            pos_schedule="scaled_linear",
            rot_schedule="squaredcos_cap_v2",
            beta_start=1e-4,
            beta_end=0.02,
            sampler="ddpm",
            num_inference_steps=20,
            # The predicted x0 is clipped to [-clip, clip] (0: no clipping); 1 is diffusers'
            # default and so the authors' (their targets lie in [-1, 1] after min-max
            # normalisation); it removes rare divergent samples here too.
            clip_sample=1.0,
            # Denoising steps per iteration of the sampler's loop (diffusion.sample's
            # unroll; 0 = all: no loop, for few steps such as DDIM 5).
            sample_unroll=1,
        )
    )
    c.loss = ml_collections.ConfigDict(dict(w_pos=30.0, w_rot=10.0, w_open=30.0, w_pointflow=600.0))
    return c


# The same keys in the authors' form (the ``paper`` and ``simple`` presets' values).
AUTHORS_FORM = {key: _base()[key] for key in COMPACT_FORM}


def model_config(preset: str = "paper", variant: str = "ppi") -> ml_collections.ConfigDict:
    """Returns the model configuration of a size preset and an ablation variant."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {PRESETS}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid: {tuple(VARIANTS)}")
    c = _base()
    c.preset = preset
    c.variant = variant
    if preset == "simple":
        c.num_points = 512
        c.num_query = 50
        c.sa_levels = [
            dict(num_centroids=256, radius=0.04, nsample=32, mlp=(64, 64, 128)),
            dict(num_centroids=64, radius=0.08, nsample=32, mlp=(128, 128, 288)),
        ]
        c.num_cross_layers = 1
        c.num_stage_layers = 2
        c.num_head_layers = 1
        c.pointflow_head_layers = 1
        c.diffusion.sampler = "ddim"
        c.diffusion.num_inference_steps = 5
    elif preset in ("cpu", "tiny"):
        c.width = 48
        c.num_heads = 4
        c.ffn_hidden = 48
        c.state_hidden = 48
        c.num_points = 256
        c.feature_dim = 3
        c.lang_dim = 16
        c.num_query = 32
        c.horizon = 16
        c.sa_levels = [
            dict(num_centroids=64, radius=0.06, nsample=16, mlp=(32, 32, 64)),
            dict(num_centroids=16, radius=0.12, nsample=16, mlp=(64, 64, 48)),
        ]
        c.num_cross_layers = 1
        c.num_stage_layers = 1
        c.num_head_layers = 1
        c.pointflow_head_layers = 1
        # Tuned for 2 CPU cores (the authors' choice in brackets):
        # GELU [ReLU]: with ReLU the pointflow head's hidden layer dies within ~100 steps at
        # this preset's learning rate 1e-3 (model.MLP).
        c.mlp_activation = "gelu"
        # The compact form [the authors' form]: in the 2400-step CPU default run (lift_ball,
        # 64 episodes) the authors' layer forms and heads reached lower validation loss but
        # 22-34 % closed-loop success in four runs, the compact form 78 %, the compact
        # layers with the authors' loss 56 % (docs/cpu_form_runs.json). Radii in metres
        # [box]: 6 and 12 cm fit this preset's 256-point clouds.
        c.update(COMPACT_FORM)
        c.diffusion.num_train_steps = 100
        # Betas 1e-3..0.2 [1e-4..0.02]: 100 training steps of the paper's scaled-linear
        # betas leave abar_T = 0.48, so training never sees pure noise, yet sampling starts
        # from it (measured: 37.5 % success). Ten times the betas, the 1000-step schedule
        # coarsened tenfold, end at abar_T = 5e-4 like the paper's (7e-4).
        c.diffusion.beta_start = 1e-3
        c.diffusion.beta_end = 0.2
        c.diffusion.sampler = "ddim"
        c.diffusion.num_inference_steps = 10
        if preset == "tiny":  # the same model, small enough to compile in seconds
            c.update(width=24, num_heads=2, ffn_hidden=24, state_hidden=16, num_points=32,
                     num_query=8, horizon=6)  # fmt: skip
            c.sa_levels = [dict(num_centroids=8, radius=0.1, nsample=8, mlp=(16, 24))]
            c.diffusion.num_train_steps = 50
            c.diffusion.num_inference_steps = 3
    validate(c)
    return c


def stages(cfg) -> tuple[bool, bool, bool]:
    """(use_pointflow, use_keypose, use_continuous) of a config's variant."""
    return VARIANTS[cfg.variant]


def _check_unroll(value, name: str, what: str) -> None:
    """An unroll setting is an int >= 0 (0 = all ``what``); bools are refused."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{name}={value!r} must be an int >= 0 (0 = all {what})")


def validate(cfg) -> None:
    """Raises ValueError naming the field when a model config is inconsistent."""
    if cfg.variant not in VARIANTS:
        raise ValueError(f"model.variant={cfg.variant!r}; valid: {tuple(VARIANTS)}")
    for key, valid in CHOICES.items():
        if key in cfg and cfg[key] not in valid:
            raise ValueError(f"model.{key}={cfg[key]!r}; valid: {valid}")
    if not float(cfg.get("rotary_scale", 1.0)) > 0:
        raise ValueError(f"model.rotary_scale={cfg.rotary_scale!r} must be > 0")
    if cfg.get("sinusoid_shift", 0) not in (0, 1):
        raise ValueError(f"model.sinusoid_shift={cfg.sinusoid_shift!r}; valid: 0, 1")
    if int(cfg.get("pointflow_head_layers", 0)) < 0:
        raise ValueError(f"model.pointflow_head_layers={cfg.pointflow_head_layers} must be >= 0")
    if cfg.get("sa_frame", "metres") == "box":
        half = tuple(cfg.get("sa_box_half", ()))
        if len(half) != 3 or not all(float(h) > 0 for h in half):
            raise ValueError(f"model.sa_box_half={half!r} must be three positive half-extents")
    if cfg.get("mlp_activation", "gelu") not in MLP_ACTIVATIONS:
        raise ValueError(f"model.mlp_activation={cfg.mlp_activation!r}; valid: {MLP_ACTIVATIONS}")
    if cfg.get("sa_gather_grad", "float32") not in GATHER_GRADS:
        raise ValueError(f"model.sa_gather_grad={cfg.sa_gather_grad!r}; valid: {GATHER_GRADS}")
    _check_unroll(cfg.get("layer_scan_unroll", 1), "model.layer_scan_unroll", "layers")
    if cfg.width % cfg.num_heads:
        raise ValueError(f"model.width={cfg.width} is not divisible by num_heads={cfg.num_heads}")
    if cfg.width % 6:
        raise ValueError(f"model.width={cfg.width} must be divisible by 6 (rotary 3D encoding)")
    if (cfg.width // cfg.num_heads) % 2:
        raise ValueError(f"head dim {cfg.width // cfg.num_heads} must be even (rotary pairs)")
    if cfg.sa_levels[-1]["mlp"][-1] != cfg.width:
        raise ValueError(
            f"last PointNet++ level outputs {cfg.sa_levels[-1]['mlp'][-1]} channels, "
            f"model.width is {cfg.width}"
        )
    prev = cfg.num_points
    for i, lvl in enumerate(cfg.sa_levels):
        if lvl["num_centroids"] > prev:
            raise ValueError(
                f"sa_levels[{i}].num_centroids={lvl['num_centroids']} exceeds its input size {prev}"
            )
        prev = lvl["num_centroids"]
    for name in ("num_query", "num_keyposes", "horizon", "num_points", "feature_dim", "lang_dim"):
        if int(cfg[name]) < 1:
            raise ValueError(f"model.{name}={cfg[name]} must be >= 1")
    if point_features(cfg) not in POINT_FEATURES:
        raise ValueError(
            f"model.point_features={cfg.point_features!r}; valid: {', '.join(POINT_FEATURES)}"
        )
    if point_features(cfg) == "relative_colors" and int(cfg.feature_dim) != 3:
        raise ValueError(
            f"model.point_features='relative_colors' divides RGB colours by their brightness: "
            f"it needs model.feature_dim=3, got {cfg.feature_dim}"
        )
    if cfg.get("attention_implementation", "") not in ("", "xla", "cudnn"):
        raise ValueError(
            f"model.attention_implementation={cfg.attention_implementation!r}; "
            "valid: '', xla, cudnn"
        )
    if cfg.get("attention_implementation", "") == "cudnn" and cfg.dtype != "bfloat16":
        raise ValueError("model.attention_implementation='cudnn' needs model.dtype='bfloat16'")
    if cfg.get("fps_implementation", "auto") not in ("xla", "pallas", "auto"):
        raise ValueError(
            f"model.fps_implementation={cfg.fps_implementation!r}; valid: xla, pallas, auto"
        )
    if cfg.dtype not in ("float32", "bfloat16"):
        raise ValueError(f"model.dtype={cfg.dtype!r}; valid: float32, bfloat16")
    d = cfg.diffusion
    if d.sampler not in ("ddpm", "ddim"):
        raise ValueError(f"model.diffusion.sampler={d.sampler!r}; valid: ddpm, ddim")
    _check_unroll(d.get("sample_unroll", 1), "model.diffusion.sample_unroll", "steps")
    if not 1 <= d.num_inference_steps <= d.num_train_steps:
        raise ValueError(
            f"model.diffusion.num_inference_steps={d.num_inference_steps} must be in "
            f"[1, num_train_steps={d.num_train_steps}]"
        )
