"""Attention maps of a PPI policy for one observation, as a PNG.

    python -m experiments.attention_maps --workdir runs/lift_ball_cpu_ppi
    python -m experiments.attention_maps --workdir runs/lift_ball_cpu_ppi --task lift_ball \\
        --seed 3 --step 0 --out runs/lift_ball_cpu_ppi/attention.png
    python -m experiments.attention_maps --preset cpu --random_init --out attention.png

Loads the policy of ``--workdir`` (``ppi_jax.policy.load_policy``), or with
``--random_init`` freshly initialises the model the trainer would train for
``--task``/``--preset``/``--variant`` (``experiments/configs/ppi.py``; its
normaliser fitted to the observation), resets the task env with ``--seed``
(``experiments.bridge.make_env``) and builds the policy input the way the
closed-loop evaluation does (``experiments.bridge.adapter``). The policy then
samples its keyposes / actions once, these are noised to denoising step
``--step`` and the denoiser runs once more with its attention weights recorded
(``ppi_jax.attention_maps``); with ``--from_noise`` the noisy poses are pure
Gaussian noise instead, the sampler's first step (``--step`` defaults to the
last diffusion step then). The figure (default ``W/attention.png``) has one
panel per token group (pointflow, keypose left/right, continuous left/right,
those the variant has): the scene tokens coloured by the group's attention,
averaged over heads, the group's tokens and the stage layers, over the full
cloud in grey.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

import jax
import numpy as np

DEFAULT_TASK = "lift_ball"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", default="", help="training run directory (the policy)")
    parser.add_argument("--task", default=None, help="env task (default: the run's or lift_ball)")
    parser.add_argument("--seed", type=int, default=0, help="env reset / sampling seed")
    parser.add_argument("--out", default="", help="PNG path (default: WORKDIR/attention.png)")
    parser.add_argument("--step", type=int, default=None, help="denoising step of the maps")
    parser.add_argument(
        "--from_noise", action="store_true", help="pure-noise poses instead of the policy's sample"
    )
    parser.add_argument("--which", default="best", help="checkpoint: best | latest | a step")
    parser.add_argument("--view", choices=("3d", "top"), default="3d")
    parser.add_argument(
        "--random_init", action="store_true", help="an untrained model instead of a checkpoint"
    )
    parser.add_argument("--preset", default="cpu", help="model preset of --random_init")
    parser.add_argument("--variant", default="ppi", help="model variant of --random_init")
    return parser


def random_init_config(task: str, preset: str, variant: str):
    """The training config of ``--random_init`` (what ``experiments.train`` would train)."""
    from experiments.configs import ppi

    return ppi.get_config(f"{task},{preset},{variant}")


def observe(env, cfg, run_config, key) -> dict:
    """The policy input at the env's reset: a batch of one (``bridge.adapter``)."""
    from experiments import bridge
    from ppi_jax import observation
    from ppi_jax.data import input_crop

    crop = input_crop(run_config.data) if run_config is not None and "data" in run_config else None

    @jax.jit
    def reset_and_observe(key):
        reset_key, query_key, obs_key = jax.random.split(key, 3)
        state = env.reset(reset_key)
        queries = observation.first_frame_queries(
            query_key, state.obs, env.tracked_object, int(cfg.num_query)
        )
        return bridge.adapter.observation(state, queries, cfg, obs_key, crop)

    return reset_and_observe(key)


def random_policy(cfg, obs: dict, key):
    """An initialised policy whose normaliser is fitted to ``obs``; returns (policy, params)."""
    from ppi_jax import normalize
    from ppi_jax import policy as policy_lib

    positions = np.concatenate([np.asarray(obs["points"][0]), np.asarray(obs["proprio"][0, :, :3])])
    nrm = normalize.fit(positions, np.asarray(obs["features"][0]))
    policy = policy_lib.make_policy(cfg, nrm)
    return policy, jax.jit(policy.init)(key, obs)


def run(args, log=print) -> tuple[str, dict]:
    """Writes the figure of ``args`` (``build_parser``); returns (its path, the maps)."""
    from experiments import bridge
    from ppi_jax import attention_maps as maps
    from ppi_jax import policy as policy_lib

    if not args.workdir and not args.random_init:
        raise ValueError("give --workdir (a training run) or --random_init")
    if not args.out and not args.workdir:
        raise ValueError("--random_init without --workdir needs --out")
    run_config = bridge.load_run_config(args.workdir) if args.workdir else None
    task = args.task or (run_config.get("task") if run_config is not None else None)
    task = task or DEFAULT_TASK
    if args.random_init:
        run_config = random_init_config(task, args.preset, args.variant)
        cfg = run_config.model
    else:
        policy, params = policy_lib.load_policy(args.workdir, which=args.which)
        cfg = policy.config
    key = jax.random.PRNGKey(args.seed)
    obs_key, init_key, sample_key, noise_key = jax.random.split(key, 4)
    env = bridge.make_env(task, run_config=run_config)
    obs = observe(env, cfg, run_config, obs_key)
    if args.random_init:
        policy, params = random_policy(cfg, obs, init_key)
    clean = None
    if not args.from_noise:
        clean = jax.jit(policy.sample)(params, obs, sample_key)
    result = jax.jit(functools.partial(maps.attention_maps, policy, step=args.step))(
        params, obs, noise_key, clean=clean
    )
    out = args.out or os.path.join(args.workdir, "attention.png")
    if os.path.dirname(out):
        os.makedirs(os.path.dirname(out), exist_ok=True)
    source = "random init" if args.random_init else os.path.basename(os.path.abspath(args.workdir))
    step = int(result["step"][0])
    title = f"{task}, {source}: attention over the scene tokens, denoising step {step}"
    maps.plot_attention_maps(result, out, view=args.view, title=title)
    for group in (g for g in maps.GROUPS if g in result["scene_share"]):
        share = result["scene_share"][group]
        top = int(np.argmax(np.asarray(result["weights"][group][0])))
        log(f"{group:>16}: {100 * float(share[0]):5.1f} % on the scene, top token {top}")
    log(f"wrote {out}")
    return out, result


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
