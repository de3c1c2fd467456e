"""experiments.sweep: the grid, what counts as finished, and the results files it writes."""

import json
import os

import pytest

from experiments import sweep
from experiments.configs import ppi as ppi_configs
from ppi_jax import errors


def _args(**kw):
    parser = sweep.build_parser()
    argv = []
    for k, v in kw.items():
        argv.append(f"--{k}")
        argv.extend(map(str, v) if isinstance(v, list) else [str(v)])
    return parser.parse_args(argv)


def test_grid_is_task_major_and_all_expands():
    cells = sweep.parse_cells(_args(tasks=["all"], variants=["ppi", "keyframe"], seeds=[0, 1]))
    assert len(cells) == 7 * 2 * 2
    # All cells of a task are adjacent: its demonstrations are made once, then reused.
    tasks = [c.task for c in cells]
    assert tasks == sorted(tasks, key=tasks.index)
    assert [c[1:4] for c in cells[:4]] == [
        ("ppi", "cpu", 0),
        ("ppi", "cpu", 1),
        ("keyframe", "cpu", 0),
        ("keyframe", "cpu", 1),
    ]
    assert sweep.result_path("results", cells[0]).endswith(
        os.path.join("cpu", cells[0].task, "ppi", "seed0.json")
    )


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(tasks=["lift_bal"]), "unknown task 'lift_bal'"),
        (dict(variants=["pp"]), "unknown variant 'pp'"),
        (dict(preset="huge"), "unknown preset 'huge'"),
        (dict(episodes=0), "--episodes must be >= 1"),
        (dict(scene_variants=["dark"]), "unknown variant 'dark'"),
    ],
)
def test_bad_arguments_name_the_problem(kw, message):
    with pytest.raises(ValueError, match=message):
        sweep.parse_cells(_args(**kw))


def test_cli_error_line_and_exit_2(capsys):
    assert sweep.main(["--tasks", "nope", "--dry_run"]) == 2
    assert capsys.readouterr().err.startswith("error: unknown task 'nope'")


def test_scene_groups_expand_after_the_default_at_the_scenes_seed():
    args = _args(tasks=["lift_ball"], scene_variants=["lighting", "default"])
    sweep.parse_cells(args)
    # The default scene comes first, once: the reference the other scenes are shares of.
    assert args.scene_variants == ["default", "lighting_dark", "lighting_flicker"]
    args = _args(tasks=["lift_ball"], scene_variants=["default"])
    sweep.parse_cells(args)
    assert args.scene_variants == []  # no scene to compare with it


def _write(root, cell, status, success=0.5, wall=100.0, machine=None):
    machine = sweep.machine() if machine is None else machine
    errors.write_json_atomic(
        sweep.result_path(root, cell),
        {**cell._asdict(), "status": status, "success_rate": success,
         "wall_s": {"demos": 0.0, "train": wall, "eval": 0.0},
         "machine": machine, "train_machine": machine},
    )  # fmt: skip


def test_finished_cells_are_skipped_failed_ones_only_on_retry(tmp_path):
    root = str(tmp_path)
    cells = sweep.grid(["lift_ball"], ["ppi"], [0, 1, 2], "cpu")
    _write(root, cells[0], "done", wall=600.0)
    _write(root, cells[1], "failed")
    assert sweep.cells_left(cells, root) == [cells[2]]
    assert sweep.cells_left(cells, root, retry_failed=True) == cells[1:]
    # The estimate comes from the finished cells of the preset (failed ones do not count).
    records, here = list(sweep.iter_records(root)), sweep.machine()
    assert sweep.estimate_cell_s(cells[2], records, here) == pytest.approx(600.0)
    paper = sweep.Cell("lift_ball", "ppi", "paper", 0)
    assert sweep.estimate_cell_s(paper, records, here) is None


def test_the_estimate_prefers_the_cells_of_this_machine_and_task(tmp_path):
    root = str(tmp_path)
    cell = sweep.Cell("push_box", "ppi", "cpu", 2)
    _write(root, cell._replace(seed=0), "done", wall=300.0, machine="a GPU")
    _write(root, cell._replace(task="lift_ball"), "done", wall=900.0, machine="this CPU")
    records = list(sweep.iter_records(root))
    # Only another machine ran the task: this machine's other task is the better guess.
    assert sweep.estimate_cell_s(cell, records, "this CPU") == pytest.approx(900.0)
    assert sweep.estimate_cell_s(cell, records, "a GPU") == pytest.approx(300.0)
    # A machine with no cells: the task's cells elsewhere.
    assert sweep.estimate_cell_s(cell, records, "a third") == pytest.approx(300.0)
    _write(root, cell._replace(seed=1), "done", wall=500.0, machine="this CPU")
    records = list(sweep.iter_records(root))
    assert sweep.estimate_cell_s(cell, records, "this CPU") == pytest.approx(500.0)
    # A cell trained on one machine and evaluated on another times neither.
    mixed = sweep.Cell("push_box", "ppi", "cpu", 3)
    _write(root, mixed, "done", wall=50.0, machine="this CPU")
    path = sweep.result_path(root, mixed)
    errors.write_json_atomic(path, {**sweep.read_record(path), "train_machine": "a GPU"})
    records = list(sweep.iter_records(root))
    assert sweep.estimate_cell_s(cell, records, "this CPU") == pytest.approx(500.0)
    # A tag's cells are timed from the tag's own; a new tag's first cell from the task's
    # cells of the preset here, whatever their tag, and elsewhere from nothing.
    tagged = cell._replace(tag="x", overrides=(("train.num_steps", 10),))
    assert sweep.estimate_cell(tagged, records, "this CPU") == (
        pytest.approx(500.0),
        "push_box cpu cells here of other tags",
    )
    assert sweep.estimate_cell_s(tagged, records, "a third") == sweep.FALLBACK_CELL_S["cpu"]
    _write(root, tagged, "done", wall=40.0, machine="a third")
    records = list(sweep.iter_records(root))
    assert sweep.estimate_cell_s(tagged, records, "this CPU") == pytest.approx(500.0)
    assert sweep.estimate_cell_s(tagged._replace(seed=4), records, "a third") == 40.0


def test_a_longer_preset_is_timed_from_its_model_cells_scaled_by_steps(tmp_path):
    root = str(tmp_path)
    short = sweep.Cell("lift_ball", "ppi", "cpu", 0)
    errors.write_json_atomic(
        sweep.result_path(root, short),
        {**short._asdict(), "status": "done", "train_steps": 2400, "machine": "this CPU",
         "train_machine": "this CPU", "wall_s": {"demos": 60.0, "train": 600.0, "eval": 100.0}},
    )  # fmt: skip
    records = list(sweep.iter_records(root))
    long = short._replace(preset="cpu_long", seed=1)
    seconds, source = sweep.estimate_cell(long, records, "this CPU", steps=16_000)
    assert seconds == pytest.approx(60.0 + 600.0 * 16_000 / 2400 + 100.0)
    assert "scaled to 16000 steps" in source
    # Without the steps, or on another machine, the short cells are not scaled.
    assert sweep.estimate_cell_s(long, records, "this CPU") == sweep.FALLBACK_CELL_S.get("cpu_long")
    assert sweep.estimate_cell(long, records, "a GPU", steps=16_000)[1] == "no cells"
    # A cell of the label itself comes first.
    assert sweep.estimate_cell(short._replace(seed=1), records, "this CPU", 2400) == (
        pytest.approx(760.0),
        "lift_ball cpu cells here",
    )
    # The preset's steps come from its config.
    assert sweep.cell_steps(long, 200) == ppi_configs.CPU_LONG_STEPS
    assert sweep.cell_steps(short, 200) == 2400


def test_dry_run_lists_the_cells_left(tmp_path, capsys):
    root = str(tmp_path)
    _write(root, sweep.Cell("lift_ball", "ppi", "cpu", 0), "done", wall=900.0)
    argv = ["--tasks", "lift_ball", "push_box", "--seeds", "0", "--results", root, "--dry_run"]
    assert sweep.main(argv) == 0
    out = capsys.readouterr().out
    assert f"2 cells, 1 finished, 1 left (about 15m00s in all on {sweep.machine()})" in out
    assert "cpu/push_box/ppi/seed0: about 15m00s (from cpu cells here)" in out
    assert "lift_ball/ppi" not in out.split("\n", 1)[1]


def test_demos_only_makes_each_store_once_and_trains_nothing(tmp_path, monkeypatch):
    from experiments import train as trainer

    made = []
    monkeypatch.setattr(trainer, "ensure_demos", lambda config, log=print: made.append(
        (config.task, config.data.path)))  # fmt: skip
    monkeypatch.setattr(sweep, "run_cell", lambda *a, **k: pytest.fail("trained a cell"))
    argv = ["--tasks", "lift_ball", "push_box", "--variants", "ppi", "keyframe", "--seeds"]
    argv += ["0", "1", "--results", str(tmp_path), "--runs", str(tmp_path / "runs")]
    argv += ["--demos_only"]
    assert sweep.main(argv) == 0
    assert [task for task, _ in made] == ["lift_ball", "push_box"]
    assert made[0][1] != made[1][1]


def test_corrupt_results_file_is_named(tmp_path):
    cell = sweep.Cell("lift_ball", "ppi", "cpu", 0)
    path = sweep.result_path(str(tmp_path), cell)
    os.makedirs(os.path.dirname(path))
    with open(path, "w") as f:
        f.write('{"status": "do')
    with pytest.raises(ValueError, match="seed0.json: not a valid results file"):
        sweep.cells_left([cell], str(tmp_path))


def test_a_cell_that_raises_keeps_a_failed_file(tmp_path, monkeypatch):
    from experiments import train as trainer

    def broken_run(config, workdir, **kw):
        raise RuntimeError(f"expert failed for {config.task}")

    monkeypatch.setattr(trainer, "run", broken_run)
    cell = sweep.Cell("push_box", "ppi", "cpu", 3)
    record = sweep.run_cell(cell, episodes=10, results_dir=str(tmp_path), runs_dir=str(tmp_path))
    with open(sweep.result_path(str(tmp_path), cell)) as f:
        on_disk = json.load(f)
    assert on_disk == record
    assert record["status"] == "failed" and "expert failed for push_box" in record["error"]
    assert record["seed"] == 3 and record["config_hash"]
    assert sweep.cells_left([cell], str(tmp_path)) == []


def test_cell_config_sets_seed_episodes_and_hash_tells_them_apart():
    a = sweep.cell_config(sweep.Cell("lift_ball", "ppi", "cpu", 0), 200)
    b = sweep.cell_config(sweep.Cell("lift_ball", "ppi", "cpu", 1), 200)
    assert (a.seed, b.seed, a.eval.num_episodes) == (0, 1, 200)
    assert a.data.path == b.data.path  # one demonstration store per task and cloud size
    assert sweep.config_hash(a) != sweep.config_hash(b)
    assert sweep.config_hash(a) == sweep.config_hash(
        sweep.cell_config(sweep.Cell("lift_ball", "ppi", "cpu", 0), 200)
    )


def test_eval_fields_convert_units():
    summary = {"num_episodes": 4, "successes": 1, "success_rate": 0.25,
               "success_ci95": [0.05, 0.7], "final_success_rate": 0.25,
               "mean_steps_to_success": 40.0, "median_steps_to_success": 40.0,
               "pointflow_error": 0.012, "keypose_pos_error": 0.03,
               "keypose_rot_error": 3.141592653589793 / 6}  # fmt: skip
    fields = sweep.eval_fields(summary)
    assert fields["pointflow_error_mm"] == pytest.approx(12.0)
    assert fields["keypose_position_error_mm"] == pytest.approx(30.0)
    assert fields["keypose_rotation_error_deg"] == pytest.approx(30.0)
    assert fields["pointflow_error_mm_median"] is None
    assert fields["milestones"] is None  # a task without milestones
    rates = {"grasped": 0.5, "lifted": 0.25}
    assert sweep.eval_fields({**summary, "milestone_rates": rates})["milestones"] == rates


def test_train_wall_time_adds_up_the_processes_of_a_resumed_run(tmp_path):
    lines = [{"split": "train", "step": 50, "wall_s": 60.0},
             {"split": "val", "step": 50, "val_loss": 1.0},
             {"split": "train", "step": 100, "wall_s": 110.0},  # killed after this
             {"split": "train", "step": 150, "wall_s": 40.0},  # resumed: its own clock
             {"split": "train", "step": 200, "wall_s": 90.0}]  # fmt: skip
    with open(tmp_path / "metrics.jsonl", "w") as f:
        f.write("\n".join(json.dumps(r) for r in lines) + "\n")
    assert sweep.train_wall_s(str(tmp_path)) == pytest.approx(200.0)
    assert sweep.train_wall_s(str(tmp_path / "missing")) == 0.0


def test_overrides_set_config_values_under_their_tag(tmp_path):
    overrides = (("train.color_max_hue", 3.14), ("train.color_brightness_min", 0.3))
    (cell,) = sweep.grid(["lift_ball"], ["ppi"], [0], "cpu", "color_jitter", overrides)
    assert cell.name == "cpu+color_jitter/lift_ball/ppi/seed0"
    assert sweep.result_path(str(tmp_path), cell) == str(
        tmp_path / "cpu+color_jitter" / "lift_ball" / "ppi" / "seed0.json"
    )
    config = sweep.cell_config(cell, 200)
    assert (config.train.color_max_hue, config.train.color_brightness_min) == (3.14, 0.3)
    plain = sweep.cell_config(sweep.Cell("lift_ball", "ppi", "cpu", 0), 200)
    assert plain.train.color_max_hue != 3.14
    assert sweep.config_hash(config) != sweep.config_hash(plain)
    assert sweep.record_label({"preset": "cpu", "tag": "color_jitter"}) == "cpu+color_jitter"
    assert sweep.record_label({"preset": "cpu"}) == "cpu"  # records written before tags


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--set", "train.no_such_key=1", "--tag", "x"], "no key 'train.no_such_key'"),
        (["--set", "nosection.key=1", "--tag", "x"], "no section 'nosection'"),
        (["--set", "train.num_steps=fast", "--tag", "x"], "train.num_steps='fast'"),
        (["--set", "train.num_steps=10"], "need a --tag"),
        (["--set", "train.num_steps=10", "--tag", "Bad Tag"], "need a --tag"),
        (["--tag", "lonely"], "there are none"),
    ],
)
def test_bad_overrides_are_named_before_any_cell_runs(argv, message, capsys, tmp_path):
    code = sweep.main(["--tasks", "lift_ball", "--dry_run", "--results", str(tmp_path), *argv])
    assert code == 2
    assert message in capsys.readouterr().err


def test_the_training_machine_is_kept_for_a_run_evaluated_elsewhere(tmp_path, monkeypatch):
    workdir = str(tmp_path)
    assert sweep.train_machine(workdir, trained_here=False) is None  # no record yet
    monkeypatch.setattr(sweep, "machine", lambda: "NVIDIA H100 80GB HBM3 x1")
    assert sweep.train_machine(workdir, trained_here=True) == "NVIDIA H100 80GB HBM3 x1"
    monkeypatch.setattr(sweep, "machine", lambda: "AMD EPYC, 2 cores")
    # A later process that only evaluates reads the trainer's machine from the run dir.
    assert sweep.train_machine(workdir, trained_here=False) == "NVIDIA H100 80GB HBM3 x1"


def test_an_interrupted_cell_keeps_its_finished_scenes(tmp_path, monkeypatch):
    from experiments import bridge

    evaluated = []
    summary = {"num_episodes": 4, "successes": 3, "success_rate": 0.75,
               "success_ci95": [0.3, 0.95], "final_success_rate": 0.75,
               "mean_steps_to_success": 40.0, "median_steps_to_success": 40.0,
               "pointflow_error": 0.01, "keypose_pos_error": 0.03,
               "keypose_rot_error": 0.1}  # fmt: skip

    class Env:
        max_episode_steps = 10

        def __init__(self, variant):
            self.variant = variant

    def fake_evaluate(env, policy, params, **kw):
        evaluated.append(env.variant)
        if len(evaluated) == 2 and fail_second:
            raise RuntimeError("killed")
        return {"summary": summary, "wall_s": 1.0}

    monkeypatch.setattr(bridge, "load_ppi_policy", lambda *a, **k: ("policy", "params"))
    monkeypatch.setattr(bridge, "make_env", lambda task, variant, **k: Env(variant))
    monkeypatch.setattr(bridge, "ppi_policy", lambda *a, **k: ("policy", "params"))
    monkeypatch.setattr(bridge, "evaluate_policy", fake_evaluate)
    config = sweep.cell_config(sweep.Cell("lift_ball", "ppi", "cpu", 0), 4)
    scenes, trained = ["lighting_dark", "unseen_color"], {"step": 8, "best_step": 8}

    fail_second = True
    with pytest.raises(RuntimeError, match="killed"):
        sweep.evaluate_scenes(config, str(tmp_path), scenes, 4, log=lambda m: None,
                              trained=trained)  # fmt: skip
    fail_second = False
    out = sweep.evaluate_scenes(config, str(tmp_path), scenes, 4, log=lambda m: None,
                                trained=trained)  # fmt: skip
    # The rerun evaluates only the scene the first call did not finish.
    assert evaluated == ["lighting_dark", "unseen_color", "unseen_color"]
    assert set(out) == set(scenes) and out["lighting_dark"]["success_rate"] == 0.75
    # Another checkpoint (training went on), or other episodes, evaluates afresh.
    sweep.evaluate_scenes(config, str(tmp_path), scenes[:1], 4, log=lambda m: None,
                          trained={"step": 10, "best_step": 10})  # fmt: skip
    sweep.evaluate_scenes(config, str(tmp_path), scenes[:1], 6, log=lambda m: None,
                          trained={"step": 10, "best_step": 10})  # fmt: skip
    assert evaluated[3:] == ["lighting_dark", "lighting_dark"]


def test_a_finished_cell_is_scored_on_the_scenes_its_record_lacks(tmp_path, monkeypatch):
    from ppi_jax import checkpoint

    cell = sweep.Cell("lift_ball", "ppi", "cpu", 0)
    config = sweep.cell_config(cell, 4)
    results, runs = str(tmp_path / "results"), str(tmp_path / "runs")
    old = {"success_rate": 0.5, "episodes": 4}
    record = {"task": cell.task, "status": "done", "success_rate": 0.7, "train_steps": 8,
              "best_step": 8, "config_hash": sweep.config_hash(config),
              "wall_s": {"train": 1.0, "scenes": 2.0},
              "variants": {"unseen_color": old}}  # fmt: skip
    errors.write_json_atomic(sweep.result_path(results, cell), record)
    asked = []

    def fake_scenes(config, workdir, names, episodes, log, trained):
        asked.append((list(names), episodes, trained))
        return {n: {"success_rate": 0.25, "episodes": episodes} for n in names}

    monkeypatch.setattr(sweep, "evaluate_scenes", fake_scenes)
    scenes = ["default", "unseen_color", "lighting_dark"]
    kw = dict(episodes=4, results_dir=results, runs_dir=runs, scene_variants=scenes,
              log=lambda m: None)  # fmt: skip
    lacking = sweep.finished_without_scenes([cell], [], results, scenes)
    assert [(c, m) for c, _, m in lacking] == [(cell, ["default", "lighting_dark"])]
    assert sweep.finished_without_scenes([cell], [cell], results, scenes) == []  # not finished
    # No run directory here: nothing evaluated, the file unchanged.
    assert sweep.complete_scenes(cell, record, **kw) is None and asked == []
    os.makedirs(checkpoint.checkpoint_dir(sweep.run_dir(runs, cell)))
    new = sweep.complete_scenes(cell, record, **kw)
    assert asked == [(["default", "lighting_dark"], 4, {"step": 8, "best_step": 8})]
    assert list(new["variants"]) == scenes and new["variants"]["unseen_color"] == old
    assert new["variants"]["default"]["success_rate"] == 0.25
    assert new["success_rate"] == 0.7 and new["wall_s"]["scenes"] >= 2.0
    assert sweep.read_record(sweep.result_path(results, cell)) == new
    assert sweep.missing_scenes(new, scenes) == []
    assert sweep.finished_without_scenes([cell], [], results, scenes) == []
    assert sweep.complete_scenes(cell, new, **kw) is None and len(asked) == 1
    # A record of another config (other episodes) is left as it is.
    assert sweep.complete_scenes(cell, record, **{**kw, "episodes": 6}) is None
    assert sweep.missing_scenes({**record, "status": "failed"}, scenes) == []


def test_compile_cache_keeps_the_one_the_process_has(tmp_path):
    import jax

    before = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
        assert sweep.enable_compile_cache(str(tmp_path / "runs")) == str(tmp_path / "mine")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "mine")
        jax.config.update("jax_compilation_cache_dir", None)
        path = sweep.enable_compile_cache(str(tmp_path / "runs"))
        assert path == str(tmp_path / "runs" / "jax_cache")
        assert jax.config.jax_compilation_cache_dir == path
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_code_digest_ignores_commits_outside_the_code(tmp_path):
    """A kept scene survives a commit of documents, not one of the code."""
    import subprocess

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    def commit_file(path, text):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text(text)
        git("add", path)
        git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", path)
        return sweep.code_digest(str(tmp_path), "HEAD")

    git("init", "-q")
    for name in sweep.CODE_PATHS:
        first = commit_file(f"{name}/__init__.py", "")
    assert commit_file("docs/results.md", "a table") == first
    assert commit_file("results/cpu/x.json", "{}") == first
    assert commit_file("experiments/sweep.py", "x = 1") != first
    assert sweep.code_digest(str(tmp_path / "nowhere"), "HEAD") is None


_CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx avx2 fma {extra}
processor\t: 1
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx avx2 fma {extra}
"""


def test_the_cpu_name_tells_avx2_from_avx512_machines():
    assert sweep.cpu_name(_CPUINFO.format(extra="avx512f avx512bw"), 2) == (
        "AMD EPYC (AVX-512), 2 cores"
    )
    assert sweep.cpu_name(_CPUINFO.format(extra=""), 2) == "AMD EPYC (AVX2), 2 cores"
    # No vector flags (another architecture), no model name: the fallback, no extension.
    assert sweep.cpu_name("processor\t: 0\n", 4, fallback="aarch64") == "aarch64, 4 cores"


def test_a_record_without_the_vector_extension_counts_as_either_kind_of_its_cpu():
    here = "AMD EPYC (AVX-512), 2 cores"
    assert sweep._ran_here({"machine": "AMD EPYC, 2 cores"}, here)
    assert sweep._ran_here({"machine": here, "train_machine": here}, here)
    assert not sweep._ran_here({"machine": "AMD EPYC (AVX2), 2 cores"}, here)
    assert not sweep._ran_here({"machine": "AMD EPYC, 4 cores"}, here)
    assert not sweep._ran_here({"machine": here, "train_machine": "NVIDIA H200 x1"}, here)
