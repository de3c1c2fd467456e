"""FLOPs of one training sample and one forward pass, from XLA's cost analysis.

Compiles the policy loss and its gradient for a preset (random weights, the shapes of
``policy.example_batch``) on the current backend and prints GFLOP per sample, so a
measured samples/s converts to achieved FLOP/s::

    python -m experiments.bench.count_flops --preset paper --batch 2 --out flops.json

The count is XLA's estimate of the optimised program (one random diffusion step per
sample, as in training); it does not depend on the dtype.
"""

from __future__ import annotations

import argparse

import jax

from experiments.bench import common
from ppi_jax import policy as policy_lib
from ppi_jax import presets


def gflop_per_sample(preset: str, batch: int) -> dict:
    """{"loss": forward GFLOP per sample, "grad": forward + backward GFLOP per sample}."""
    cfg = presets.model_config(preset)
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    example = policy_lib.example_batch(cfg, batch, jax.random.PRNGKey(1))
    params = jax.eval_shape(pol.init, jax.random.PRNGKey(0), example)
    key = jax.random.PRNGKey(3)

    def flops(fn) -> float:
        cost = jax.jit(fn).lower(params, example, key).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        return float(cost["flops"])

    def loss(p, b, k):
        return pol.loss(p, b, k)[0]

    return {"loss": flops(loss) / batch / 1e9, "grad": flops(jax.grad(loss)) / batch / 1e9}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench.count_flops", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--preset", default="cpu", choices=sorted(presets.PRESETS))
    parser.add_argument("--batch", type=int, default=2, help="batch of the compiled program")
    parser.add_argument("--out", default="", help="also write the result as JSON")
    args = parser.parse_args(argv)
    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    env = common.environment()
    result = {"preset": args.preset, "batch": args.batch, "backend": env["backend"],
              "environment": env}  # fmt: skip
    result.update({f"{k}_gflop_per_sample": v for k, v in
                   gflop_per_sample(args.preset, args.batch).items()})  # fmt: skip
    print(f"{args.preset}: {result['loss_gflop_per_sample']:.2f} GFLOP per sample forward, "
          f"{result['grad_gflop_per_sample']:.2f} forward + backward")  # fmt: skip
    if args.out:
        common.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
