"""Task registry: ``ALL_TASKS`` and ``load(name, config=None, **overrides)``."""

from __future__ import annotations

import importlib

import ml_collections

from envs_mjx import base

# Registered task name -> module under envs_mjx.tasks exporting TASK (a base.TaskDef).
_TASK_MODULES = {
    "lift_ball": "envs_mjx.tasks.lift_ball",
    "push_box": "envs_mjx.tasks.push_box",
    "lift_tray": "envs_mjx.tasks.lift_tray",
    "put_item_in_drawer": "envs_mjx.tasks.put_item_in_drawer",
    "pick_laptop": "envs_mjx.tasks.pick_laptop",
    "handover_item_easy": "envs_mjx.tasks.handover_item_easy",
    "sweep_to_dustpan": "envs_mjx.tasks.sweep_to_dustpan",
}
ALL_TASKS: tuple[str, ...] = tuple(_TASK_MODULES)


def task_def(name: str) -> base.TaskDef:
    """The TaskDef of a registered task (ValueError listing ALL_TASKS otherwise)."""
    if name not in _TASK_MODULES:
        raise ValueError(f"unknown task {name!r}; registered tasks: {', '.join(ALL_TASKS)}")
    return importlib.import_module(_TASK_MODULES[name]).TASK


def default_config(name: str) -> ml_collections.ConfigDict:
    """The task's default env config (a fresh, unlocked copy)."""
    return task_def(name).default_config()


def load(
    name: str, config: ml_collections.ConfigDict | dict | None = None, **overrides
) -> base.Env:
    """Builds the env of task ``name``.

    Args:
      name: one of ALL_TASKS.
      config: full or partial config; keys must exist in the task's default config.
      **overrides: further top-level config values, applied after ``config``.

    Raises:
      ValueError: unknown task or unknown config key.
    """
    task = task_def(name)
    merged = task.default_config()
    for source in (dict(config or {}), overrides):
        for key, value in source.items():
            if key not in merged:
                raise ValueError(
                    f"unknown config key {key!r} for task {name!r}; valid keys: "
                    f"{', '.join(sorted(merged.keys()))}"
                )
            merged[key] = value
    return base.make_env(task, merged)
