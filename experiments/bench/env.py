"""Throughput of an envs_mjx task scene: MJX physics, control steps with point clouds, C MuJoCo.

    python -m experiments.bench.env --task lift_ball --out bench_env.json
    python -m experiments.bench.env --task lift_tray --batches 1024,4096   # on a GPU

Per batch size B it measures, each compiled once and then timed as the median of
``--repeats`` runs (``jax.block_until_ready``):

* physics: ``jit(lax.scan(vmap(mjx.step)))`` over ``--physics_steps`` steps of the
  task's model from reset states (the arms hold their home targets) ->
  physics steps/s = B * steps / time;
* control: ``jit(lax.scan(vmap(env.step)))`` over ``--control_steps`` control steps
  holding the current hand poses, each step = ``env.substeps`` physics steps plus
  the ray-cast point-cloud observation -> control steps/s and the physics steps/s
  that includes;
* observe: ``jit(vmap(env.observe))`` alone, the observation a control step ends with
  (ray-cast cameras, point cloud, proprio) on the reset states -> observations/s
  = B / time;
* C MuJoCo (``mujoco.rollout``, ``--c_threads`` threads) stepping the same model
  from the same states with the same controls, in the same run; the ratio
  C / MJX says how many times faster C MuJoCo is (below 1: MJX is faster).

Compile times (lower + compile) are reported separately. A benchmark, not a test.
"""

from __future__ import annotations

# ruff: noqa: I001  (envs_mjx first: its XLA flags, and mujoco.mjx imported quietly)
import argparse
import statistics
import sys
import time

import envs_mjx  # noqa: F401
import jax
import mujoco
import mujoco.rollout
import numpy as np

from envs_mjx import registry
from experiments.bench import common
from experiments.overrides import parse_override

# Controls held constant in the C rollouts: actuators, weld switches, mocap targets.
C_CONTROL_SPEC = (
    mujoco.mjtState.mjSTATE_CTRL
    | mujoco.mjtState.mjSTATE_EQ_ACTIVE
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)


def bench_physics(env, data, steps: int, repeats: int) -> dict:
    """MJX physics alone: scan of a vmapped ``mjx.step`` over ``steps`` steps."""
    physics = jax.jit(common.physics_scan(env.mjx_model, steps))
    compiled, compile_s = common.aot_compile(physics, data)
    final = jax.block_until_ready(compiled(data))  # warm-up
    seconds = statistics.median(common.time_calls(compiled, data, repeats=repeats))
    batch = int(data.qpos.shape[0])
    return {
        "compile_s": compile_s,
        "seconds": seconds,
        "steps": steps,
        "physics_steps_per_s": batch * steps / seconds,
        "final_qpos": np.asarray(final.qpos),  # dropped from the JSON
    }


def bench_control(env, states, steps: int, repeats: int) -> dict:
    """Full control steps (substeps + grasp logic + point-cloud observation)."""
    hold = states.obs["proprio"]  # (B, 2, 8): target = where the hands are

    def run(states, actions):
        step = jax.vmap(env.step)
        return jax.lax.scan(lambda s, _: (step(s, actions), None), states, length=steps)[0]

    compiled, compile_s = common.aot_compile(jax.jit(run), states, hold)
    seconds = statistics.median(
        common.time_calls(compiled, states, hold, repeats=repeats, warmup=1)
    )
    batch = int(hold.shape[0])
    control_per_s = batch * steps / seconds
    return {
        "compile_s": compile_s,
        "seconds": seconds,
        "steps": steps,
        "control_steps_per_s": control_per_s,
        "physics_steps_per_s": control_per_s * env.substeps,
    }


def bench_observe(env, states, repeats: int) -> dict:
    """The observation alone: ``vmap(env.observe)`` (cameras + point cloud) of a batch."""
    keys = jax.random.split(states.info["key"][0], states.data.qpos.shape[0])
    observe = jax.vmap(env.observe)
    compiled, compile_s = common.aot_compile(jax.jit(observe), states.data, keys)
    seconds = statistics.median(
        common.time_calls(compiled, states.data, keys, repeats=repeats, warmup=1)
    )
    return {
        "compile_s": compile_s,
        "seconds": seconds,
        "observations_per_s": int(keys.shape[0]) / seconds,
    }


def host_datas(model: mujoco.MjModel, data) -> list[mujoco.MjData]:
    """One C ``MjData`` per env holding the batched MJX state (time, qpos, qvel, act,
    controls, mocap targets, weld switches); derived quantities are recomputed by C."""
    fields = ("time", "qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "eq_active")
    arrays = {name: np.asarray(getattr(data, name)) for name in fields}
    datas = []
    for i in range(arrays["qpos"].shape[0]):
        d = mujoco.MjData(model)
        for name in fields:
            if name == "time":
                d.time = float(arrays[name][i])
            else:
                getattr(d, name)[:] = arrays[name][i]
        datas.append(d)
    return datas


def bench_c_mujoco(env, data, steps: int, repeats: int, threads: int) -> dict:
    """C MuJoCo from the same states: ``mujoco.rollout`` on ``threads`` threads."""
    model = env.mj_model
    datas = host_datas(model, data)
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    initial = np.stack([_get_state(model, d, full) for d in datas])  # (B, nstate)
    control = np.stack([_get_state(model, d, C_CONTROL_SPEC) for d in datas])[:, None]
    workers = [mujoco.MjData(model) for _ in range(threads)]

    def run():
        return mujoco.rollout.rollout(
            model, workers, initial, control, control_spec=C_CONTROL_SPEC, nstep=steps
        )

    state, _ = run()  # warm-up (thread pool, allocations)
    if not np.isfinite(state).all():
        raise FloatingPointError("C MuJoCo rollout diverged")
    seconds = statistics.median(common.time_calls(run, repeats=repeats))
    return {
        "seconds": seconds,
        "steps": steps,
        "threads": threads,
        "physics_steps_per_s": len(datas) * steps / seconds,
        # FULLPHYSICS state = [time, qpos, qvel, act, ...]
        "final_qpos": state[:, -1, 1 : 1 + model.nq],  # dropped from the JSON
    }


def _get_state(model: mujoco.MjModel, data: mujoco.MjData, spec) -> np.ndarray:
    out = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, out, spec)
    return out


def run_benchmark(args: argparse.Namespace) -> dict:
    overrides = dict(args.set)
    if args.num_points is not None:
        overrides["num_points"] = args.num_points
    start = time.perf_counter()
    env = registry.load(args.task, **overrides)
    load_s = time.perf_counter() - start
    backend = jax.default_backend()
    run_c = args.c_threads > 0 and (backend == "cpu" or args.c_on_accelerator)
    machine = common.environment()
    rows = []
    for batch in args.batches:
        states = common.reset_states(env, jax.random.key(args.seed), batch)
        row = {"batch": batch}
        if "physics" in args.parts:
            row["physics"] = bench_physics(env, states.data, args.physics_steps, args.repeats)
        if "control" in args.parts:
            row["control"] = bench_control(env, states, args.control_steps, args.repeats)
        if "observe" in args.parts:
            row["observe"] = bench_observe(env, states, args.repeats)
        if run_c and "physics" in row:
            row["c_mujoco"] = bench_c_mujoco(
                env, states.data, args.physics_steps, args.repeats, args.c_threads
            )
            row["c_over_mjx"] = (
                row["c_mujoco"]["physics_steps_per_s"] / row["physics"]["physics_steps_per_s"]
            )
            # Same scene, same start: C and MJX should end close after a few steps
            # (they differ in contact and solver numerics, so not bit for bit).
            c_qpos = row["c_mujoco"].pop("final_qpos")
            row["c_mjx_max_qpos_diff"] = float(
                np.max(np.abs(c_qpos - row["physics"]["final_qpos"]))
            )
        if "physics" in row:
            row["physics"].pop("final_qpos")
        rows.append(row)
        cells = table_cells(row)
        if len(rows) == 1:
            print(common.markdown_table(table_header(cells)))
        print(common.markdown_row(cells), flush=True)
    return {
        "task": env.name,
        # top-level machine keys (the layout of earlier files), then the shared record
        "backend": backend,
        "device": str(jax.devices()[0]),
        "cpu_count": machine["cpu_count"],
        "machine": machine["machine"],
        "jax_version": machine["jax"],
        "mujoco_version": mujoco.__version__,
        "environment": machine,
        "num_points": int(env.config.num_points),
        "substeps": int(env.substeps),
        "physics_dt": float(env.mj_model.opt.timestep),
        "control_dt": float(env.control_dt),
        "env_load_s": load_s,
        "env_overrides": overrides,
        "rows": rows,
    }


COLUMNS = (
    ("batch", "{:>6}"),
    ("mjx phys/s", "{:>12,.0f}"),
    ("C phys/s", "{:>12}"),
    ("C/mjx", "{:>7}"),
    ("ctrl+obs/s", "{:>11,.1f}"),
    ("phys/s in ctrl", "{:>14,.0f}"),
    ("obs alone/s", "{:>11,.1f}"),
    ("compile phys s", "{:>14.1f}"),
    ("compile ctrl s", "{:>14.1f}"),
    ("compile obs s", "{:>13.1f}"),
)


def table_header(cells: tuple[str, ...]) -> list[str]:
    """The names of `COLUMNS`, each right-aligned to the width of its cell."""
    return [f"{name:>{len(c)}}" for (name, _), c in zip(COLUMNS, cells, strict=True)]


def table_cells(row: dict) -> tuple[str, ...]:
    """The results table's cells of one batch size (`COLUMNS`)."""
    c = row.get("c_mujoco")

    def part(name: str, key: str) -> float:
        return row.get(name, {}).get(key, float("nan"))  # nan: part not timed (--parts)

    values = (
        row["batch"],
        part("physics", "physics_steps_per_s"),
        f"{c['physics_steps_per_s']:,.0f}" if c else "-",
        f"{row['c_over_mjx']:.2f}" if c else "-",
        part("control", "control_steps_per_s"),
        part("control", "physics_steps_per_s"),
        part("observe", "observations_per_s"),
        part("physics", "compile_s"),
        part("control", "compile_s"),
        part("observe", "compile_s"),
    )
    return tuple(fmt.format(v) for (_, fmt), v in zip(COLUMNS, values, strict=True))


PARTS = ("physics", "control", "observe")


def parse_parts(text: str) -> tuple[str, ...]:
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    unknown = sorted(set(parts) - set(PARTS))
    if not parts or unknown:
        raise argparse.ArgumentTypeError(
            f"--parts takes a subset of {','.join(PARTS)}, got {text!r}"
        )
    return parts


def parse_batches(text: str) -> list[int]:
    batches = [int(b) for b in text.split(",") if b.strip()]
    if not batches or min(batches) < 1:
        raise argparse.ArgumentTypeError(
            f"--batches wants positive ints like 1,16,64; got {text!r}"
        )
    return batches


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench.env", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--task", default=None, help="default: lift_tray if registered, else lift_ball"
    )
    parser.add_argument("--batches", type=parse_batches, default=None,
                        help="comma-separated batch sizes (default 1,16,64 on CPU, "
                        "1,64,1024,4096 on an accelerator)")  # fmt: skip
    parser.add_argument("--physics_steps", type=int, default=100)
    parser.add_argument("--control_steps", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--num_points", type=int, default=None, help="env override")
    parser.add_argument("--set", action="append", default=[], type=parse_override,
                        metavar="KEY=VALUE",
                        help="env config override, e.g. --set max_contact_points=48 "
                        "(repeatable; values parsed as JSON where they parse)")  # fmt: skip
    parser.add_argument("--c_threads", type=int, default=2, help="0 skips C MuJoCo")
    parser.add_argument(
        "--parts", type=parse_parts, default=PARTS,
        help=f"comma-separated subset of {','.join(PARTS)} to time (C MuJoCo needs physics)",
    )  # fmt: skip
    parser.add_argument("--c_on_accelerator", action="store_true",
                        help="also run the C MuJoCo baseline when JAX is on a GPU")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="bench_env.json")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.task = args.task or common.default_task()
    if args.batches is None:
        args.batches = [1, 16, 64] if jax.default_backend() == "cpu" else [1, 64, 1024, 4096]
    for name in ("physics_steps", "control_steps", "repeats"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name} must be >= 1")
    print(common.environment_line(common.environment()) + f"; task {args.task}", flush=True)
    results = run_benchmark(args)
    results["args"] = dict(vars(args))
    common.write_json(args.out, results)
    print(f"# wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
