"""experiments.bench.attention: its attention calls are the model's own; its CLI runs."""

import collections
import json

import jax
import jax.extend.core
import pytest

from experiments.bench import attention as bench_attention
from ppi_jax import policy as policy_lib
from ppi_jax import presets


def _attention_products(jaxpr, head_dim, found, times=1):
    """(Lq, Lk) -> number of q k^T products in a jaxpr.

    jax.nn.dot_product_attention's XLA path contracts q (B, Lq, H, G, Dh) with k
    (B, Lk, H, Dh) over Dh; the pose heads' vmapped pair adds a leading axis of 2.
    A scan's body counts ``length`` times (the scanned layer stacks).
    """
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
            (contract_l, contract_r), _ = eqn.params["dimension_numbers"]
            if (
                len(lhs) in (5, 6)
                and len(rhs) == len(lhs) - 1
                and lhs[-1] == rhs[-1] == head_dim
                and tuple(contract_l) == (len(lhs) - 1,)
                and tuple(contract_r) == (len(rhs) - 1,)
            ):
                pairs = lhs[0] if len(lhs) == 6 else 1
                found[(lhs[-4], rhs[-3])] += pairs * times
        inner = times * eqn.params["length"] if eqn.primitive.name == "scan" else times
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            _attention_products(sub, head_dim, found, inner)
    return found


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_attention_calls_are_those_of_the_model(preset):
    cfg = presets.model_config(preset)
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    batch = policy_lib.example_batch(cfg, 1, jax.random.PRNGKey(0), with_targets=True)
    params = jax.eval_shape(pol.init, jax.random.PRNGKey(0), batch)
    jaxpr = jax.make_jaxpr(lambda p, b: pol.loss(p, b, jax.random.PRNGKey(1))[0])(params, batch)
    found = _attention_products(jaxpr.jaxpr, cfg.width // cfg.num_heads, collections.Counter())
    listed = collections.Counter()
    for call in bench_attention.attention_calls(cfg):
        listed[(call["lq"], call["lk"])] += call["count"]
    found = {key: n for key, n in found.items() if key[1] > 1}  # the language token: one key
    assert found == dict(listed)


def test_cli_writes_rows_and_a_step_total(tmp_path):
    out = tmp_path / "a.json"
    rows, summary = bench_attention.main(
        ["--preset", "cpu", "--batch", "1", "--dtype", "float32", "--repeats", "1",
         "--out", str(out)]
    )  # fmt: skip
    data = json.loads(out.read_text())
    assert [r["name"] for r in data["rows"]] == [r["name"] for r in rows]
    total = sum(r["fwd_bwd_ms"] * r["count"] for r in rows)
    assert summary["attention_ms_per_step"] == pytest.approx(total, rel=1e-2, abs=1e-2)
    assert all(r["fwd_bwd_ms"] > 0 for r in rows)
