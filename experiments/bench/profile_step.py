"""Where the time goes: a profiler trace of the loss gradient or of ``sample``, by source line.

    python -m experiments.bench.profile_step --what grad:cpu:8 --out /tmp/prof          # CPU
    python -m experiments.bench.profile_step --what grad:paper:64,sample:paper:1:ddim:20 \\
        --dtype bfloat16 --out $OUT/prof                                        # an H100

Each ``--what`` entry is ``grad:PRESET:BATCH`` (the jitted loss and gradient
of the training step, random weights and a random batch of the real shapes)
or ``sample:PRESET:BATCH:SAMPLER:STEPS`` (one jitted ``sample`` call) or
``env:TASK:BATCH:PART`` (an envs_mjx scene from batched reset states, PART
``physics``: the task's substeps of ``vmap(mjx.step)`` in a scan, or
``control``: one ``vmap(env.step)``, the same substeps plus grasp logic and the
point-cloud observation; its source lines are MJX's own, ``mjx/_src``). The
function is compiled, warmed up, then run ``--repeats`` times inside
``jax.profiler.trace``. The trace's device events (host thunk events on a CPU)
are matched to the optimised HLO's instructions and summed by the Python
source line that XLA's metadata names, so a table reads e.g.
"pointcloud.py:259 top_k 41 %".

Prints per entry: wall time per call, device-busy time per call (union of the
kernel intervals; wall much larger than busy means launch- or host-bound),
kernels per call, and the top source lines and HLO ops by device time. Writes
``summary.json`` and the raw trace (open it in Perfetto or TensorBoard) under
``--out``. A benchmark tool, not a test.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import time

import jax

import envs_mjx  # noqa: F401  (its XLA workaround must be set before JAX starts)
from experiments.bench import common
from ppi_jax import policy as policy_lib
from ppi_jax import presets

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{([^}]*)\}")
_FIELD = re.compile(r'(\w+)=("(?:[^"\\]|\\.)*"|\d+)')
_TABLE_ROW = re.compile(r'^(\d+) (?:"(.*)"|\{(.*)\})$')
_PROJECT_DIRS = ("ppi_jax", "envs_mjx", "experiments")
# env entries: the innermost MJX frame names the physics stage (collision, solver, ...).
_ENV_DIRS = ("mjx/_src", "envs_mjx")
ENV_PARTS = ("physics", "control")


def _stack_tables(lines: list[str]) -> dict[str, dict[int, object]]:
    """The FileNames / FunctionNames / FileLocations / StackFrames tables of an HLO dump."""
    tables, current = {}, None
    for line in lines:
        text = line.strip()
        if text in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            current = tables.setdefault(text, {})
            continue
        m = _TABLE_ROW.match(text) if current is not None else None
        if not m:
            current = None
            continue
        value = m.group(2) if m.group(2) is not None else dict(_FIELD.findall(m.group(3)))
        current[int(m.group(1))] = value
    return tables


def _frame_location(tables, frame_id: int, dirs=_PROJECT_DIRS) -> str | None:
    """'file.py:LINE' of the innermost frame of ``frame_id``'s stack that lies in one of
    ``dirs`` (this project by default; the innermost frame at all if none does)."""
    frames, locs = tables.get("StackFrames", {}), tables.get("FileLocations", {})
    files = tables.get("FileNames", {})
    first, seen = None, set()
    while frame_id in frames and frame_id not in seen:
        seen.add(frame_id)
        frame = frames[frame_id]
        loc = locs.get(int(frame.get("file_location_id", 0)), {})
        path = files.get(int(loc.get("file_name_id", 0)), "?")
        here = f"{os.path.basename(path)}:{loc.get('line', '?')}"
        first = first or here
        if any(f"/{d}/" in f"/{path}" for d in dirs):
            return here
        # The dump prints each parent as its id + 1 (0 + 1 for a root frame).
        frame_id = int(frame.get("parent_frame_id", 1)) - 1
    return first


def hlo_sources(hlo_text: str, dirs=_PROJECT_DIRS) -> dict[str, dict[str, str]]:
    """Instruction name -> its metadata (op_name, and ``where``: 'file.py:LINE', the
    innermost frame in ``dirs``)."""
    lines = hlo_text.splitlines()
    tables = _stack_tables(lines)
    out = {}
    for line in lines:
        m = _INSTR.match(line)
        if not m:
            continue
        meta = {k: v.strip('"') for k, v in _FIELD.findall(m.group(2))}
        if "stack_frame_id" in meta:
            meta["where"] = _frame_location(tables, int(meta["stack_frame_id"]), dirs)
        elif "source_file" in meta:
            meta["where"] = (
                f"{os.path.basename(meta['source_file'])}:{meta.get('source_line', '?')}"
            )
        out[m.group(1)] = meta
    return out


def load_trace_events(trace_dir: str) -> list[dict]:
    """The complete ('X') events of the newest perfetto trace under ``trace_dir``."""
    paths = sorted(
        glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    )
    if not paths:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(paths[-1]) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {
        e["pid"]: e["args"]["name"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    for e in events:
        e["_process"] = names.get(e.get("pid"), "")
    return [e for e in events if e.get("ph") == "X"]


def op_events(events: list[dict], module_hint: str) -> list[dict]:
    """Events of XLA ops of the profiled module: on the GPU if there is one, else host thunks."""
    ops = [
        e
        for e in events
        if "hlo_op" in (e.get("args") or {}) and module_hint in e["args"].get("hlo_module", "")
    ]
    device = [e for e in ops if "/device:" in e["_process"]]
    return device or ops


def busy_us(events: list[dict]) -> float:
    """Length of the union of the events' [ts, ts + dur] intervals (microseconds)."""
    total, end = 0.0, -float("inf")
    for e in sorted(events, key=lambda e: e["ts"]):
        start, stop = e["ts"], e["ts"] + e.get("dur", 0)
        if start > end:
            total += stop - start
            end = stop
        elif stop > end:
            total += stop - end
            end = stop
    return total


def source_key(meta: dict[str, str] | None) -> str:
    """'file.py:line primitive' from an instruction's metadata, '?' when it has none."""
    if not meta:
        return "?"
    prim = meta.get("op_name", "").rsplit("/", 1)[-1]
    return f"{meta.get('where') or '?'} {prim}".strip()


def summarise(events: list[dict], sources: dict, calls: int, top: int) -> dict:
    """Per-call totals and the top source lines / ops by summed duration, each row with
    its kernels per call too; ``by_source_count``: the source lines launching the most
    kernels (what a launch-bound call, batch 1 on a GPU, pays for)."""
    keys = {"by_source": [], "by_op": [], "by_kernel": []}
    for e in events:
        op = e["args"]["hlo_op"]
        keys["by_source"].append(source_key(sources.get(op)))
        keys["by_op"].append(op)
        keys["by_kernel"].append(e["name"][:90])
    total = sum(e.get("dur", 0) for e in events) or 1.0

    def rows(names, by_count=False):
        dur, count = collections.Counter(), collections.Counter(names)
        for name, e in zip(names, events, strict=True):
            dur[name] += e.get("dur", 0)
        order = count if by_count else dur
        return [
            {
                "name": k,
                "ms_per_call": dur[k] / 1e3 / calls,
                "share": dur[k] / total,
                "kernels_per_call": count[k] / calls,
            }
            for k, _ in order.most_common(top)
        ]

    out = {
        "kernels_per_call": len(events) / calls,
        "kernel_ms_per_call": total / 1e3 / calls,
        "busy_ms_per_call": busy_us(events) / 1e3 / calls,
    }
    out.update({name: rows(names) for name, names in keys.items()})
    out["by_source_count"] = rows(keys["by_source"], by_count=True)
    return out


def build_env(task: str, batch: int, part: str):
    """(jitted fn, args, label) of an ``env:TASK:BATCH:PART`` entry (module docstring)."""
    from envs_mjx import registry

    if part not in ENV_PARTS:
        raise SystemExit(f"env entry: PART must be one of {ENV_PARTS}, got {part!r}")
    env = registry.load(task)
    states = common.reset_states(env, jax.random.key(0), batch)
    if part == "physics":
        physics = common.physics_scan(env.mjx_model, env.substeps)
        return jax.jit(physics), (states.data,), f"env_{task}_b{batch}_physics{env.substeps}"
    hold = states.obs["proprio"]  # (B, 2, 8): target = where the hands are
    return jax.jit(jax.vmap(env.step)), (states, hold), f"env_{task}_b{batch}_control"


def build(entry: str, dtype: str, attention: str | None, overrides: list[str] = ()):
    """(jitted fn, args, label) for one ``--what`` entry."""
    parts = entry.split(":")
    if parts[0] == "env":
        if len(parts) != 4:
            raise SystemExit(f"--what entry {entry!r}: expected env:TASK:BATCH:PART")
        return build_env(parts[1], int(parts[2]), parts[3])
    kind, preset, batch = parts[0], parts[1], int(parts[2])
    cfg = presets.model_config(preset)
    common.apply_overrides(cfg, overrides)
    cfg.dtype = dtype
    if attention:
        cfg.attention_implementation = attention
    elif dtype == "bfloat16" and jax.default_backend() == "gpu":
        cfg.attention_implementation = "cudnn"
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    key = jax.random.PRNGKey(0)
    if kind == "grad":
        batch_ = policy_lib.example_batch(cfg, batch, jax.random.PRNGKey(1), with_targets=True)
        obs = {k: batch_[k][:1] for k in policy_lib.OBS_KEYS}
        params = jax.jit(pol.init)(key, obs)
        fn = jax.jit(jax.value_and_grad(lambda p, b, k: pol.loss(p, b, k)[0]))
        return fn, (params, batch_, key), f"grad_{preset}_b{batch}"
    if kind == "sample":
        sampler, steps = parts[3], int(parts[4])
        obs = policy_lib.example_batch(cfg, batch, jax.random.PRNGKey(1), with_targets=False)
        params = jax.jit(pol.init)(key, obs)
        fn = jax.jit(lambda p, o, k: pol.sample(p, o, k, sampler=sampler, steps=steps))
        return fn, (params, obs, key), f"sample_{preset}_b{batch}_{sampler}{steps}"
    raise SystemExit(
        f"--what entry {entry!r}: expected grad:PRESET:B, sample:PRESET:B:SAMPLER:STEPS "
        "or env:TASK:B:PART"
    )


def profile_entry(entry: str, args) -> dict:
    fn, fn_args, label = build(entry, args.dtype, args.attention, args.set)
    compiled, compile_s = common.aot_compile(fn, *fn_args)
    sources = hlo_sources(
        compiled.as_text(), _ENV_DIRS if entry.startswith("env:") else _PROJECT_DIRS
    )
    jax.block_until_ready(compiled(*fn_args))
    jax.block_until_ready(compiled(*fn_args))
    trace_dir = os.path.join(args.out, label)
    t0 = time.perf_counter()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for _ in range(args.repeats):
            out = compiled(*fn_args)
        jax.block_until_ready(out)
    wall_ms = 1e3 * (time.perf_counter() - t0) / args.repeats
    events = op_events(load_trace_events(trace_dir), "")
    summary = summarise(events, sources, args.repeats, args.top)
    for big in glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True):
        os.remove(big)  # the perfetto / trace.json copies stay for viewing
    summary.update(
        entry=entry,
        label=label,
        overrides=list(args.set),
        compile_s=compile_s,
        wall_ms_per_call=wall_ms,
        matched=sum(e["args"]["hlo_op"] in sources for e in events) / max(len(events), 1),
    )
    return summary


def format_summary(s: dict) -> str:
    """The ``## label: totals`` line of a :func:`profile_entry` summary and its tables."""
    lines = [
        f"## {s['label']}: wall {s['wall_ms_per_call']:.2f} ms/call (traced), device busy "
        f"{s['busy_ms_per_call']:.2f} ms, kernel sum {s['kernel_ms_per_call']:.2f} ms, "
        f"{s['kernels_per_call']:.0f} kernels/call, compile {s['compile_s']:.1f} s, "
        f"{100 * s['matched']:.0f} % of events matched to HLO",
    ]
    tables = (
        ("source line primitive", s["by_source"]),
        ("source line primitive, by kernels launched", s["by_source_count"]),
        ("HLO op", s["by_op"][:15]),
        ("kernel", s["by_kernel"][:15]),
    )
    for title, rows in tables:
        cells = [
            (r["name"], f"{r['ms_per_call']:.3f}", f"{100 * r['share']:.1f} %",
             f"{r['kernels_per_call']:.1f}")
            for r in rows
        ]  # fmt: skip
        lines += ["", common.markdown_table((title, "ms/call", "share", "kernels/call"), cells)]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.bench.profile_step", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--what", default="grad:cpu:8,sample:cpu:1:ddim:10")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--attention", default=None, choices=[None, "xla", "cudnn"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--top", type=int, default=25)
    common.add_override_flag(ap)
    ap.add_argument("--out", default="profile")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    env = common.environment()
    print(f"{common.environment_line(env)}; dtype {args.dtype}, overrides {args.set}")
    results = []
    for entry in filter(None, args.what.split(",")):
        results.append(profile_entry(entry, args))
        print(format_summary(results[-1]), flush=True)
        summary = {"device": env["device"], "jax": env["jax"], "dtype": args.dtype,
                   "environment": env, "results": results}  # fmt: skip
        common.write_json(os.path.join(args.out, "summary.json"), summary)
    return results


if __name__ == "__main__":
    main()
