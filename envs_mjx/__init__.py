"""envs_mjx: a batched bimanual manipulation benchmark on MuJoCo MJX (pure JAX)."""

from envs_mjx import xla_workarounds

xla_workarounds.apply()  # before any JAX computation: XLA reads its flags once

from envs_mjx.base import State, episode_limit, vmap_env  # noqa: E402
from envs_mjx.registry import ALL_TASKS, load  # noqa: E402
from envs_mjx.rollout import rollout  # noqa: E402

__all__ = ["ALL_TASKS", "State", "episode_limit", "load", "rollout", "vmap_env"]
