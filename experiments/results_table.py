"""The results tables and chart, from the committed results files alone.

    python -m experiments.results_table                   # print the Markdown
    python -m experiments.results_table --write_readme    # regenerate README's section
    python -m experiments.results_table --check           # exit 1 if README is stale

Reads every ``results/<preset>/<task>/<variant>/seed<k>.json`` (written by
``experiments.sweep``) and renders two pages. The README's Results section is the
overview: the ``ppi`` success of every task, one column per preset, the paper's
beside it, and the chart. ``docs/results.md`` holds the details, per preset: the
tasks x variants table of
success rates with their 95 % intervals and the paper's numbers beside them,
the 7-task mean, and per cell the episodes, seeds, time and machine. One seed:
the cell's Wilson interval. Several seeds: their mean, the 95 % t-interval of
that mean and the spread (min-max). A failed cell shows as failed. The chart,
``docs/images/results.png``, draws the ``ppi`` success per task with the same
intervals, beside the paper's.

In both pages the generated part is the Markdown between the two markers
``<!-- results:start -->`` and ``<!-- results:end -->``, never edited by hand.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

from experiments import paper_results
from experiments.sweep import RESULTS_DIR, iter_records, record_label
from experiments.sweep import SCENE_REFERENCE as REFERENCE

START, END = "<!-- results:start -->", "<!-- results:end -->"
README = "README.md"
DETAILS = os.path.join("docs", "results.md")
CHART = os.path.join("docs", "images", "results.png")
ABLATION_CHART = os.path.join("docs", "images", "ablations.png")
PRESET_ORDER = ("cpu", "cpu_long", "simple", "paper", "paper_long")
VARIANT_ORDER = ("ppi", "continuous_on_pointflow", "continuous_on_keypose", "keyframe",
                 "continuous")  # fmt: skip
# The generalisation scenes of envs_mjx.variants (a test keeps the two equal) and the share
# of the default scene's success each should keep.
SCENE_ORDER = ("unseen_color", "unseen_size", "lighting_dark", "lighting_flicker",
               "distractors_few", "distractors_many")  # fmt: skip
GENERALISATION_COLUMNS = ("task", "preset", "seeds", "episodes", "default",
                          "default, same resets", *SCENE_ORDER)  # fmt: skip
SCENE_TARGET = {name: 0.75 if name == "unseen_size" else 0.9 for name in SCENE_ORDER}
# Two-sided 95 % quantiles of Student's t for 1..10 degrees of freedom.
T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def t95(dof: int) -> float:
    return T95[dof - 1] if dof <= len(T95) else 1.96


def machine_label(record: dict) -> str:
    """A cell's machine; a cell trained on one machine and evaluated on another names both."""
    evaluated, trained = record.get("machine", "?"), record.get("train_machine")
    return evaluated if trained in (None, evaluated) else f"{trained} (train), {evaluated} (eval)"


def summarize_seeds(records: list[dict]) -> dict:
    """One (task, variant, preset) over its seeds.

    Returns ``status`` (done | failed | partial), ``seeds``, ``episodes`` (per seed),
    ``mean`` success (fraction), ``ci95`` (Wilson for one seed, t-interval of the
    mean for several), ``spread`` (min, max) over seeds, mean ``wall_s`` of a cell
    and the ``machines``.
    """
    done = [r for r in records if r.get("status") == "done"]
    failed = [r for r in records if r.get("status") != "done"]
    out = {"status": "failed" if not done else ("partial" if failed else "done"),
           "seeds": len(done), "failed": len(failed),
           "machines": sorted({machine_label(r) for r in records})}  # fmt: skip
    if not done:
        return out
    rates = [r["success_rate"] for r in done]
    mean = sum(rates) / len(rates)
    if len(done) == 1:
        ci = tuple(done[0]["success_ci95"])
    else:
        sd = math.sqrt(sum((x - mean) ** 2 for x in rates) / (len(rates) - 1))
        half = t95(len(rates) - 1) * sd / math.sqrt(len(rates))
        ci = (max(0.0, mean - half), min(1.0, mean + half))
    out.update(
        mean=mean, ci95=ci, spread=(min(rates), max(rates)),
        episodes=sorted({r["episodes"] for r in done}),
        wall_s=sum(sum(r["wall_s"].values()) for r in done) / len(done),
    )  # fmt: skip
    return out


def preset_order(label: str) -> tuple:
    """Sort key of a preset label: PRESET_ORDER, each preset's tagged recipes after it."""
    base = label.split("+")[0]
    return (PRESET_ORDER.index(base) if base in PRESET_ORDER else len(PRESET_ORDER), label)


def group(records) -> dict:
    """``{preset: {(task, variant): [records]}}``; a tagged recipe is its own preset
    (``cpu+color_jitter``, `experiments.sweep.Cell.label`)."""
    out: dict = {}
    for r in records:
        out.setdefault(record_label(r), {}).setdefault((r["task"], r["variant"]), []).append(r)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def format_cell(s: dict) -> str:
    if s["status"] == "failed":
        return "failed"
    text = f"{_pct(s['mean'])} ({_pct(s['ci95'][0])}-{_pct(s['ci95'][1])})"
    if s["seeds"] > 1:
        text += f" [{_pct(s['spread'][0])}-{_pct(s['spread'][1])}]"
    if s["failed"]:
        text += f", {s['failed']} failed"
    return text


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min"


def preset_section(preset: str, cells: dict) -> str:
    """Markdown of one preset: success table (variants as columns), then the cell details."""
    variants = [v for v in VARIANT_ORDER if any(k[1] == v for k in cells)]
    tasks = [t for t, _ in paper_results.TASKS if any(k[0] == t for k in cells)]
    summaries = {k: summarize_seeds(v) for k, v in cells.items()}
    header = ["task"]
    for v in variants:
        header += [f"{v} (ours)", f"{v} (paper)"]
    lines = [f"### Preset `{preset}`", "",
             "Success % (95 % interval)" + (" [seed spread]" if any(
                 s["seeds"] > 1 for s in summaries.values()) else "")
             + "; the paper's numbers: full PPI as the mean of 3 checkpoints, the ablations "
             "their best checkpoint.", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]  # fmt: skip
    for task in tasks:
        row = [task]
        for v in variants:
            s = summaries.get((task, v))
            paper = paper_results.paper_value(task, v)
            row += [format_cell(s) if s else "", "" if paper is None else f"{paper:.1f}"]
        lines.append("| " + " | ".join(row) + " |")
    mean_row = ["mean"]
    for v in variants:
        done = [summaries[(t, v)] for t in tasks if (t, v) in summaries]
        ok = [s for s in done if s["status"] != "failed"]
        complete = len(ok) == len(paper_results.TASKS)
        ours = sum(s["mean"] for s in ok) / len(ok) if ok else None
        label = "" if ours is None else _pct(ours) + ("" if complete else f" ({len(ok)} of 7)")
        paper = [paper_results.paper_value(t, v) for t, _ in paper_results.TASKS]
        mean_row += [label, f"{sum(paper) / len(paper):.1f}"]
    lines.append("| " + " | ".join(mean_row) + " |")
    lines += ["", "| task | variant | seeds | episodes | steps to success | pointflow error "
              "(mm, median) | keypose error (mm / deg, median) | milestones (% of episodes) | "
              "time per cell (with the store where it made it) | machine |",
              "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for task in tasks:
        for v in variants:
            recs = [r for r in cells.get((task, v), []) if r.get("status") == "done"]
            s = summaries.get((task, v))
            if s is None:
                continue
            if not recs:
                lines.append(f"| {task} | {v} | 0 | | | | | | | {', '.join(s['machines'])} |")
                continue

            def mean_of(name, recs=recs):
                vals = [r[name] for r in recs if r.get(name) is not None]
                return None if not vals else sum(vals) / len(vals)

            steps = mean_of("steps_to_success")
            flow = mean_of("pointflow_error_mm_median")
            pos = mean_of("keypose_position_error_mm_median")
            rot = mean_of("keypose_rotation_error_deg_median")
            lines.append(
                f"| {task} | {v} | {s['seeds']} | {'/'.join(map(str, s['episodes']))} | "
                f"{'' if steps is None else f'{steps:.0f}'} | "
                f"{'' if flow is None else f'{flow:.0f}'} | "
                f"{'' if pos is None else f'{pos:.0f}'} / {'' if rot is None else f'{rot:.0f}'} | "
                f"{format_milestones(recs)} | {_minutes(s['wall_s'])} | "
                f"{', '.join(s['machines'])} |"
            )
    return "\n".join(lines)


def format_milestones(records: list[dict]) -> str:
    """Each milestone's share of episodes (mean over the seeds that report it), in the
    task's order: ``broom_grasped 31.5, pan_grasped 38.5``; empty for a task without."""
    rates: dict[str, list[float]] = {}
    for r in records:
        for name, rate in (r.get("milestones") or {}).items():
            rates.setdefault(name, []).append(rate)
    return ", ".join(f"{name} {_pct(sum(v) / len(v))}" for name, v in rates.items())


def overview_presets(by_preset: dict) -> list[str]:
    """The presets of the README overview and the chart, in order: those with ``ppi``
    cells; tagged recipes (``cpu+color_jitter``) are in the generalisation table and the
    details page instead."""
    return [p for p in sorted(by_preset, key=preset_order)
            if "+" not in p and any(k[1] == "ppi" for k in by_preset[p])]  # fmt: skip


def scored_cells(records) -> list[tuple[tuple[str, str], list[dict]]]:
    """The done ``ppi`` records scored on generalisation scenes, grouped by (task, preset
    label) and in table order (tasks as the paper lists them, then presets)."""
    cells: dict = {}
    for r in records:
        if r.get("status") == "done" and r["variant"] == "ppi" and r.get("variants"):
            cells.setdefault((r["task"], record_label(r)), []).append(r)
    task_order = [t for t, _ in paper_results.TASKS]
    keys = sorted(cells, key=lambda k: (task_order.index(k[0]), preset_order(k[1])))
    return [(k, cells[k]) for k in keys]


def overview(records) -> str:
    """The README's Results section (without the markers): ``ppi`` per task and preset."""
    by_preset = group(records)
    presets = overview_presets(by_preset)
    if not presets:
        return "No results files yet (`python -m experiments.sweep` writes them)."
    summaries = {p: {k[0]: summarize_seeds(v) for k, v in by_preset[p].items() if k[1] == "ppi"}
                 for p in presets}  # fmt: skip
    header = ["task"] + [f"ppi, `{p}`" for p in presets] + ["ppi, paper"]
    lines = [
        "Success % of full PPI (95 % interval) per task and preset, from "
        f"`{RESULTS_DIR}/` (generated by `python -m experiments.results_table "
        "--write_readme`; each file is one cell of `python -m experiments.sweep`); the "
        "paper's: the mean of 3 checkpoints. Episodes, seeds, interface errors, time and "
        f"machine of every cell: [{DETAILS}]({DETAILS}).",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for task, _ in paper_results.TASKS:
        row = [task] + [format_cell(summaries[p][task]) if task in summaries[p] else ""
                        for p in presets]  # fmt: skip
        lines.append("| " + " | ".join(row + [f"{paper_results.PPI_MEAN[task]:.1f}"]) + " |")
    mean_row = ["mean"]
    for p in presets:
        ok = [s for s in summaries[p].values() if s["status"] != "failed"]
        mean = _pct(sum(s["mean"] for s in ok) / len(ok)) if ok else ""
        mean_row.append(mean + ("" if len(ok) == len(paper_results.TASKS) else
                                f" ({len(ok)} of 7)" if ok else ""))  # fmt: skip
    paper = [paper_results.PPI_MEAN[t] for t, _ in paper_results.TASKS]
    lines.append("| " + " | ".join(mean_row + [f"{sum(paper) / len(paper):.1f}"]) + " |")
    lines += ["", f"![ppi success per task, ours beside the paper's]({CHART})"]
    scenes = generalisation(records)
    if scenes:
        lines += ["", scenes]
    ablations = ablation_presets(by_preset)
    for preset in ablations:
        lines += ["", ablation_table(preset, by_preset[preset])]
        findings = ablation_findings(by_preset[preset])
        if findings:
            lines += ["", findings]
    if ablations:
        lines += ["", f"![success per ablation variant and task]({ABLATION_CHART})"]
    return "\n".join(lines)


def ablation_presets(by_preset: dict) -> list[str]:
    """Presets (untagged) with at least one ablation cell besides ``ppi``, in order."""
    return [p for p in sorted(by_preset, key=preset_order)
            if "+" not in p and any(k[1] != "ppi" for k in by_preset[p])]  # fmt: skip


def ablation_table(preset: str, cells: dict) -> str:
    """Markdown: success % per variant (rows) and task (columns) at one preset; per variant
    its mean over the tasks it has run and, on those same tasks, full PPI's mean here and
    both means in the paper (its ablation table: the best checkpoint, full PPI's too)."""
    tasks = [t for t, _ in paper_results.TASKS]
    summaries = {k: summarize_seeds(v) for k, v in cells.items()}
    seeds = sorted({s["seeds"] for s in summaries.values() if s["status"] != "failed"})
    header = ["variant", *(short for _, short in paper_results.TASKS), "mean (tasks run)",
              "ppi, same tasks", "paper, same tasks", "paper ppi, same tasks"]  # fmt: skip
    lines = [
        f"Ablations at `{preset}` (success %, {'/'.join(map(str, seeds))} seed(s) per cell, "
        "the mean over seeds; the paper's: best checkpoint):",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]

    def done(task, variant):
        s = summaries.get((task, variant))
        return s is not None and s["status"] != "failed"

    def mean(values):
        values = list(values)
        return sum(values) / len(values)

    best = paper_results.BEST_CHECKPOINT
    for variant in VARIANT_ORDER:
        row = [f"`{variant}`"]
        for task in tasks:
            s = summaries.get((task, variant))
            row.append("" if s is None else "failed" if s["status"] == "failed" else
                       _pct(s["mean"]))  # fmt: skip
        ran = [t for t in tasks if done(t, variant)]
        if not ran:
            continue
        both = [t for t in ran if done(t, "ppi")]
        ppi_here = (_pct(mean(summaries[(t, "ppi")]["mean"] for t in both))
                    + ("" if len(both) == len(ran) else f" ({len(both)} of {len(ran)})")
                    if both else "")  # fmt: skip
        row += [f"{_pct(mean(summaries[(t, variant)]['mean'] for t in ran))} ({len(ran)} of 7)",
                ppi_here, f"{mean(best[variant][t] for t in ran):.1f}",
                f"{mean(best['ppi'][t] for t in ran):.1f}"]  # fmt: skip
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def ablation_findings(cells: dict) -> str:
    """The facts the ablation table states, in words (generated, like the table): the
    order of the variants' means over the tasks that all of them ran, beside the paper's
    order on those tasks, and the cells where an ablation's 95 % interval lies wholly
    above or below full PPI's on the same task."""
    summaries = {k: summarize_seeds(v) for k, v in cells.items()}
    summaries = {k: s for k, s in summaries.items() if s["status"] != "failed"}
    variants = [v for v in VARIANT_ORDER if any(k[1] == v for k in summaries)]
    tasks = [t for t, _ in paper_results.TASKS
             if all((t, v) in summaries for v in variants)]  # fmt: skip
    if len(variants) < 2 or not tasks:
        return ""
    ours = {v: sum(summaries[(t, v)]["mean"] for t in tasks) / len(tasks) for v in variants}
    paper = {v: sum(paper_results.BEST_CHECKPOINT[v][t] for t in tasks) / len(tasks)
             for v in variants}  # fmt: skip

    def order(means, scale):
        ranked = sorted(means, key=lambda v: -means[v])
        return " > ".join(f"`{v}` {scale * means[v]:.1f}" for v in ranked)

    same = sorted(ours, key=lambda v: -ours[v]) == sorted(paper, key=lambda v: -paper[v])
    text = (f"Means over the {len(tasks)} task(s) all {len(variants)} variants ran: "
            f"{order(ours, 100)}; the paper's there (best checkpoint): {order(paper, 1)}"
            f" ({'the same order' if same else 'another order'}).")  # fmt: skip
    if "ppi" in variants:
        above, below = [], []
        for task in tasks:
            ppi = summaries[(task, "ppi")]
            for v in variants[1:]:
                s = summaries[(task, v)]
                if s["ci95"][0] > ppi["ci95"][1]:
                    above.append(f"{task} `{v}` {_pct(s['mean'])} against {_pct(ppi['mean'])}")
                elif s["ci95"][1] < ppi["ci95"][0]:
                    below.append(task)
        pairs = len(tasks) * (len(variants) - 1)
        text += (f" Of the {pairs} (task, ablation) pairs, {len(below)} lie below full "
                 f"PPI's 95 % interval and {len(above)} above it"
                 + (f" ({'; '.join(above)})" if above else "") + ".")  # fmt: skip
        text += "".join(seed_finding(summaries, v) for v in variants[1:])
    return text


def seed_finding(summaries: dict, variant: str) -> str:
    """One sentence on the tasks where full PPI and ``variant`` both have >= 2 training
    seeds: on how many PPI's seed mean is higher, the mean and range of its lead, and the
    widest seed spread (max - min) of the two there ("" where no task has both)."""
    tasks = [
        t
        for t, _ in paper_results.TASKS
        if all(summaries.get((t, v), {}).get("seeds", 0) >= 2 for v in ("ppi", variant))
    ]
    if not tasks:
        return ""
    leads = [summaries[(t, "ppi")]["mean"] - summaries[(t, variant)]["mean"] for t in tasks]
    spreads = {(t, v): summaries[(t, v)]["spread"][1] - summaries[(t, v)]["spread"][0]
               for t in tasks for v in ("ppi", variant)}  # fmt: skip
    widest = max(spreads, key=spreads.get)
    higher = sum(lead > 0 for lead in leads)
    return (
        f" On the {len(tasks)} task(s) where full PPI and `{variant}` both have 2 or "
        f"more training seeds, PPI's seed mean is the higher on {higher}, by "
        f"{100 * sum(leads) / len(leads):+.1f} points on average (from "
        f"{100 * min(leads):+.1f} to {100 * max(leads):+.1f}); the seed spreads (max - "
        f"min) reach {100 * spreads[widest]:.1f} points ({widest[0]} `{widest[1]}`)."
    )


def bar_and_whiskers(summary: dict) -> tuple[float, float, float]:
    """A done summary's success (%) and the distances (%) down and up to its 95 % bounds."""
    mean, (lo, hi) = summary["mean"], summary["ci95"]
    return 100 * mean, 100 * (mean - lo), 100 * (hi - mean)


def plot_ablations(records, path: str = ABLATION_CHART) -> str | None:
    """Grouped bars: success per variant per task (95 % whiskers) at the first ablation
    preset, the paper's best checkpoint as a black tick on each bar's slot."""
    from matplotlib.figure import Figure

    by_preset = group(records)
    presets = ablation_presets(by_preset)
    if not presets:
        return None
    cells = by_preset[presets[0]]
    variants = [v for v in VARIANT_ORDER if any(k[1] == v for k in cells)]
    tasks = [t for t, _ in paper_results.TASKS]
    width = 0.8 / len(variants)
    fig = Figure(figsize=(10, 3.8))
    ax = fig.add_subplot()
    for i, variant in enumerate(variants):
        xs, heights, lows, highs = [], [], [], []
        for j, task in enumerate(tasks):
            x = j + (i - (len(variants) - 1) / 2) * width
            paper = paper_results.BEST_CHECKPOINT[variant][task]
            ax.plot([x - width / 2, x + width / 2], [paper, paper], color="black", linewidth=1.2)
            recs = cells.get((task, variant))
            s = summarize_seeds(recs) if recs else None
            if s is None or s["status"] == "failed":
                continue
            xs.append(x)
            for values, value in zip((heights, lows, highs), bar_and_whiskers(s), strict=True):
                values.append(value)
        ax.bar(xs, heights, width, yerr=[lows, highs], capsize=2, label=variant)
    ax.plot([], [], color="black", linewidth=1.2, label="paper (best checkpoint)")
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels([short for _, short in paper_results.TASKS])
    ax.set_ylabel(f"success (%), {presets[0]} preset")
    ax.set_ylim(0, 105)
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3, fontsize=8, frameon=False)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def generalisation(records) -> str:
    """Markdown table of the ``ppi`` cells that were scored on generalisation scenes, or "".

    A row per (task, preset label): the default scene's success and each scene's, with the
    scene's share of the default's in parentheses (the means over the training seeds, whose
    number is the row's ``seeds``).
    """
    cells_by_key = scored_cells(records)
    if not cells_by_key:
        return ""
    visual, size = SCENE_TARGET["unseen_color"], SCENE_TARGET["unseen_size"]
    lines = [
        "Generalisation: success % of full PPI on each scene of `envs_mjx.variants` and, in "
        "parentheses, its share of the default scene's success "
        f"(the aim: >= {100 * visual:.0f} % on the visual scenes, >= {100 * size:.0f} % on "
        "`unseen_size`). The scenes share one evaluation seed, apart from the cell's own "
        "(`default`); `default, same resets` is the default scene at the scenes' seed, the "
        "same initial states as theirs, and where a row has it the shares are of it "
        "(otherwise, marked *, of `default`).",
        "",
        "| " + " | ".join(GENERALISATION_COLUMNS) + " |",
        "|" + "---|" * len(GENERALISATION_COLUMNS),
    ]
    for (task, label), recs in cells_by_key:
        default = sum(r["success_rate"] for r in recs) / len(recs)
        paired = all(REFERENCE in r["variants"] for r in recs)
        reference = (sum(r["variants"][REFERENCE]["success_rate"] for r in recs) / len(recs)
                     if paired else default)  # fmt: skip
        cells = [_pct(reference) if paired else ""]
        for name in SCENE_ORDER:
            rates = [r["variants"][name]["success_rate"] for r in recs if name in r["variants"]]
            if len(rates) < len(recs):
                cells.append("")
                continue
            rate = sum(rates) / len(rates)
            mark = "" if paired else "*"
            share = f" ({100 * rate / reference:.0f} %{mark})" if reference > 0 else ""
            cells.append(f"{_pct(rate)}{share}")
        episodes = sorted({v["episodes"] for r in recs for v in r["variants"].values()})
        lines.append(f"| {task} | `{label}` | {len(recs)} | {'/'.join(map(str, episodes))} | "
                     f"{_pct(default)} | " + " | ".join(cells) + " |")  # fmt: skip
    return "\n".join(lines)


def scene_details(records) -> str:
    """Markdown: per ``ppi`` cell scored on scenes, each scene's success and the medians of
    its interface errors (one seed: the first done record of each task and label), or ""."""
    cells_by_key = scored_cells(records)
    if not cells_by_key:
        return ""

    def num(x):
        return "" if x is None else f"{x:.0f}"

    lines = ["### Generalisation scenes", "",
             "Per scene: success, and the medians over its episodes of the pointflow error "
             "(mm) and the keypose position (mm) and rotation (deg) errors.", "",
             "| task | preset | scene | success % | pointflow | keypose mm | keypose deg |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for (task, label), (r, *_) in cells_by_key:
        scenes = {"default": r, **{f"{n}{' (same resets)' if n == REFERENCE else ''}":
                                   r["variants"][n] for n in (REFERENCE, *SCENE_ORDER)
                                   if n in r["variants"]}}  # fmt: skip
        for name, v in scenes.items():
            lines.append(
                f"| {task} | `{label}` | {name} | {_pct(v['success_rate'])} | "
                f"{num(v.get('pointflow_error_mm_median'))} | "
                f"{num(v.get('keypose_position_error_mm_median'))} | "
                f"{num(v.get('keypose_rotation_error_deg_median'))} |"
            )
    return "\n".join(lines)


def render(records) -> str:
    """The details page's generated part (without the markers) from results records."""
    by_preset = group(records)
    if not by_preset:
        return "No results files yet (`python -m experiments.sweep` writes them)."
    presets = sorted(by_preset, key=preset_order)
    parts = [
        "Generated by `python -m experiments.results_table --write_readme` from "
        f"`{RESULTS_DIR}/` ({sum(len(v) for c in by_preset.values() for v in c.values())} "
        "results files); each file is one cell of `python -m experiments.sweep`.",
    ]
    parts += [preset_section(p, by_preset[p]) for p in presets]
    scenes = scene_details(records)
    if scenes:
        parts.append(scenes)
    return "\n\n".join(parts)


def replace_section(text: str, section: str) -> str:
    """``text`` with the part between the markers replaced by ``section``."""
    if START not in text or END not in text:
        raise ValueError(f"the README has no {START} ... {END} markers")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{section}\n{END}{tail}"


def current_section(text: str) -> str:
    if START not in text or END not in text:
        raise ValueError(f"the README has no {START} ... {END} markers")
    return text.split(START, 1)[1].split(END, 1)[0].strip("\n")


def plot(records, path: str = CHART) -> str | None:
    """Bar chart of ``ppi`` success per task and preset with 95 % whiskers, paper beside."""
    from matplotlib.figure import Figure

    by_preset = group(records)
    presets = overview_presets(by_preset)
    if not presets:
        return None
    tasks = [t for t, _ in paper_results.TASKS]
    width = 0.8 / (len(presets) + 1)
    fig = Figure(figsize=(9, 3.6))
    ax = fig.add_subplot()
    xs = range(len(tasks))
    for i, preset in enumerate(presets):
        heights, lows, highs = [], [], []
        for j, t in enumerate(tasks):
            recs = by_preset[preset].get((t, "ppi"))
            s = summarize_seeds(recs) if recs else None
            if s is None or s["status"] == "failed":  # no bar, a word instead of a 0 %
                heights.append(0.0), lows.append(0.0), highs.append(0.0)
                ax.text(j + i * width, 1, "not run" if s is None else "failed", rotation=90,
                        ha="center", va="bottom", fontsize=7)  # fmt: skip
                continue
            for values, value in zip((heights, lows, highs), bar_and_whiskers(s), strict=True):
                values.append(value)
        ax.bar([x + i * width for x in xs], heights, width, yerr=[lows, highs], capsize=3,
               label=f"ppi-jax, {preset}")  # fmt: skip
    ax.bar([x + len(presets) * width for x in xs], [paper_results.PPI_MEAN[t] for t in tasks],
           width, color="0.7", label="paper (3 checkpoints)")  # fmt: skip
    ax.set_xticks([x + len(presets) * width / 2 for x in xs])
    ax.set_xticklabels([short for _, short in paper_results.TASKS])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(
        loc="lower center",
        bbox_to_anchor=(0.5, 1.0),
        ncol=len(presets) + 1,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.results_table", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--results", default=RESULTS_DIR)
    p.add_argument("--readme", default=README)
    p.add_argument("--details", default=DETAILS, help="the page of per-cell details")
    p.add_argument(
        "--write_readme",
        action="store_true",
        help="rewrite the generated parts of the README and the details page",
    )
    p.add_argument("--check", action="store_true",
                   help="exit 1 if either generated part differs")  # fmt: skip
    p.add_argument("--chart", default=CHART, help="bar chart path ('' for none)")
    args = p.parse_args(argv)
    try:
        records = list(iter_records(args.results)) if os.path.isdir(args.results) else []
        pages = {args.readme: overview(records), args.details: render(records)}
        texts = {}
        for path in pages:
            with open(path) as f:
                texts[path] = f.read()
        if args.check:
            stale = [path for path, section in pages.items()
                     if current_section(texts[path]) != section]  # fmt: skip
            for path in stale:
                print(
                    f"error: {path}'s results section is stale; run "
                    "python -m experiments.results_table --write_readme",
                    file=sys.stderr,
                )
            return 1 if stale else 0
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.chart:
        plot(records, args.chart)
        plot_ablations(records, os.path.join(os.path.dirname(args.chart), "ablations.png"))
    if args.write_readme:
        for path, section in pages.items():
            with open(path, "w") as f:
                f.write(replace_section(texts[path], section))
            print(f"wrote the results section of {path}")
    else:
        print(pages[args.readme] + "\n\n" + pages[args.details])
    return 0


if __name__ == "__main__":
    sys.exit(main())
