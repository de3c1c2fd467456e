"""PPI training configs: ``get_config("TASK,PRESET,VARIANT")``.

The argument is a comma-separated list of a task (``envs_mjx.ALL_TASKS``), a
model preset (``cpu``, ``simple``, ``paper``, or a training preset: ``paper_long``, the
``paper`` model with the authors' training budget; ``cpu_long``, the ``cpu`` recipe
trained 16,000 steps instead of 2,400) and an ablation variant (``ppi``,
``continuous``, ``keyframe``, ``continuous_on_keypose``,
``continuous_on_pointflow``), in any order; missing parts default to
``lift_ball``, ``paper`` and ``ppi``. No argument at all is the CPU demo
``lift_ball,cpu``.

Launch (``experiments/train.py`` generates the demonstrations when the store
is missing, trains, checkpoints, then evaluates closed loop)::

    # CPU demo, the default: 2 CPU cores, about 15 minutes (measured in the README)
    python -m experiments.train
    # same, explicit, with overrides
    python -m experiments.train --config=experiments/configs/ppi.py:lift_ball,cpu \\
        --config.train.num_steps=2000 --workdir=runs/lift_ball_cpu
    # paper-size model on a GPU: 100 demos, 6144-point clouds, batch 64
    python -m experiments.train --config=experiments/configs/ppi.py:lift_ball,paper \\
        --workdir=runs/lift_ball_paper
    # an ablation
    python -m experiments.train --config=experiments/configs/ppi.py:push_box,paper,continuous

Expected results: ``lift_ball,cpu`` reaches the success rate reported in the
README (target >= 50 %) from 64 demonstrations in about 15 minutes on 2 CPU
cores. ``paper`` presets train 30k steps of batch 64 (about 300 epochs of 100
demonstrations); at the 1,000 samples/s target of one H100 that is about
half an hour, then 100 closed-loop episodes.

Features are the point colours (``model.feature_dim = 3``) and the language
input is the one-hot instruction id (``model.lang_dim`` wide), so no
pretrained encoder is needed.
"""

from __future__ import annotations

import ml_collections

from ppi_jax import presets, train

DEFAULT_ARG = "lift_ball,cpu"
DEFAULT_TASK, DEFAULT_PRESET, DEFAULT_VARIANT = "lift_ball", "paper", "ppi"
# The model presets with a training recipe here: ``tiny`` (``presets``) is a test model.
MODEL_PRESETS = tuple(p for p in presets.PRESETS if p != "tiny")
# Training presets beyond the model presets: name -> the model preset it trains.
TRAINING_PRESETS = {"paper_long": "paper", "cpu_long": "cpu"}
# Training steps of cpu_long: 6.7x the cpu recipe's 2,400, for the tasks that 2,400 leave
# undertrained (handover: 4.7 % after 2,400 steps, 20.3 % after 8,000, 64 episodes each).
CPU_LONG_STEPS = 16_000

# The authors' per-task settings (their scripts/training and scripts/inference):
# training epochs, batch size, and env steps executed per predicted chunk (query_freq).
AUTHORS_EPOCHS = dict(push_box=1000, lift_ball=1000, lift_tray=1000, put_item_in_drawer=500,
                      sweep_to_dustpan=500, handover_item_easy=500, pick_laptop=500)  # fmt: skip
AUTHORS_BATCH = dict(sweep_to_dustpan=128, lift_tray=16)  # 64 for the others
AUTHORS_REPLAN = dict(push_box=10, lift_ball=5, lift_tray=10, put_item_in_drawer=20,
                      sweep_to_dustpan=25, handover_item_easy=20, pick_laptop=15)  # fmt: skip


# Tasks whose policy draws its points from above the table top (data.crop_lo/hi), with
# the points of the tracked object among the 256 a cpu-preset policy draws at reset
# (16 resets, envs' 2048-point clouds): lift_ball's ball ~2 % of them without the crop,
# ~8 % with it; handover's cube 0.9 points without (0.4 %), ~7.5 with (2.9 %); the
# drawer task's cube 1.0 without, 2.6 with (handover's success with and without the crop:
# 2.5 % and 5.0 % of 200, so its failure lies elsewhere). Not push_box, whose target plate
# lies flat on the table.
ABOVE_TABLE_TASKS = ("lift_ball", "handover_item_easy", "put_item_in_drawer")
# Policy-input crop heights above the table top (m), per task: the ABOVE_TABLE_TASKS from
# 1 cm up to the workspace's top (z 1.50). sweep_to_dustpan
# draws its points from the sweeping layer, 2 mm to 25 cm above the table (the broom's
# handle top is at 19 cm): without it the arms are about 88 % of the points that are not
# background, and the dirt about 1 of the 256; with it (and the task's cloud starting 2 mm
# above the table) ~5.5 of the 256 are on the dirt, 45 on the broom, 136 on the dustpan.
TASK_CROP_HEIGHTS = {
    **dict.fromkeys(ABOVE_TABLE_TASKS, (0.01, 0.75)),
    "sweep_to_dustpan": (0.002, 0.25),
}


def known_tasks() -> tuple[str, ...]:
    from envs_mjx import registry  # MuJoCo import only when a config is built

    return tuple(registry.ALL_TASKS)


def parse_arg(arg: str | None) -> tuple[str, str, str]:
    """``"push_box,paper,continuous"`` -> (task, preset, variant); see the module docstring."""
    arg = DEFAULT_ARG if arg is None or arg == "" else arg
    task, preset, variant = DEFAULT_TASK, DEFAULT_PRESET, DEFAULT_VARIANT
    tasks = known_tasks()
    seen: dict[str, str] = {}
    for token in (t.strip() for t in arg.split(",")):
        if token in tasks:
            kind = "task"
        elif token in MODEL_PRESETS or token in TRAINING_PRESETS:
            kind = "preset"
        elif token in presets.VARIANTS:
            kind = "variant"
        else:
            raise ValueError(
                f"config argument {arg!r}: unknown part {token!r}; tasks {tasks}, presets "
                f"{MODEL_PRESETS + tuple(TRAINING_PRESETS)}, variants {tuple(presets.VARIANTS)}"
            )
        if kind in seen:
            raise ValueError(f"config argument {arg!r} names two {kind}s: {seen[kind]}, {token}")
        seen[kind] = token
    task = seen.get("task", task)
    preset = seen.get("preset", preset)
    variant = seen.get("variant", variant)
    return task, preset, variant


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """The full config of a task / preset / variant (see the module docstring)."""
    task, preset, variant = parse_arg(arg)
    c = train.default_config()
    c.task = task
    model_preset = TRAINING_PRESETS.get(preset, preset)
    c.model = presets.model_config(model_preset, variant)
    c.model.feature_dim = 3  # colours
    num_points = int(c.model.num_points)
    c.data.path = f"data/{task}.zarr" if num_points <= 2048 else f"data/{task}_{num_points}.zarr"
    c.demos = ml_collections.ConfigDict(
        dict(
            generate=True,  # make the store (or finish an interrupted one) when short
            num_episodes=100,
            batch=16,
            seed=0,
            settle_steps=10,
            num_points=max(2048, num_points),  # env cloud size; the trainer subsamples
            # Object sizes (factors on the task's size_keys) of further stores whose
            # demonstrations join data.path's (experiments.train.size_stores); () : none.
            size_scales=(),
        )
    )
    c.eval = ml_collections.ConfigDict(
        dict(
            num_episodes=100,
            max_steps=0,  # 0: the env's episode limit
            replan_every=10,  # env steps executed per predicted chunk
            seed=1,
            which="best",  # checkpoint: best (val loss) | best_success | latest
            ema=True,
            # Episodes of each in-training evaluation (every train.eval_every
            # steps), drawn from another seed than the final evaluation's.
            train_episodes=16,
            sampler="",  # "": the model's (ddpm | ddim)
            num_inference_steps=0,  # 0: the model's
        )
    )
    if task in TASK_CROP_HEIGHTS:
        # The table top is most of the cloud and says nothing about the objects to
        # handle: draw the policy's points from above it (TASK_CROP_HEIGHTS).
        from envs_mjx.scene import TABLE_TOP_Z

        lo, hi = TASK_CROP_HEIGHTS[task]
        c.data.crop_lo = (0.12, -0.60, TABLE_TOP_Z + lo)
        c.data.crop_hi = (0.92, 0.60, TABLE_TOP_Z + hi)
    # > 0: experiments.train sets train.num_steps to this many passes over the training
    # split once the store exists (rounded up); 0 keeps train.num_steps.
    c.train_epochs = 0
    c.run_name = f"{task}_{preset}_{variant}"
    if model_preset == "cpu":
        c.demos.num_episodes = 64
        c.train.update(
            batch_size=32,
            # 2400 steps: 1600 give 43.8 % (14/32), below the 50 % aim; the pose heads'
            # last layer on the arm tokens only makes a CPU step about a third cheaper.
            num_steps=2400,
            learning_rate=1e-3,
            warmup_steps=100,
            log_every=50,
            checkpoint_every=400,
            val_batches=4,
            # 2 cm of noise on the observed hand positions: without it this run's
            # closed-loop success fell as training went on (in-training success of seed 0,
            # 32 episodes, at steps 400..2400: 53/62/38/31/44/34 %) while the validation loss
            # kept falling: the policy extrapolated its own proprio ("copycat"). With it:
            # 72/78/66/84/91/81 % (ppi_jax.augment; docs/training.md).
            proprio_noise=0.02,
        )
        # Keyframes padded by bisecting the largest gaps [the authors' linspace]: the
        # compact model's measured recipe (docs/cpu_form_runs.json).
        c.data.keyframe_padding = "bisect"
        # 64 episodes (one batch; CPU rollout batches stay <= 64, docs/known_issues.md):
        # a 95 % interval of about +-12 points instead of +-16.
        c.eval.update(num_episodes=64, replan_every=8)
    else:
        # Closed-loop success at every checkpoint: keeps a best_success checkpoint.
        c.train.update(num_steps=30_000, checkpoint_every=2_000, eval_every=2_000)
        # The authors' replanning interval of the task (their inference scripts).
        c.eval.replan_every = AUTHORS_REPLAN.get(task, 10)
    if preset == "cpu_long":
        # Same recipe (cosine schedule over the longer run), checkpoints every 2,000 steps.
        c.train.update(num_steps=CPU_LONG_STEPS, checkpoint_every=2_000)
    if preset == "paper_long":
        # The authors' budget: 500 or 1000 epochs at their batch size (about 125k-310k
        # steps of their data); checkpoints and closed-loop checks every 10k steps.
        c.train_epochs = AUTHORS_EPOCHS.get(task, 1000)
        c.train.update(
            batch_size=AUTHORS_BATCH.get(task, 64), checkpoint_every=10_000, eval_every=10_000
        )
    c.lock()
    return c
