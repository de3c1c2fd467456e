"""Markdown table of a committed file of run summaries (e.g. docs/cpu_form_runs.json).

    python -m experiments.report_runs docs/cpu_form_runs.json

The file holds ``runs``: dicts with ``name``, ``success_rate``, ``episodes``,
``success_ci95``, ``val`` (the last validation record) and ``overrides``.
"""

from __future__ import annotations

import json
import sys


def table(report: dict) -> str:
    """The runs of ``report`` as a Markdown table, in file order."""
    lines = [
        "| run | success (95 % CI) | val loss: continuous position | val loss: keypose position |",
        "|---|---|---|---|",
    ]
    for r in report["runs"]:
        lo, hi = r["success_ci95"]
        n = round(r["success_rate"] * r["episodes"])
        lines.append(
            f"| {r['name']} | {100 * r['success_rate']:.1f} % ({n}/{r['episodes']}, "
            f"{100 * lo:.0f}-{100 * hi:.0f}) | {r['val']['val_action_pos']:.4f} | "
            f"{r['val']['val_keypose_pos']:.4f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    with open(argv[0]) as f:
        print(table(json.load(f)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
