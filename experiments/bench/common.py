"""What the benchmark tools share: one timer, the machine description, JSON and Markdown
output, ``--set`` model-config overrides, and the batched env pieces they time.

Every tool in ``experiments.bench`` imports this module and libraries, never another tool.
"""

from __future__ import annotations

# ruff: noqa: I001  (envs_mjx first: its XLA flags, and mujoco.mjx imported quietly)
import argparse
import json
import math
import os
import platform
import time
from collections.abc import Callable, Iterable, Sequence
from importlib import metadata

import envs_mjx  # noqa: F401
import jax
from mujoco import mjx

from experiments.overrides import parse_value


# ------------------------------------------------------------------------- timing
def time_calls(
    fn: Callable, *args, repeats: int, warmup: int = 0, budget_s: float = math.inf
) -> list[float]:
    """Wall seconds of ``repeats`` calls ``fn(*args)``, each until ``jax.block_until_ready``
    of its result, after ``warmup`` untimed calls.

    Stops early once the timed calls have spent ``budget_s`` (slow cases stay bounded), so
    the list has between 1 and ``repeats`` entries. Callers take the median.
    """
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
        if sum(times) > budget_s:
            break
    return times


def aot_compile(jitted, *args) -> tuple[Callable, float]:
    """``jitted.lower(*args).compile()`` and the seconds it took (lowering included)."""
    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - start


# ---------------------------------------------------------------------- machine
def environment() -> dict:
    """The machine and software versions a measurement ran on (JSON-ready)."""
    device = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": getattr(device, "device_kind", str(device)),
        "num_devices": jax.local_device_count(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "mujoco": metadata.version("mujoco"),
        "python": platform.python_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def environment_line(env: dict) -> str:
    """``# DEVICE xN (BACKEND), C CPU cores (ARCH), jax V, mujoco V[, XLA_FLAGS '...']``."""
    line = (
        f"# {env['device']} x{env['num_devices']} ({env['backend']}), {env['cpu_count']} CPU "
        f"cores ({env['machine']}), jax {env['jax']}, mujoco {env['mujoco']}"
    )
    return line + (f", XLA_FLAGS {env['xla_flags']!r}" if env["xla_flags"] else "")


# ----------------------------------------------------------------------- output
def write_json(path: str, obj: dict) -> None:
    """``obj`` as indented JSON at ``path``."""
    with open(path, "w") as f:
        json.dump(obj, f, indent=2)


def markdown_row(cells: Iterable) -> str:
    """``| a | b |`` of the cells' ``str``."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence] = ()) -> str:
    """Header, rule and rows of a Markdown table; a tool that prints rows as they come
    prints this header alone, then one `markdown_row` per result."""
    lines = [markdown_row(header), "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + [markdown_row(r) for r in rows])


def text_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """Right-aligned plain-text columns of string cells, a dashed rule under the header."""
    lines = [tuple(header), *(tuple(r) for r in rows)]
    widths = [max(len(row[i]) for row in lines) for i in range(len(header))]
    out = ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)


# -------------------------------------------------------------------- overrides
def apply_overrides(cfg, overrides: Iterable[str]) -> None:
    """``["layer_scan_unroll=0", "diffusion.sample_unroll=0", ...]``: set model-config
    fields, dotted keys for nested ones (values parsed as JSON where they parse, else
    kept as strings); unknown keys raise."""
    for item in overrides:
        key, sep, value = item.partition("=")
        *parents, leaf = key.split(".")
        node = cfg
        for name in parents:  # dotted keys reach nested fields: diffusion.sample_unroll=0
            node = node.get(name) if hasattr(node, "get") else None
        if not sep or not hasattr(node, "keys") or leaf not in node:
            valid = sorted(node) if hasattr(node, "keys") else sorted(cfg)
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE with KEY one of {valid}")
        node[leaf] = parse_value(value)


def add_override_flag(parser: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeatable), read by :func:`apply_overrides`."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="model-config override, e.g. --set layer_scan_unroll=1 (repeatable)",
    )


# ------------------------------------------------------------------------- envs
def default_task() -> str:
    """The benchmarks' scene: lift_tray where it is registered, else lift_ball."""
    from envs_mjx import registry

    return "lift_tray" if "lift_tray" in registry.ALL_TASKS else "lift_ball"


def reset_states(env, key: jax.Array, batch: int):
    """(B,) batched reset states of ``env`` from ``key`` (``episode_keys``), computed once
    outside any timed region."""
    from envs_mjx.rollout import episode_keys

    return jax.block_until_ready(jax.jit(jax.vmap(env.reset))(episode_keys(key, batch)))


def physics_scan(model: mjx.Model, steps: int) -> Callable:
    """``run(data) -> data``: ``steps`` steps of ``vmap(mjx.step)`` over a (B,) batch, a scan
    (controls, mocap targets and weld switches held as they are)."""
    batched_step = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(data):
        return jax.lax.scan(lambda d, _: (batched_step(model, d), None), data, length=steps)[0]

    return run
