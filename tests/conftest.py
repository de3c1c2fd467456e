"""Shared test settings: CPU only, float32, deterministic, one compilation cache."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Before any test module runs JAX: envs_mjx sets its XLA workaround on import.
import envs_mjx  # noqa: E402, F401


def pytest_configure(config):
    """Every test process (both xdist workers, and the notebook kernels) shares one
    persistent JAX compilation cache in pytest's cache directory, so a program that
    several test files compile (a task's env, the tiny model's train step) compiles
    once per run. ``$JAX_COMPILATION_CACHE_DIR`` wins when set; ``pytest -p
    no:cacheprovider`` runs without a cache."""
    cache = getattr(config, "cache", None)
    if cache is None or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", str(cache.mkdir("jax-compilation-cache")))
