"""Shared test settings: CPU only, float32, deterministic."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Before any test module runs JAX: envs_mjx sets its XLA workaround on import.
import envs_mjx  # noqa: E402, F401
