"""Farthest point sampling on its own: latency of the XLA loop (per unroll) and the Pallas kernel.

FPS is the one sequential piece of the scene encoder (3072 then 1024 picks
for the paper preset), so at batch 1 on a GPU its loop overhead can dominate
the encoder. This times ``ppi_jax.pointcloud.farthest_point_sample`` for the
paper's two levels at several ``unroll`` values of the XLA loop and, with
``--pallas`` (GPU), the one-kernel Pallas version (`ppi_jax.fps_pallas`),
checks that every variant gives the same indices, prints a table and writes JSON.

    python -m experiments.bench_fps                       # CPU
    python -m experiments.bench_fps --unrolls 1,8,32 --batches 1,64 --pallas --out gpu.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import numpy as np

from ppi_jax import pointcloud

LEVELS = ((6144, 3072), (3072, 1024))  # (points in, centroids out) of the paper preset


def time_call(fn, *args, repeats: int) -> tuple[float, float, object]:
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return compile_s, statistics.median(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--unrolls", default="1,8,32")
    ap.add_argument("--batches", default="1")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--pallas", action="store_true", help="also time the Pallas kernel")
    ap.add_argument("--out", default="bench_fps.json")
    args = ap.parse_args(argv)
    unrolls = [int(u) for u in args.unrolls.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    device = jax.devices()[0]
    machine = (
        f"{getattr(device, 'device_kind', device)} ({jax.default_backend()}), jax {jax.__version__}"
    )
    rows = []
    print(f"# {machine}, {platform.machine()}")
    print("batch | points -> centroids | variant | compile_s | latency_ms")
    for b in batches:
        for n, m in LEVELS:
            xyz = jax.random.uniform(jax.random.PRNGKey(0), (b, n, 3))
            reference = None
            variants = [("xla", u) for u in unrolls] + ([("pallas", 1)] if args.pallas else [])
            for impl, u in variants:
                fn = jax.jit(
                    lambda x, u=u, m=m, impl=impl: pointcloud.farthest_point_sample(
                        x, m, unroll=u, implementation=impl
                    )
                )
                compile_s, seconds, out = time_call(fn, xyz, repeats=args.repeats)
                out = np.asarray(out)
                if reference is None:
                    reference = out
                elif not np.array_equal(out, reference):
                    raise AssertionError(f"{impl} unroll={u} changed the FPS indices")
                label = f"xla unroll {u}" if impl == "xla" else "pallas kernel"
                row = dict(batch=b, points=n, centroids=m, implementation=impl, unroll=u,
                           compile_s=compile_s, latency_ms=1e3 * seconds)  # fmt: skip
                rows.append(row)
                print(f"{b} | {n} -> {m} | {label} | {compile_s:.2f} | {1e3 * seconds:.3f}",
                      flush=True)  # fmt: skip
    with open(args.out, "w") as f:
        json.dump({"machine": machine, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
