"""envs_mjx: a batched bimanual manipulation benchmark on MuJoCo MJX (pure JAX)."""

from envs_mjx.base import State, episode_limit, vmap_env
from envs_mjx.registry import ALL_TASKS, load
from envs_mjx.rollout import rollout

__all__ = ["ALL_TASKS", "State", "episode_limit", "load", "rollout", "vmap_env"]
