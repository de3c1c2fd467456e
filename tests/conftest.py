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


# The longest test files (most of their time is XLA compiling), started first: the two
# xdist workers take files in collection order (``--dist loadfile``), and a long file
# started last would run alone on one core at the end.
LONG_FILES = (
    "tests/ppi_jax/test_model.py",
    "tests/notebooks/test_notebooks.py",
    "tests/ppi_jax/test_train.py",
    "tests/experiments/test_train_smoke.py",
    "tests/envs_mjx/test_rollout_cloud.py",
    "tests/ppi_jax/test_reliability.py",
    "tests/ppi_jax/test_model_forms.py",
    "tests/envs_mjx/test_scene.py",
    "tests/envs_mjx/test_tasks.py",
    "tests/ppi_jax/test_attention_maps.py",
)


def pytest_collection_modifyitems(items):
    """Moves the tests of ``LONG_FILES`` to the front, in that order; the rest keep theirs."""
    rank = {name: i for i, name in enumerate(LONG_FILES)}

    def key(item):
        path = item.nodeid.split("::", 1)[0]
        return rank.get(path, len(LONG_FILES))

    items.sort(key=key)  # stable: the order within each file and among the rest stays
