"""The parity check against the authors' PyTorch code (``experiments.parity``).

The comparison itself needs torch and a checkout of github.com/OpenRobotLab/PPI,
neither of which is a dependency: set ``PPI_AUTHORS=/path/to/PPI`` (and install torch)
to run it; otherwise it is reported as skipped. The weight mapping's bookkeeping is
checked always.
"""

import importlib.util
import os

import jax
import numpy as np
import pytest

from experiments import parity, parity_weights
from ppi_jax import policy as policy_lib
from ppi_jax.model import PPIDenoiser

AUTHORS = os.environ.get("PPI_AUTHORS", "")
HAVE_TORCH = importlib.util.find_spec("torch") is not None


def test_mapping_fills_every_live_parameter_of_theirs_once():
    # Their DiffusionHeadPPI has 26,177,790 parameters, 2,331,360 of them in modules that
    # never run (DEAD_PREFIXES); the mapping must produce all the others, from ours.
    cfg = parity.parity_config(num_points=64, num_scene=16, num_query=8)
    module = PPIDenoiser(policy_lib.module_config(cfg, policy_lib.default_normalizer(cfg)))
    obs = policy_lib.example_batch(cfg, 1, with_targets=False)
    shapes = jax.eval_shape(
        lambda: module.init(
            jax.random.PRNGKey(0), **obs, t=np.zeros(1, np.int32),
            noisy_keyposes=np.zeros((1, 2, 4, 7)), noisy_actions=np.zeros((1, 2, 50, 7)),
        )
    )["params"]  # fmt: skip
    zeros = jax.tree.map(lambda s: np.zeros(s.shape, np.float32), shapes)
    state = parity_weights.authors_state_dict(zeros)
    assert not any(k.startswith(parity_weights.DEAD_PREFIXES) for k in state)
    assert sum(v.size for v in state.values()) == 26_177_790 - 2_331_360
    # Torch layouts: Linear weights (out, in), packed q/k/v of width 288.
    assert state["traj_encoder.weight"].shape == (288, 7)
    assert state["cross_attn.attn_layers.0.multihead_attn.in_proj_weight"].shape == (864, 288)
    assert state["position_predictor_right.2.weight"].shape == (3, 288)
    assert state["rotation_predictor_left.2.weight"].shape == (4, 288)


def test_report_row_passes_only_within_tolerance():
    ok = parity.compare("x", np.ones(3) * (1 + 1e-5), np.ones(3))
    bad = parity.compare("x", np.ones(3) * (1 + 1e-3), np.ones(3))
    assert ok["passed"] and not bad["passed"]
    assert "**no**" in parity.format_table([bad]) and "| yes |" in parity.format_table([ok])
    with pytest.raises(ValueError, match="shapes differ"):
        parity.compare("x", np.ones(3), np.ones(4))


@pytest.mark.skipif(
    not (HAVE_TORCH and AUTHORS),
    reason="needs torch and PPI_AUTHORS=<checkout of OpenRobotLab/PPI>",
)
def test_parity_with_the_authors_code():
    # Small clouds keep it to a few minutes; docs/parity.md's table is the paper-size run.
    report = parity.run(AUTHORS, num_points=512, num_scene=64, num_query=50)
    failed = [r["name"] for r in report["rows"] if r["passed"] is False]
    assert not failed, failed
    counts = report["parameters"]
    assert counts["authors_denoiser_total"] == 26_177_790
    assert counts["ours_denoiser"] == counts["authors_denoiser_live"] == 23_513_502
    assert not report["their_parameters_not_copied"]
