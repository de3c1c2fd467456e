"""The Markdown table of committed run summaries."""

import json
import os

from experiments import report_runs

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def test_table_rows_come_from_the_file():
    report = {"runs": [dict(name="a", success_rate=0.5, episodes=64, success_ci95=[0.38, 0.62],
                            val=dict(val_action_pos=0.1, val_keypose_pos=0.2))]}  # fmt: skip
    rows = report_runs.table(report).splitlines()
    assert rows[2] == "| a | 50.0 % (32/64, 38-62) | 0.1000 | 0.2000 |"
    with open(os.path.join(ROOT, "docs", "cpu_form_runs.json")) as f:
        committed = json.load(f)
    assert len(report_runs.table(committed).splitlines()) == 2 + len(committed["runs"])
