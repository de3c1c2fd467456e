"""experiments.docs_tables: the benchmark tables of docs/benchmarks.md are their JSON's."""

import os

from experiments import docs_tables

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_the_benchmark_page_holds_the_generated_tables():
    with open(os.path.join(ROOT, docs_tables.PAGE)) as f:
        text = f.read()
    assert docs_tables.rewrite(text, ROOT) == text, "stale: python -m experiments.docs_tables"


def test_the_cpu_evaluation_row_is_read_from_its_json():
    table = docs_tables.render("eval_cpu", ROOT)
    row = next(ln for ln in table.splitlines() if ln.startswith("| `cpu`"))
    # bench.eval's own numbers: 151.12 episodes/min, 6.62 min per 1,000 (7.74 with compile).
    assert "| 151.1 | 6.6 (7.7) |" in row and "| lift_ball |" in row and "| 32 |" in row


def test_every_source_file_is_tracked_by_git():
    # A source that .gitignore hides exists here but not on a clone; the page would not build.
    import subprocess

    paths = sorted({s.path for t in docs_tables.TABLES.values() for s in t.sources})
    tracked = subprocess.run(
        ["git", "ls-files", "--", *paths], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    assert sorted(tracked) == paths
