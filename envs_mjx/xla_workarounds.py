"""XLA flags that work around known runtime bugs, set before JAX starts its backends.

jax 0.10.x on CPU can deadlock in ``jit(lax.scan(vmap(mjx.step)))``, the shape of every
batched rollout here: all threads wait on futexes and the call never returns, more often
at larger batch (on the 2-core dev machine the first call at batch 256 hung every time).
The hang goes away with XLA's concurrency-optimised CPU scheduler turned off (the HLO
schedule that lets independent thunks run in parallel), or with the process pinned to one
core; the other CPU flags tried did not help (docs/known_issues.md and
``tests/envs_mjx/test_regression_scan_vmap.py`` have the measurements).

`apply()` (called when ``envs_mjx`` is imported) appends that flag to ``XLA_FLAGS`` for
the affected jax versions, unless the user already set it either way, the environment
variable ``ENVS_MJX_KEEP_XLA_FLAGS`` is set, or JAX's backends are already running (then
it warns, since XLA has read its flags already: import ``envs_mjx`` first).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import MutableMapping
from importlib import metadata

FLAG_NAME = "xla_cpu_enable_concurrency_optimized_scheduler"
FLAG = f"--{FLAG_NAME}=false"
OPT_OUT = "ENVS_MJX_KEEP_XLA_FLAGS"
AFFECTED_PREFIXES = ("0.10.",)


def needed(jax_version: str) -> bool:
    """Whether this jax version has the CPU deadlock (and knows the flag)."""
    return jax_version.startswith(AFFECTED_PREFIXES)


def _backends_running() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # private API moved: assume not started
        return False


def apply(environ: MutableMapping[str, str] | None = None, jax_version: str | None = None) -> bool:
    """Appends `FLAG` to ``XLA_FLAGS`` where needed; returns whether it did."""
    environ = os.environ if environ is None else environ
    if environ.get(OPT_OUT):
        return False
    version = metadata.version("jax") if jax_version is None else jax_version
    if not needed(version):
        return False
    flags = environ.get("XLA_FLAGS", "")
    if FLAG_NAME in flags:  # the user chose a value
        return False
    if _backends_running():
        warnings.warn(
            f"JAX's backends started before envs_mjx was imported, so XLA_FLAGS cannot take "
            f"{FLAG} any more (jax {version} can deadlock in batched MJX rollouts on CPU "
            "without it); import envs_mjx before running any JAX computation.",
            stacklevel=2,
        )
        return False
    environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True
