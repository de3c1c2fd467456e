"""Fixtures of the experiments' tests."""

import jax
import numpy as np
import pytest

from experiments.configs import ppi
from ppi_jax import checkpoint, data, presets
from ppi_jax import policy as policy_lib


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A tiny run directory with random weights over a synthetic store."""
    root = tmp_path_factory.mktemp("tiny_run")
    store = str(root / "store.zarr")
    data.write_synthetic_store(store, num_episodes=5, episode_len=16, num_points=48, seed=1)
    c = ppi.get_config("lift_ball,cpu")
    c.model = presets.model_config("tiny", c.model.variant)
    c.data.path, c.data.crop_lo, c.data.crop_hi, c.data.pad_to = store, (), (), 0
    workdir = root / "run"
    workdir.mkdir()
    (workdir / "config.json").write_text(c.to_json(sort_keys=True))
    ds = data.load_dataset(store, c.model, c.data, int(c.seed))
    policy_lib.save_policy_spec(str(workdir), c.model, ds.normalizer)
    pol = policy_lib.make_policy(c.model, ds.normalizer)
    params = jax.jit(pol.init)(jax.random.PRNGKey(0), policy_lib.example_batch(c.model, 1))
    manager = checkpoint.make_manager(str(workdir), async_save=False)
    checkpoint.save(manager, 1, params, {"unused": np.zeros(1)}, params, {"val_loss": 1.0})
    manager.wait_until_finished()
    manager.close()
    return str(workdir), ds
