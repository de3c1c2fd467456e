"""Shared test settings: CPU only, float32, deterministic, one compilation cache."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Before any test module runs JAX: envs_mjx sets its XLA workaround on import.
import envs_mjx  # noqa: E402, F401


def pytest_configure(config):
    """Every test process (both xdist workers, the training and CLI subprocesses they
    start, the notebook kernels) shares one persistent JAX compilation cache in pytest's
    cache directory, so a program that several test files compile (a task's env, the
    tiny model's train step, the small programs of eager operations) compiles once per
    run. The cache keeps every program, however fast it compiled: a suite of tiny models
    compiles thousands of programs of well under a second each. The settings go into
    the environment too, where subprocesses read them. ``$JAX_COMPILATION_CACHE_DIR``
    wins when set; ``pytest -p no:cacheprovider`` runs without a cache."""
    cache = getattr(config, "cache", None)
    if cache is None:
        return
    import jax

    directory = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(
        cache.mkdir("jax-compilation-cache")
    )
    os.environ["JAX_COMPILATION_CACHE_DIR"] = directory
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )
