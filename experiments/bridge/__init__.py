"""The bridge between the benchmark (envs_mjx) and the policy (ppi_jax).

- :mod:`~experiments.bridge.adapter`: an env state -> the policy's observation (the
  observation contract of ``ppi_jax.observation``), the policy's chunk -> env actions,
  wrapped as an ``envs_mjx.rollout`` policy;
- :mod:`~experiments.bridge.harness`: the env a run was trained in, its policy as a
  rollout policy, closed-loop episodes in jitted batches and their scores;
- :mod:`~experiments.bridge.videos`: episode videos with the predicted interfaces drawn;
- :mod:`~experiments.bridge.traces`: per-step traces of episodes (lift, holds, grippers).

The CLIs (``experiments.train``, ``evaluate``, ``sweep``, ...), the benchmarks and the
notebooks use these names::

    from experiments import bridge

    env = bridge.make_env("lift_ball", run_config=bridge.load_run_config(workdir))
    policy, params = bridge.ppi_policy(workdir, env, bridge.load_run_config(workdir))
    out = bridge.evaluate_policy(env, policy, params, num_episodes=64, max_steps=80,
                                 replan_every=10)
    out["summary"]["success_rate"]
"""

from experiments.bridge import adapter, traces
from experiments.bridge.harness import (
    DEFAULT_BATCH_SIZE,
    DEFAULT_REPLAN_EVERY,
    DEFAULT_SETTLE_STEPS,
    DEFAULT_VARIANT,
    default_batch_size,
    evaluate_policy,
    load_ppi_policy,
    load_run_config,
    make_env,
    ppi_policy,
    require_run_config,
    rollout_policy,
    score_episodes,
)
from experiments.bridge.videos import (
    DEFAULT_VIDEO_SIZE,
    episode_recordings,
    recording_step_log,
    write_videos,
)

__all__ = [
    "DEFAULT_BATCH_SIZE",
    "DEFAULT_REPLAN_EVERY",
    "DEFAULT_SETTLE_STEPS",
    "DEFAULT_VARIANT",
    "DEFAULT_VIDEO_SIZE",
    "adapter",
    "default_batch_size",
    "episode_recordings",
    "evaluate_policy",
    "load_ppi_policy",
    "load_run_config",
    "make_env",
    "ppi_policy",
    "require_run_config",
    "rollout_policy",
    "recording_step_log",
    "score_episodes",
    "traces",
    "write_videos",
]
