"""Closed-loop evaluation throughput (episodes per minute) of PPI policies on one envs_mjx task.

    python -m experiments.bench.eval                                   # paper + simple (GPU)
    python -m experiments.bench.eval --presets paper --batch_size 128 --num_episodes 1024 \\
        --dtype bfloat16 --attention cudnn --out bench_eval_h100.json  # the target run
    python -m experiments.bench.eval --presets cpu,simple --batch_size 4 --num_episodes 8  # CPU

Per preset (name: sampler, denoising steps, env steps per policy call):

* ``paper``: DDIM 20, replan every 10 (full PPI, the paper-size model);
* ``simple``: DDIM 5, replan every 10 (Simple PPI);
* ``cpu``: the trainer's CPU-demo model, DDIM 10, replan every 10.

The model is the one the trainer builds for ``TASK,PRESET`` (experiments/configs/ppi.py:
colour features, one-hot language) with randomly initialised parameters and a
normaliser fitted to the reset point clouds of the benchmark's episodes: success is
irrelevant here, only speed. No checkpoint is read. The env is the one
``experiments.bridge.make_env`` would build for such a run (the cloud size the model needs).

End to end: ``--num_episodes`` episodes of ``--max_steps`` steps (default: the task's
episode limit) through ``experiments.bridge.evaluate_policy``, the code path of
``python -m experiments.evaluate``: ``envs_mjx.rollout.rollout_episodes`` with the PPI
policy adapter (``experiments.bridge.adapter``), one jitted program for reset, every
policy call and every env step of ``--batch_size`` episodes, the per-step
ground-truth log and the host-side scoring included. One batch is run first to
compile; its time minus a steady batch's is the compile time (XLA's own compile
time, from ``jax.monitoring``, is reported beside it). The wall time of the
``--num_episodes`` episodes after that gives episodes/minute and the extrapolated
minutes for 1,000 episodes (the target: 1,000 episodes of one task with
the paper preset in under 10 minutes on one H100).

Shares of the time are NOT measured inside the rollout (it is one fused program);
they come from separately jitted components, each ``vmap``-ed over the same batch
size and called as many times as one episode calls it, from the reset states of
the benchmark's episodes:

* physics: ``env.substeps`` ``mjx.step`` calls per control step (the physics part of
  ``env.step``), once per executed env step;
* rendering: the ray-cast point-cloud observation (4 cameras, ``camera.point_cloud``,
  plus proprioception), once at reset and once before each policy call (the
  rollout renders the cloud only when the policy reads it, ``envs_mjx.rollout``);
* policy: the adapter's ``act`` (point subsampling + ``policy.sample``), once per
  policy call, ``ceil(max_steps / replan_every)`` calls;
* env.step: the whole control step (physics + rendering + grasp / contact / success
  logic) for a cross-check; "env logic" = env.step - physics - rendering.

A share is the component's time for one batch of episodes over the end-to-end time
of one batch; the report prints the sum of the components beside the measured
end-to-end time (the rest is reset, tallies, logging, host scoring and what
fusion saves or costs). ``envs_mjx.base.Env`` exposes only the whole ``step``, so
physics and rendering are rebuilt here from the env's public pieces (``mjx_model``,
``cameras``, ``config``, ``scene``): the same calls as its ``step`` makes, not the
same function object. Each component is compiled ahead of time (its compile time
reported apart), run once to warm up, then timed as the median of ``--repeats`` runs.
A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from collections.abc import Callable

import jax
import numpy as np

from experiments import bridge
from experiments.bench import common
from experiments.configs import ppi as ppi_configs
from ppi_jax import normalize, observation
from ppi_jax import policy as policy_lib

# preset: (sampler, denoising steps, env steps executed per policy call)
PRESETS = {
    "paper": ("ddim", 20, 10),
    "simple": ("ddim", 5, 10),
    "cpu": ("ddim", 10, 10),
}
TARGET_EPISODES, TARGET_MINUTES = 1000, 10.0  # paper preset, one H100
CPU_BATCH, ACCELERATOR_BATCH = bridge.DEFAULT_BATCH_SIZE, 64


class XlaCompileClock:
    """Sums XLA backend compile durations reported through ``jax.monitoring``."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.seconds = 0.0

    def __call__(self, event: str, duration: float, **kwargs) -> None:
        if event == self.EVENT:
            self.seconds += duration

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)


# --------------------------------------------------------------------- the pieces
def preset_config(task: str, preset: str, dtype: str, attention: str):
    """The trainer's config of ``TASK,PRESET`` with the benchmark's dtype / attention."""
    config = ppi_configs.get_config(f"{task},{preset}")
    config.model.dtype = dtype
    config.model.attention_implementation = "cudnn" if attention == "cudnn" else ""
    return config


def env_components(env) -> tuple[Callable, Callable]:
    """Physics and rendering of ONE env's control step, as ``env.step`` runs them.

    ``envs_mjx.base.Env`` exposes only the whole ``step``; these are rebuilt from its
    public pieces with the calls ``step`` makes:

    * ``physics(data) -> data``: ``env.substeps`` ``mjx.step`` calls on ``env.mjx_model``
      (arms holding their mocap targets; the step's target interpolation and grasp
      welds cost the same and are left out);
    * ``render(data, key) -> obs``: the observation dict of ``env.step`` (ray-cast
      point cloud of ``env.cameras`` sampled to ``config.num_points``, proprioception,
      joint positions and velocities).
    """
    from mujoco import mjx

    from envs_mjx import base, camera

    model, si, config = env.mjx_model, env.scene, env.config
    origins, dirs = camera.stack_rays(env.cameras)
    crop_lo, crop_hi = tuple(config.crop_lo), tuple(config.crop_hi)

    def physics(data):
        return jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, length=env.substeps)[0]

    def render(data, key):
        cloud = camera.point_cloud(
            model, data, origins, dirs, key, num_points=config.num_points,
            crop_lo=crop_lo, crop_hi=crop_hi, geom_segment=si.geom_segment,
        )  # fmt: skip
        return {
            "points": cloud["points"],
            "colors": cloud["colors"],
            "segment": cloud["segment"],
            "proprio": base.proprio(si, data),
            "joint_pos": data.qpos[si.arm_qpos_adr.reshape(-1)],
            "joint_vel": data.qvel[si.arm_dof_adr.reshape(-1)],
        }

    return physics, render


def check_render_matches(render: Callable, states) -> None:
    """Raises if ``render`` does not give the shapes and dtypes of the env's own obs."""
    one = jax.tree.map(lambda x: x[0], states)
    mine = jax.eval_shape(render, one.data, jax.random.PRNGKey(0))
    theirs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), one.obs)
    if mine != theirs:
        raise RuntimeError(f"rendering component gives {mine}, env.step's obs is {theirs}")


def fitted_normalizer(cfg, states, crop) -> normalize.Normalizer:
    """``normalize.fit`` on the (cropped) reset clouds and hand positions of ``states``."""
    points = np.asarray(states.obs["points"]).reshape(-1, 3)
    colors = np.asarray(bridge.adapter.quantise_colors(states.obs["colors"])).reshape(-1, 3)
    if crop is not None:
        keep = observation.crop_mask(points, crop, xp=np)
        if keep.any():
            points, colors = points[keep], colors[keep]
    hands = np.asarray(states.obs["proprio"])[..., :3].reshape(-1, 3)
    if colors.shape[-1] != cfg.feature_dim:
        return policy_lib.default_normalizer(cfg)  # features are not colours: identity
    return normalize.fit(np.concatenate([points, hands]), colors)


def episode_counts(env, max_steps: int, replan_every: int) -> dict:
    """Calls one rollout episode makes (``envs_mjx.rollout`` runs whole periods and,
    with its default ``cloud="replan"``, renders at reset and before each policy call)."""
    executed = min(replan_every, max_steps)
    policy_calls = math.ceil(max_steps / executed)
    env_steps = policy_calls * executed  # overrun steps of the last period are computed
    lazy = getattr(env, "step_without_cloud", None) is not None
    return {
        "env_steps": env_steps,
        "physics_steps": env_steps * int(getattr(env, "substeps", 1)),
        "observations": 1 + policy_calls if lazy else env_steps,
        "policy_calls": policy_calls,
    }


def compile_env_components(env, states) -> dict:
    """Batched physics, rendering and ``env.step`` compiled for ``states``' batch.

    Returns name -> (compiled function, compile seconds).
    """
    physics, render = env_components(env)
    check_render_matches(render, states)
    keys = jax.random.split(jax.random.PRNGKey(0), int(states.reward.shape[0]))
    return {
        "physics": common.aot_compile(jax.jit(jax.vmap(physics)), states.data),
        "rendering": common.aot_compile(jax.jit(jax.vmap(render)), states.data, keys),
        "env_step": common.aot_compile(jax.jit(jax.vmap(env.step)), states, states.obs["proprio"]),
    }


def time_components(
    compiled_env: dict, rollout_policy, params, states, counts: dict, repeats: int, seed: int
) -> dict:
    """Seconds per batch of episodes of each component (see the module docstring).

    ``compiled_env``: :func:`compile_env_components` of ``states``.
    """
    batch = int(states.reward.shape[0])
    key = jax.random.PRNGKey(seed + 1)
    render_keys = [jax.random.split(jax.random.fold_in(key, i), batch)
                   for i in range(counts["observations"])]  # fmt: skip
    act_keys = [jax.random.split(jax.random.fold_in(key, 100_000 + i), batch)
                for i in range(counts["policy_calls"])]  # fmt: skip
    carries = jax.jit(jax.vmap(rollout_policy.init, in_axes=(None, 0, 0)))(
        params, states, jax.random.split(jax.random.fold_in(key, 10**6), batch)
    )
    hold = states.obs["proprio"]  # (B, 2, 8): hands stay where they are
    act = jax.vmap(rollout_policy.act, in_axes=(None, 0, 0, 0))
    policy = common.aot_compile(jax.jit(act), params, states, carries, act_keys[0])
    compiled = {**compiled_env, "policy": policy}
    step_physics, step_render, step_policy, step_env = (
        compiled[name][0] for name in ("physics", "rendering", "policy", "env_step")
    )

    def run_physics():
        data = states.data
        for _ in range(counts["env_steps"]):
            data = step_physics(data)
        return data

    def run_render():  # independent calls: block on all of them
        return [step_render(states.data, k) for k in render_keys]

    def run_policy():
        return [step_policy(params, states, carries, k) for k in act_keys]

    def run_env():
        state = states
        for _ in range(counts["env_steps"]):
            state = step_env(state, hold)
        return state

    out = {}
    for name, run, calls in (
        ("physics", run_physics, counts["env_steps"]),
        ("rendering", run_render, counts["observations"]),
        ("policy", run_policy, counts["policy_calls"]),
        ("env_step", run_env, counts["env_steps"]),
    ):
        seconds = statistics.median(common.time_calls(run, repeats=repeats, warmup=1))
        out[name] = {"seconds": seconds, "calls": calls, "compile_s": compiled[name][1]}
    return out


# ----------------------------------------------------------------------- a preset
def bench_preset(preset: str, args, envs: dict) -> dict:
    """Sets up one preset, times its components and its end-to-end evaluation."""
    sampler, steps, replan_every = PRESETS[preset]
    replan_every = args.replan_every or replan_every
    config = preset_config(args.task, preset, args.dtype, args.attention)
    cfg = config.model
    batch = min(args.batch_size, args.num_episodes)
    # Presets with the same cloud size share the env, its reset states and its
    # compiled components (their compile times are reported again in each row).
    env_key = (args.task, int(config.demos.num_points), config.data.path, batch)
    if env_key not in envs:
        env = bridge.make_env(args.task, run_config=config)
        states = common.reset_states(env, jax.random.PRNGKey(args.seed), batch)
        envs[env_key] = (env, states, compile_env_components(env, states))
    env, states, compiled_env = envs[env_key]
    max_steps = args.max_steps or int(env.max_episode_steps)
    counts = episode_counts(env, max_steps, replan_every)

    from ppi_jax.data import input_crop

    crop = input_crop(config.data)
    normalizer = fitted_normalizer(cfg, states, crop)
    pol = policy_lib.make_policy(cfg, normalizer)
    example = policy_lib.example_batch(cfg, 1, jax.random.PRNGKey(1), with_targets=False)
    params = jax.jit(pol.init)(jax.random.PRNGKey(args.seed), example)
    num_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    rollout_policy, params = bridge.ppi_policy(
        "", env, config, sampler=sampler, steps=steps, loaded=(pol, params)
    )

    components = time_components(
        compiled_env, rollout_policy, params, states, counts, args.repeats, args.seed
    )

    def evaluate_episodes(num_episodes: int) -> dict:
        return bridge.evaluate_policy(
            env, rollout_policy, params, num_episodes=num_episodes, max_steps=max_steps,
            replan_every=replan_every, seed=args.seed, batch_size=batch,
        )  # fmt: skip

    with XlaCompileClock() as clock:
        first_batch_s = evaluate_episodes(batch)["wall_s"]  # compiles
    result = evaluate_episodes(args.num_episodes)
    wall_s = result["wall_s"]
    num_batches = math.ceil(args.num_episodes / batch)
    batch_s = wall_s / num_batches  # a short last batch is padded: every batch is full
    episodes_per_min = 60.0 * args.num_episodes / wall_s
    compile_s = max(first_batch_s - batch_s, 0.0)
    for part in components.values():
        part["share"] = part["seconds"] / batch_s
    physics, rendering, policy = (components[n]["seconds"] for n in ("physics", "rendering",
                                                                    "policy"))  # fmt: skip
    components_s = physics + rendering + policy
    minutes_1000 = TARGET_EPISODES / episodes_per_min
    return {
        "preset": preset,
        "task": args.task,
        "sampler": sampler,
        "denoising_steps": steps,
        "replan_every": replan_every,
        "batch_size": batch,
        "num_episodes": args.num_episodes,
        "num_batches": num_batches,
        "max_steps": max_steps,
        "per_episode": counts,
        "params": num_params,
        "dtype": cfg.dtype,
        "attention": cfg.attention_implementation or "xla",
        "model_num_points": int(cfg.num_points),
        "env_num_points": int(env.config.num_points),
        "compile_s": compile_s,
        "xla_compile_s": clock.seconds,
        "first_batch_s": first_batch_s,
        "wall_s": wall_s,
        "batch_s": batch_s,
        "episodes_per_min": episodes_per_min,
        "minutes_per_1000_episodes": minutes_1000,
        "minutes_per_1000_episodes_with_compile": minutes_1000 + compile_s / 60.0,
        "success_rate": result["summary"]["success_rate"],  # random weights: meaningless
        "components": components,
        "components_s": components_s,
        "components_over_end_to_end": components_s / batch_s,
        "env_logic_s": components["env_step"]["seconds"] - physics - rendering,
        "shares_note": "shares = separately timed, jitted, batched components (same batch, "
        "same number of calls as one episode) / end-to-end time per batch; not measured "
        "inside the fused rollout",
    }


# ------------------------------------------------------------------------ reports
def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def format_table(rows: list[dict]) -> str:
    """One aligned text row per preset: throughput and the component shares."""
    header = ("preset", "sampler", "batch", "episodes", "steps", "compile s", "wall s",
              "episodes/min", "min/1000 ep", "physics", "render", "policy", "env logic",
              "sum/e2e")  # fmt: skip
    lines = []
    for r in rows:
        c = r["components"]
        lines.append((
            r["preset"], f"{r['sampler']} {r['denoising_steps']} / {r['replan_every']}",
            str(r["batch_size"]), str(r["num_episodes"]), str(r["max_steps"]),
            f"{r['compile_s']:.1f}", f"{r['wall_s']:.1f}", f"{r['episodes_per_min']:.2f}",
            f"{r['minutes_per_1000_episodes']:.1f}", _pct(c["physics"]["share"]),
            _pct(c["rendering"]["share"]), _pct(c["policy"]["share"]),
            _pct(r["env_logic_s"] / r["batch_s"]), f"{r['components_over_end_to_end']:.2f}",
        ))  # fmt: skip
    return common.text_table(header, lines)


def format_components(r: dict) -> str:
    c = r["components"]
    n = r["per_episode"]
    return (
        f"{r['preset']}: per batch of {r['batch_size']} episodes (component timings, not "
        f"measured inside the rollout): physics {c['physics']['seconds']:.3f} s "
        f"({n['physics_steps']} mjx.step in {n['env_steps']} calls) + rendering "
        f"{c['rendering']['seconds']:.3f} s ({n['observations']} calls) + policy "
        f"{c['policy']['seconds']:.3f} s ({n['policy_calls']} calls) = "
        f"{r['components_s']:.3f} s vs {r['batch_s']:.3f} s measured end to end "
        f"({r['components_over_end_to_end']:.2f}x); env.step alone "
        f"{c['env_step']['seconds']:.3f} s (env logic {r['env_logic_s']:+.3f} s)"
    )


def target_line(r: dict, env: dict) -> str:
    """The extrapolation to 1,000 episodes; the target verdict for the paper preset."""
    minutes = r["minutes_per_1000_episodes"]
    line = (
        f"{r['preset']}: {TARGET_EPISODES} episodes would take {minutes:.1f} min "
        f"({r['minutes_per_1000_episodes_with_compile']:.1f} with compile) at batch "
        f"{r['batch_size']} on {env['device']} ({env['backend']})"
    )
    if r["preset"] == "paper":
        verdict = "under" if minutes < TARGET_MINUTES else "over"
        line += f": {verdict} the target of {TARGET_MINUTES:.0f} min (on one H100)"
    return line


# --------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench.eval", description=__doc__.split("\n\n")[0]
    )
    add = parser.add_argument
    add("--task", default=None, help="default: lift_tray if registered, else lift_ball")
    add("--presets", default=None,
        help=f"comma-separated from {','.join(PRESETS)} (default paper,simple; on a CPU "
        "cpu,simple)")  # fmt: skip
    add("--batch_size", type=int, default=None,
        help=f"episodes per jitted rollout (default {ACCELERATOR_BATCH}; on a CPU "
        f"{CPU_BATCH})")  # fmt: skip
    add("--num_episodes", type=int, default=None,
        help="timed episodes after the compile batch (default 4 batches)")  # fmt: skip
    add("--max_steps", type=int, default=None,
        help="env steps per episode (default: the task's episode limit)")  # fmt: skip
    add("--replan_every", type=int, default=None,
        help="env steps per policy call (default: the preset's, 10)")  # fmt: skip
    add("--dtype", default="float32", choices=("float32", "bfloat16"))
    add("--attention", default="xla", choices=("xla", "cudnn"),
        help="jax.nn.dot_product_attention kernel; cudnn needs bfloat16")  # fmt: skip
    add("--repeats", type=int, default=3,
        help="timed runs per component (median); one run = one batch's calls")  # fmt: skip
    add("--seed", type=int, default=0)
    add("--out", default="bench_eval.json", help="JSON results")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    on_cpu = jax.default_backend() == "cpu"
    args.task = args.task or common.default_task()
    presets = (args.presets or ("cpu,simple" if on_cpu else "paper,simple")).split(",")
    presets = [p.strip() for p in presets if p.strip()]
    unknown = [p for p in presets if p not in PRESETS]
    if unknown or not presets:
        raise SystemExit(f"unknown presets {unknown}; valid: {list(PRESETS)}")
    if args.batch_size is None:
        args.batch_size = CPU_BATCH if on_cpu else ACCELERATOR_BATCH
    if args.num_episodes is None:
        args.num_episodes = 4 * args.batch_size
    for name in ("batch_size", "num_episodes", "max_steps", "replan_every", "repeats"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise SystemExit(f"--{name} must be >= 1, got {value}")
    if args.attention == "cudnn" and args.dtype != "bfloat16":
        raise SystemExit("--attention cudnn needs --dtype bfloat16")
    env_info = common.environment()
    print(f"{common.environment_line(env_info)}; task {args.task}, {args.dtype}, "
          f"{args.attention} attention", flush=True)  # fmt: skip
    rows, envs = [], {}
    for preset in presets:
        rows.append(bench_preset(preset, args, envs))
        print(format_components(rows[-1]), flush=True)
    print()
    print(format_table(rows))
    print("shares = separately timed jitted components (physics, rendering, policy, at the "
          "same batch and calls per episode) / measured end-to-end time per batch")  # fmt: skip
    for r in rows:
        print(target_line(r, env_info))
    results = {"environment": env_info, "args": vars(args), "rows": rows}
    common.write_json(args.out, results)
    print(f"# wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
