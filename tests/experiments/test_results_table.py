"""experiments.results_table: tables from results files, and the README kept in step."""

import math
import os

import pytest

from experiments import paper_results, results_table, sweep

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _record(task, variant="ppi", seed=0, rate=0.5, episodes=200, status="done"):
    from ppi_jax.evaluation import wilson_interval

    k = round(rate * episodes)
    return {"task": task, "variant": variant, "preset": "cpu", "seed": seed, "status": status,
            "episodes": episodes, "success_rate": k / episodes,
            "success_ci95": list(wilson_interval(k, episodes)), "steps_to_success": 50.0,
            "pointflow_error_mm_median": 12.0, "keypose_position_error_mm_median": 30.0,
            "keypose_rotation_error_deg_median": 5.0, "machine": "cpu x2",
            "wall_s": {"demos": 60.0, "train": 600.0, "eval": 240.0}}  # fmt: skip


def test_one_seed_shows_its_wilson_interval():
    s = results_table.summarize_seeds([_record("lift_ball", rate=0.78)])
    assert s["mean"] == pytest.approx(0.78)
    assert s["ci95"] == pytest.approx((0.7176, 0.8318), abs=1e-4)  # Wilson, 156/200
    assert results_table.format_cell(s) == "78.0 (71.8-83.2)"


def test_seeds_give_the_t_interval_of_their_mean_and_the_spread():
    recs = [_record("lift_ball", seed=i, rate=r) for i, r in enumerate((0.6, 0.7, 0.8))]
    s = results_table.summarize_seeds(recs)
    half = 4.303 * 0.1 / math.sqrt(3)  # t(2) * sd / sqrt(n)
    assert s["mean"] == pytest.approx(0.7)
    assert s["ci95"] == pytest.approx((0.7 - half, 0.7 + half))
    assert s["spread"] == pytest.approx((0.6, 0.8))
    assert "[60.0-80.0]" in results_table.format_cell(s)


def test_failed_cells_appear_as_failed_not_hidden():
    recs = [_record("push_box"), _record("lift_ball", status="failed")]
    text = results_table.render(recs)
    row = next(ln for ln in text.splitlines() if ln.startswith("| lift_ball | failed"))
    assert row.endswith(f"| {paper_results.PPI_MEAN['lift_ball']:.1f} |")
    mean = next(ln for ln in text.splitlines() if ln.startswith("| mean"))
    assert "50.0 (1 of 7)" in mean and "80.8" in mean


def test_the_mean_row_over_all_seven_tasks():
    rates = dict(zip(dict(paper_results.TASKS), (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3), strict=True))
    text = results_table.render([_record(t, rate=r) for t, r in rates.items()])
    mean = next(ln for ln in text.splitlines() if ln.startswith("| mean"))
    assert mean == "| mean | 60.0 | 80.8 |"


@pytest.mark.parametrize(
    "page, renderer",
    [("README.md", results_table.overview), (results_table.DETAILS, results_table.render)],
)
def test_results_pages_are_the_generated_ones(page, renderer):
    """The README's Results section and docs/results.md are what the results files give."""
    records = list(sweep.iter_records(os.path.join(ROOT, sweep.RESULTS_DIR)))
    with open(os.path.join(ROOT, page)) as f:
        text = f.read()
    assert results_table.current_section(text) == renderer(records), (
        f"{page}'s results section is stale: python -m experiments.results_table --write_readme"
    )


def test_overview_has_one_column_per_preset_and_every_task():
    long = [_record("lift_ball", rate=0.25), _record("push_box", rate=0.5)]
    recs = [_record("lift_ball", rate=0.75)] + [{**r, "preset": "cpu_long"} for r in long]
    recs.append({**_record("lift_ball", rate=0.1), "tag": "jitter", "overrides": {"a": 1}})
    lines = results_table.overview(recs).splitlines()
    assert next(ln for ln in lines if ln.startswith("| task")) == (
        "| task | ppi, `cpu` | ppi, `cpu_long` | ppi, paper |"
    )
    row = next(ln for ln in lines if ln.startswith("| lift_ball"))
    assert row.startswith("| lift_ball | 75.0 (") and "| 25.0 (" in row
    assert row.endswith(f"| {paper_results.PPI_MEAN['lift_ball']:.1f} |")
    assert sum(ln.startswith("| ") for ln in lines) == 1 + len(paper_results.TASKS) + 1
    mean = next(ln for ln in lines if ln.startswith("| mean"))
    assert mean == "| mean | 75.0 (1 of 7) | 37.5 (2 of 7) | 80.8 |"


def test_replace_section_keeps_the_rest():
    text = f"intro\n{results_table.START}\nold\n{results_table.END}\noutro\n"
    new = results_table.replace_section(text, "new table")
    assert new == f"intro\n{results_table.START}\nnew table\n{results_table.END}\noutro\n"
    with pytest.raises(ValueError, match="markers"):
        results_table.replace_section("no markers", "x")


def test_the_scene_columns_are_the_envs_variants():
    from envs_mjx import variants

    assert results_table.SCENE_ORDER == tuple(
        n for n in variants.ALL_VARIANTS if n != variants.DEFAULT
    )


def test_generalisation_rows_give_each_scenes_share_of_the_default():
    def scored(seed, rate, scenes):
        rec = _record("lift_ball", seed=seed, rate=rate)
        rec["variants"] = {n: {"success_rate": v, "episodes": 200} for n, v in scenes.items()}
        return rec

    scenes = dict.fromkeys(results_table.SCENE_ORDER, 0.4)
    recs = [scored(0, 0.8, {**scenes, "lighting_dark": 0.0}), scored(1, 0.6, scenes),
            _record("push_box", rate=0.5)]  # fmt: skip
    text = results_table.generalisation(recs)
    lines = text.splitlines()
    assert sum(ln.startswith("| lift_ball") for ln in lines) == 1  # seeds averaged
    assert not any(ln.startswith("| push_box") for ln in lines)  # no scenes scored
    row = next(ln for ln in lines if ln.startswith("| lift_ball")).split(" | ")
    header = next(ln for ln in lines if ln.startswith("| task")).split(" | ")
    cell = dict(zip(header, row, strict=True))
    assert cell["default"] == "70.0" and cell["episodes"] == "200" and cell["seeds"] == "2"
    assert cell["unseen_color"] == "40.0 (57 %*)"  # 0.4 / 0.7, no same-resets default
    assert cell["lighting_dark"] == "20.0 (29 %*)"  # mean of 0.0 and 0.4
    assert results_table.generalisation([_record("push_box")]) == ""
    assert text in results_table.overview(recs)


def test_the_shares_are_of_the_default_at_the_scenes_seed_where_every_seed_has_it():
    def scored(task, seed, rate, reference=None):
        rec = _record(task, seed=seed, rate=rate)
        rec["variants"] = {n: {"success_rate": 0.45, "episodes": 200} for n in
                           results_table.SCENE_ORDER}  # fmt: skip
        if reference is not None:
            rec["variants"]["default"] = {"success_rate": reference, "episodes": 200}
        return rec

    recs = [scored("lift_ball", 0, 0.8, 0.5), scored("lift_ball", 1, 0.6, 0.4),
            scored("push_box", 0, 0.9, 0.5), scored("push_box", 1, 0.9)]  # fmt: skip
    lines = results_table.generalisation(recs).splitlines()
    header = next(ln for ln in lines if ln.startswith("| task")).split(" | ")
    rows = {ln.split(" | ")[0][2:]: dict(zip(header, ln.split(" | "), strict=True))
            for ln in lines if ln.startswith(("| lift_ball", "| push_box"))}  # fmt: skip
    ball, box = rows["lift_ball"], rows["push_box"]
    assert ball["default"] == "70.0" and ball["default, same resets"] == "45.0"
    assert ball["unseen_color"] == "45.0 (100 %)"  # 0.45 / 0.45, not / 0.7
    # One seed without the reference: the row falls back to its own default, marked.
    assert box["default, same resets"] == "" and box["unseen_color"] == "45.0 (50 %*)"
    details = results_table.scene_details(recs)
    assert "| lift_ball | `cpu` | default (same resets) | 50.0 |" in details


def test_scene_details_list_each_scene_with_its_interface_errors():
    rec = _record("lift_ball", rate=0.75)
    rec["variants"] = {"lighting_dark": {"success_rate": 0.0, "pointflow_error_mm_median": 7.2,
                                         "keypose_position_error_mm_median": 140.5,
                                         "keypose_rotation_error_deg_median": 40.7}}  # fmt: skip
    lines = results_table.scene_details([rec, _record("push_box")]).splitlines()
    rows = [ln for ln in lines if ln.startswith("| lift_ball")]
    assert rows == ["| lift_ball | `cpu` | default | 75.0 | 12 | 30 | 5 |",
                    "| lift_ball | `cpu` | lighting_dark | 0.0 | 7 | 140 | 41 |"]  # fmt: skip
    assert results_table.scene_details([_record("push_box")]) == ""


def test_a_cell_trained_and_evaluated_on_two_machines_names_both():
    same = {**_record("lift_ball"), "train_machine": "cpu x2"}
    split = {**_record("lift_ball", seed=1), "train_machine": "H100 x1"}
    assert results_table.machine_label(_record("lift_ball")) == "cpu x2"
    assert results_table.machine_label(same) == "cpu x2"
    assert results_table.summarize_seeds([same, split])["machines"] == [
        "H100 x1 (train), cpu x2 (eval)", "cpu x2"]  # fmt: skip


def test_milestones_are_the_mean_share_over_seeds_in_the_tasks_order():
    recs = [{**_record("sweep_to_dustpan", seed=i),
             "milestones": {"broom_grasped": b, "pan_grasped": p}}
            for i, (b, p) in enumerate(((0.3, 0.4), (0.5, 0.2)))]  # fmt: skip
    assert results_table.format_milestones(recs) == "broom_grasped 40.0, pan_grasped 30.0"
    assert results_table.format_milestones([_record("lift_ball")]) == ""


def test_ablation_rows_compare_each_variant_with_ppi_on_the_tasks_it_ran():
    recs = [_record("push_box", rate=0.9), _record("lift_ball", rate=0.7),
            _record("lift_ball", "continuous", rate=0.2),
            _record("lift_ball", "keyframe", seed=0, rate=0.3),
            _record("lift_ball", "keyframe", seed=1, rate=0.5),
            _record("push_box", "keyframe", status="failed")]  # fmt: skip
    lines = results_table.overview(recs).splitlines()
    rows = {ln.split(" | ")[0][2:]: ln.split(" | ") for ln in lines if ln.startswith("| `")}
    assert list(rows) == ["`ppi`", "`keyframe`", "`continuous`"]  # the paper's order
    best = paper_results.BEST_CHECKPOINT
    # continuous ran on lift_ball only: ppi's 70 % there, the paper's 24 and 91.
    assert rows["`continuous`"][1:3] == ["", "20.0"]
    assert rows["`continuous`"][-4:] == ["20.0 (1 of 7)", "70.0",
                                         f"{best['continuous']['lift_ball']:.1f}",
                                         f"{best['ppi']['lift_ball']:.1f} |"]  # fmt: skip
    # keyframe: the mean of its two seeds; its failed push_box cell is shown, not averaged.
    assert rows["`keyframe`"][1:3] == ["failed", "40.0"]
    assert rows["`keyframe`"][-4] == "40.0 (1 of 7)"
    assert rows["`ppi`"][-4:-2] == ["80.0 (2 of 7)", "80.0"]
    assert not results_table.ablation_presets(results_table.group(recs[:2]))


def test_ablation_findings_give_the_order_and_the_cells_outside_ppis_interval():
    # 200 episodes: 70 % (63-76) and 20 % (15-26) are apart, 70 % and 66 % overlap.
    recs = [_record("lift_ball", rate=0.70), _record("push_box", rate=0.20),
            _record("lift_ball", "continuous", rate=0.20),
            _record("push_box", "continuous", rate=0.70),
            _record("lift_ball", "keyframe", rate=0.66),
            _record("push_box", "keyframe", rate=0.20),
            _record("pick_laptop", "keyframe", rate=0.99)]  # fmt: skip
    cells = results_table.group(recs)["cpu"]
    text = results_table.ablation_findings(cells)
    best = paper_results.BEST_CHECKPOINT
    # pick_laptop has no ppi or continuous cell: the means are over ball and box only
    assert text.startswith("Means over the 2 task(s) all 3 variants ran: `ppi` 45.0 > "
                           "`continuous` 45.0 > `keyframe` 43.0; the paper's there")  # fmt: skip
    paper = {v: (best[v]["lift_ball"] + best[v]["push_box"]) / 2
             for v in ("ppi", "keyframe", "continuous")}  # fmt: skip
    assert f"`keyframe` {paper['keyframe']:.1f}" in text
    assert "Of the 4 (task, ablation) pairs, 1 lie below full PPI's 95 % interval and 1 " in text
    assert "(push_box `continuous` 70.0 against 20.0)" in text
    assert results_table.ablation_findings(results_table.group(recs[:2])["cpu"]) == ""
    # ablations without a ppi cell: the order only, no comparison with full PPI
    text = results_table.ablation_findings(results_table.group(recs[2:6])["cpu"])
    assert text.startswith("Means over the 2 task(s) all 2 variants ran: `continuous` 45.0 > ")
    assert "pairs" not in text


def test_seed_finding_compares_seed_means_where_both_have_several_seeds():
    recs = [_record("lift_ball", seed=0, rate=0.70), _record("lift_ball", seed=1, rate=0.50),
            _record("lift_ball", "continuous", seed=0, rate=0.40),
            _record("lift_ball", "continuous", seed=1, rate=0.44),
            _record("push_box", seed=0, rate=0.30), _record("push_box", seed=1, rate=0.30),
            _record("push_box", "continuous", seed=0, rate=0.40),
            _record("push_box", "continuous", seed=1, rate=0.50),
            # one seed only on pick_laptop: left out of the comparison
            _record("pick_laptop", rate=0.9),
            _record("pick_laptop", "continuous", rate=0.1)]  # fmt: skip
    summaries = {k: results_table.summarize_seeds(v)
                 for k, v in results_table.group(recs)["cpu"].items()}  # fmt: skip
    text = results_table.seed_finding(summaries, "continuous")
    # leads: ball 0.60 - 0.42 = +18.0, box 0.30 - 0.45 = -15.0; widest spread ball ppi 20
    assert text == (" On the 2 task(s) where full PPI and `continuous` both have 2 or more "
                    "training seeds, PPI's seed mean is the higher on 1, by +1.5 points on "
                    "average (from -15.0 to +18.0); the seed spreads (max - min) reach 20.0 "
                    "points (lift_ball `ppi`).")  # fmt: skip
    assert results_table.seed_finding(summaries, "keyframe") == ""
    assert text in results_table.ablation_findings(results_table.group(recs)["cpu"])
