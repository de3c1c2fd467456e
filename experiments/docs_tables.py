"""The benchmark tables of docs/benchmarks.md, rendered from the benchmarks' JSON files.

    python -m experiments.docs_tables            # rewrite the tables in docs/benchmarks.md
    python -m experiments.docs_tables --check    # exit 1 if a table there is stale
    python -m experiments.docs_tables --print training_h100

Each generated table sits between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->`` in
the page and is never edited by hand: its numbers come from the JSON files that
the ``experiments.bench`` tools wrote (``benchmarks/<machine>_<date>/``), so they are not
copied by hand. `TABLES` names each table's files and the commit of the code each file
timed. The renderers are pure functions of the loaded JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

PAGE = os.path.join("docs", "benchmarks.md")
H100_A = os.path.join("benchmarks", "h100_2026-12-14")
H100_B = os.path.join("benchmarks", "h100_2026-12-14b")
CPU_A = os.path.join("benchmarks", "cpu_2026-12-22")
CPU_B = os.path.join("benchmarks", "cpu_2026-12-23")


class Source(NamedTuple):
    """One JSON file of a table and the commit of the code it timed."""

    path: str
    code: str


class Table(NamedTuple):
    render: Callable[[list[tuple[dict, str]]], str]
    sources: tuple[Source, ...]


def _num(x: float, digits: int) -> str:
    return f"{x:,.{digits}f}"


def _overrides(row_overrides: list[str]) -> str:
    return ", ".join(f"`{o}`" for o in row_overrides) if row_overrides else "-"


def render_inference(records: list[tuple[dict, str]]) -> str:
    """`experiments.bench.inference` JSON files -> one Markdown table (a row per file and case)."""
    head = records[0][0]
    lines = [
        f"{head['machine']}; jax {head['jax']}; dtype {head['dtype']}; batch-1 latency of one "
        "jitted `sample` call (scene encoding and the whole denoising loop), median of "
        f"{head['rows'][0]['repeats']} repeats.",
        "",
        "| case | code | overrides | params | compile s | latency ms | per denoising step ms "
        "| samples/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for data, code in records:
        for r in data["rows"]:
            lines.append(
                f"| `{r['case']}` | `{code}` | {_overrides(data.get('overrides', []))} | "
                f"{r['params'] / 1e6:.2f} M | {_num(r['compile_s'], 1)} | "
                f"{_num(r['latency_ms'], 2)} | {_num(r['per_step_ms'], 3)} | "
                f"{_num(r['samples_per_s'], 1)} |"
            )
    return "\n".join(lines)


def render_training(records: list[tuple[dict, str]]) -> str:
    """`experiments.bench.train` JSON files -> one Markdown table."""
    env = records[0][0]["environment"]
    lines = [
        f"{env['device']} x{env['num_devices']} ({env['backend']}), {env['cpu_count']} CPU "
        f"cores, jax {env['jax']}, python {env['python']}.",
        "",
        "| preset | code | pipeline | batch | dtype | attention | samples/s | step ms | "
        "host batch ms | data wait | compile s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for data, code in records:
        for r in data["rows"]:
            lines.append(
                f"| {r['preset']} | `{code}` | {r['pipeline']} | {r['batch_size']} | "
                f"{r['dtype']} | {r['attention']} | {_num(r['samples_per_s'], 1)} | "
                f"{_num(r['step_ms'], 1)} | {_num(r['host_batch_ms'], 1)} | "
                f"{100 * r['data_wait_fraction']:.1f} % | {_num(r['compile_s'], 1)} |"
            )
    return "\n".join(lines)


def render_attention(records: list[tuple[dict, str]]) -> str:
    """`experiments.bench.attention` JSON -> its per-call table and the per-step sum."""
    data, code = records[0]
    a = data["args"]
    lines = [
        f"{data['device']}, jax {data['jax']}, code `{code}`: `{a['preset']}` preset, batch "
        f"{a['batch']}, {a['dtype']}, implementation {a['implementation']}, median of "
        f"{a['repeats']} repeats.",
        "",
        "| call | Lq | Lk | per step | forward ms | forward + backward ms | TFLOP/s (fwd+bwd) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        lines.append(
            f"| {r['name']} | {r['lq']} | {r['lk']} | {r['count']} | {_num(r['fwd_ms'], 2)} | "
            f"{_num(r['fwd_bwd_ms'], 2)} | {r['fwd_bwd_tflops']:.3g} |"
        )
    s = data["summary"]
    lines += [
        "",
        f"Sum over one training step: **{_num(s['attention_ms_per_step'], 1)} ms** of "
        f"attention kernels, so at most {_num(s['samples_per_s_bound'], 0)} samples/s at "
        f"batch {a['batch']} if nothing else ran.",
    ]
    return "\n".join(lines)


def render_profile(records: list[tuple[dict, str]], top: int = 8) -> str:
    """`experiments.bench.profile_step` summary JSON -> one call's totals, its top source lines."""
    data, code = records[0]
    r = data["results"][0]
    lines = [
        f"{data['device']}, jax {data['jax']}, {data['dtype']}, code `{code}`, entry "
        f"`{r['entry']}`: {r['kernels_per_call']:,.0f} kernels per call, "
        f"{_num(r['busy_ms_per_call'], 1)} ms of device time per call (tracing on), compile "
        f"{_num(r['compile_s'], 1)} s.",
        "",
        "| source line, primitive | ms per call | share |",
        "|---|---|---|",
    ]
    for s in r["by_source"][:top]:
        lines.append(f"| `{s['name']}` | {_num(s['ms_per_call'], 1)} | {100 * s['share']:.1f} % |")
    return "\n".join(lines)


def render_profile_totals(records: list[tuple[dict, str]]) -> str:
    """`experiments.bench.profile_step` summary JSON -> one row of totals per profiled entry."""
    data, code = records[0]
    lines = [
        f"{data['device']}, jax {data['jax']}, {data['dtype']}, logs of `{code}`; device "
        "time per call, measured with tracing on.",
        "",
        "| entry | kernels per call | device busy ms | kernel sum ms | compile s |",
        "|---|---|---|---|---|",
    ]
    for r in data["results"]:
        lines.append(
            f"| `{r['entry']}` | {r['kernels_per_call']:,.0f} | {_num(r['busy_ms_per_call'], 2)} | "
            f"{_num(r['kernel_ms_per_call'], 2)} | {_num(r['compile_s'], 1)} |"
        )
    return "\n".join(lines)


def render_eval(records: list[tuple[dict, str]]) -> str:
    """`experiments.bench.eval` JSON files -> one Markdown table (a row per file and preset)."""
    env = records[0][0]["environment"]
    lines = [
        f"{env['device']} ({env['backend']}), {env['cpu_count']} cores, jax {env['jax']}, "
        f"mujoco {env['mujoco']}; random weights (episodes run to the limit, as failing ones "
        "do); component shares timed apart from the fused rollout, so they overlap.",
        "",
        "| preset | task | code | sampler | batch | episodes | steps | compile s | "
        "episodes/min | min / 1000 episodes (with compile) | physics | rendering | policy |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for data, code in records:
        for r in data["rows"]:
            c = r["components"]
            lines.append(
                f"| `{r['preset']}` | {r['task']} | `{code}` | {r['sampler']} "
                f"{r['denoising_steps']} | {r['batch_size']} | {r['num_episodes']} | "
                f"{r['max_steps']} | {_num(r['compile_s'], 1)} | "
                f"{_num(r['episodes_per_min'], 1)} | "
                f"{_num(r['minutes_per_1000_episodes'], 1)} "
                f"({_num(r['minutes_per_1000_episodes_with_compile'], 1)}) | "
                f"{100 * c['physics']['share']:.0f} % | {100 * c['rendering']['share']:.0f} % | "
                f"{100 * c['policy']['share']:.0f} % |"
            )
    return "\n".join(lines)


TABLES: dict[str, Table] = {
    "inference_h100": Table(
        render_inference,
        (
            Source(os.path.join(H100_B, "infer_paper_new.json"), "cbe072d"),
            Source(os.path.join(H100_B, "infer_paper_base.json"), "ae304ad"),
            Source(os.path.join(H100_B, "infer_simple_new.json"), "cbe072d"),
            Source(os.path.join(H100_B, "infer_simple_base.json"), "ae304ad"),
            Source(os.path.join(H100_B, "infer_simple_new_unroll.json"), "cbe072d"),
        ),
    ),
    "training_h100": Table(
        render_training, (Source(os.path.join(H100_B, "train_new.json"), "cbe072d"),)
    ),
    "attention_h100": Table(
        render_attention, (Source(os.path.join(H100_B, "attention.json"), "cbe072d"),)
    ),
    "profile_sample_h100": Table(
        render_profile_totals,
        (Source(os.path.join(H100_A, "profile_command_buffers.json"), "2a24b30"),),
    ),
    "eval_cpu": Table(
        render_eval,
        (Source(os.path.join(CPU_A, "bench_eval_lift_ball_cpu_b32.json"), "5ab5eab"),),
    ),
    "profile_grad_h100": Table(
        render_profile, (Source(os.path.join(H100_B, "prof_grad_summary.json"), "cbe072d"),)
    ),
    "profile_grad_cpu": Table(
        lambda records: render_profile(records, top=12),
        (Source(os.path.join(CPU_B, "profile_grad_cpu_b32.json"), "b936d35"),),
    ),
}


def markers(name: str) -> tuple[str, str]:
    return f"<!-- table:{name} -->", f"<!-- /table:{name} -->"


def replace_table(text: str, name: str, table: str) -> str:
    """``text`` with the part between NAME's markers replaced by ``table``."""
    start, end = markers(name)
    if text.count(start) != 1 or text.count(end) != 1:
        raise ValueError(f"expected one {start} ... {end} pair")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{table}\n{end}{tail}"


def load_sources(sources, root: str = ".") -> list[tuple[dict[str, Any], str]]:
    records = []
    for s in sources:
        with open(os.path.join(root, s.path)) as f:
            records.append((json.load(f), s.code))
    return records


def render(name: str, root: str = ".") -> str:
    table = TABLES[name]
    return table.render(load_sources(table.sources, root))


def rewrite(text: str, root: str = ".") -> str:
    for name in TABLES:
        text = replace_table(text, name, render(name, root))
    return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.docs_tables", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--page", default=PAGE)
    p.add_argument("--check", action="store_true", help="exit 1 if the page's tables differ")
    p.add_argument("--print", dest="name", choices=sorted(TABLES), help="print one table")
    args = p.parse_args(argv)
    if args.name:
        print(render(args.name))
        return 0
    with open(args.page) as f:
        text = f.read()
    new = rewrite(text)
    if args.check:
        if new != text:
            print(f"{args.page}: tables are stale; run python -m experiments.docs_tables")
            return 1
        return 0
    if new != text:
        with open(args.page, "w") as f:
            f.write(new)
        print(f"rewrote the tables of {args.page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
