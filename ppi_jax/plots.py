"""Training curves of a run directory as a PNG: losses and closed-loop success against step.

``plot_training(workdir)`` reads ``workdir/metrics.jsonl`` (``ppi_jax.train``)
and writes ``workdir/training.png``: the training loss and the validation loss
(log scale, left) and, when the trainer evaluated it, the closed-loop success
rate (right axis), so one can see whether the lowest validation loss and the
highest success fall on the same checkpoint (REFERENCE: often they do not).
matplotlib is imported only here, and only its object API (``Figure``, no pyplot): drawing
changes no global backend, so inline plots in a notebook keep working.
"""

from __future__ import annotations

import json
import os


def read_curves(workdir: str) -> dict[str, tuple[list[int], list[float]]]:
    """``{"train_loss" | "val_loss" | "success_rate": (steps, values)}`` of a run."""
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: is {workdir} a training run?")
    curves: dict[str, tuple[list[int], list[float]]] = {}
    fields = {"train": ("loss", "train_loss"), "val": ("val_loss", "val_loss"),
              "eval": ("success_rate", "success_rate")}  # fmt: skip
    with open(path) as f:
        for line in f:
            if not line.strip():
                continue
            record = json.loads(line)
            field = fields.get(record.get("split"))
            if field is None or field[0] not in record:
                continue
            steps, values = curves.setdefault(field[1], ([], []))
            steps.append(int(record["step"]))
            values.append(float(record[field[0]]))
    return curves


def plot_training(workdir: str, out: str | None = None, title: str | None = None) -> str:
    """Writes the training curves of ``workdir`` to ``out`` (default ``workdir/training.png``)."""
    from matplotlib.figure import Figure

    curves = read_curves(workdir)
    if "train_loss" not in curves:
        raise ValueError(f"{workdir}/metrics.jsonl has no training records")
    out = out or os.path.join(workdir, "training.png")
    fig = Figure(figsize=(7, 4), dpi=120)
    ax = fig.subplots()
    ax.plot(*curves["train_loss"], color="tab:blue", label="train loss")
    if "val_loss" in curves:
        ax.plot(*curves["val_loss"], "o-", color="tab:orange", label="validation loss")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    handles, labels = ax.get_legend_handles_labels()
    top = ax  # the legend goes on the top-most axes, so no curve is drawn over it
    if "success_rate" in curves:
        ax2 = ax.twinx()
        steps, rates = curves["success_rate"]
        ax2.plot(steps, [100 * r for r in rates], "s-", color="tab:green", label="success")
        ax2.set_ylabel("closed-loop success (%)")
        ax2.set_ylim(-2, 102)
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
        top = ax2
    top.legend(handles, labels, loc="center right", fontsize=8)
    ax.set_title(title or os.path.basename(os.path.abspath(workdir)))
    fig.tight_layout()
    fig.savefig(out)
    return out
