"""Per-step traces of closed-loop episodes: what the hands held and how high the object went.

Success and milestones say whether an episode got somewhere; a trace says how it failed.
An evaluation with ``trace=K`` (``python -m experiments.evaluate --trace K``) keeps, for its
first K episodes, the simulator's record of every env step (the ground truth of
``envs_mjx.metrics.ground_truth_step``) plus the grasp welds (``state.info["grasp"]``, which
hand holds which object) and the policy's predicted keyposes and pointflow at each of its
calls, and reduces each to a few numbers (:func:`trace_summary`): how
far the tracked object was lifted and when, when both hands first held it, how long each
held it and whether a gripper was commanded open while holding. :func:`write_traces` keeps
the arrays (``.npz``), :func:`plot_traces` draws them. Logging is output only: the scores
do not change.
"""

from __future__ import annotations

import functools
import math
import os

import numpy as np

from envs_mjx import metrics as env_metrics
from experiments.bridge.adapter import interface_predictions
from experiments.bridge.videos import recording_step_log

__all__ = [
    "TRACE_FIELDS",
    "episode_traces",
    "format_trace_summaries",
    "object_lift",
    "plot_traces",
    "step_log_for",
    "trace_summary",
    "write_traces",
]

# Per-step arrays of a trace: measured hand poses and openness, the executed action, the
# objects' poses ([xyz, qxyzw]) and, where the env has grasp welds, which hand holds what.
TRACE_FIELDS = ("proprio", "action", "object_pose", "grasp")
OPEN_THRESHOLD = 0.5  # commanded openness at or above this opens a gripper (envs_mjx.base)


def with_grasp(step_log):
    """``step_log`` plus ``grasp (2, n_objects)`` bool of the state the action was taken in,
    for envs whose state has grasp welds (``info["grasp"]``)."""

    def traced(state, action, next_state):
        out = dict(step_log(state, action, next_state))
        if "grasp" in state.info:
            out["grasp"] = state.info["grasp"]
        return out

    return traced


@functools.cache
def step_log_for(record: bool, trace: bool):
    """The rollout ``step_log`` of an evaluation: the ground truth, with geom poses for
    videos (``record``) and grasp welds for traces (``trace``). One function per pair, so
    the rollouts of one kind share their compiled program (``rollout_episodes`` keys it by
    the function's identity)."""
    base = recording_step_log if record else env_metrics.ground_truth_step
    return with_grasp(base) if trace else base


def episode_traces(result: dict, count: int) -> list[dict]:
    """The traces of the first ``count`` episodes of a rollout batch (host arrays).

    ``result``: ``rollout_episodes(..., step_log=step_log_for(record, True),
    carry_log=True)``. Each trace has the :data:`TRACE_FIELDS` the env logs, with axis T
    of the env steps (``proprio (T, 2, 8)``, ``action (T, 2, 8)``, ``object_pose (T, n,
    7)``, ``grasp (T, 2, n)``), the policy calls' env steps ``call_steps (P,)``, what the
    policy predicted at each call where it predicts it (``keyposes (P, 2, K, 8)``,
    ``pointflow (P, K, Nq, 3)``), and ``success ()`` / ``steps_to_success ()``.
    """
    log = result["step_log"]
    preds = interface_predictions(result["carry_log"]["carry"]) or {}
    traces = []
    for i in range(count):
        trace = {name: np.asarray(log[name][i]) for name in TRACE_FIELDS if name in log}
        for name in ("keyposes", "pointflow"):
            if preds.get(name) is not None:
                trace[name] = np.asarray(preds[name][i])
        trace["call_steps"] = np.asarray(result["carry_log"]["step"][i])
        trace["success"] = np.asarray(result["success"][i], bool)
        trace["steps_to_success"] = np.asarray(result["steps_to_success"][i], np.int64)
        traces.append(trace)
    return traces


def _first(mask: np.ndarray) -> int:
    """Index of the first True of a 1-d mask, -1 if none."""
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else -1


def object_lift(trace: dict, tracked_object: int) -> np.ndarray:
    """(T,) float64 height (m) of the tracked object above its height at step 0."""
    height = np.asarray(trace["object_pose"])[:, tracked_object, 2].astype(np.float64)
    return height - height[0]


def trace_summary(trace: dict, tracked_object: int) -> dict:
    """A few numbers that tell an episode's failure apart (pure numpy).

    Args:
      trace: one of :func:`episode_traces` (``object_pose (T, n, 7)``, ``action (T, 2, 8)``,
        optional ``grasp (T, 2, n)``).
      tracked_object: the index of the task's tracked object in ``object_pose``.

    Returns:
      dict: ``success``, ``steps_to_success``; ``lift_max`` (m) the highest height of the
      tracked object above its height at step 0 and ``lift_max_step`` its step,
      ``lift_final`` (m) at the last step; with grasp welds also ``held_steps`` [left,
      right] the steps each hand held the object, ``both_held_step`` the first step both
      did (-1 never), ``lift_max_both_held`` (m) the highest lift while both held it (NaN
      never), and ``open_while_held`` [left, right] the steps a hand held the object while
      its gripper was commanded open (openness >= 0.5).
    """
    lift = object_lift(trace, tracked_object)
    out = {
        "success": bool(trace["success"]),
        "steps_to_success": int(trace["steps_to_success"]),
        "lift_max": float(lift.max()),
        "lift_max_step": int(lift.argmax()),
        "lift_final": float(lift[-1]),
    }
    if "grasp" in trace:
        held = np.asarray(trace["grasp"], bool)[:, :, tracked_object]  # (T, 2)
        both = held.all(axis=1)
        commanded_open = np.asarray(trace["action"])[:, :, 7] >= OPEN_THRESHOLD
        out.update({
            "held_steps": held.sum(axis=0).astype(int).tolist(),
            "both_held_step": _first(both),
            "lift_max_both_held": float(lift[both].max()) if both.any() else math.nan,
            "open_while_held": (held & commanded_open).sum(axis=0).astype(int).tolist(),
        })  # fmt: skip
    return out


def format_trace_summaries(summaries: list[dict], name: str) -> str:
    """One line per traced episode (lifts in mm)."""

    def mm(value):
        return "n/a" if value is None or not math.isfinite(value) else f"{1e3 * value:.0f}"

    lines = [f"{name}: traces of {len(summaries)} episode(s)"]
    for i, s in enumerate(summaries):
        line = (f"  episode {i}: {'success' if s['success'] else 'failure'}, lift max "
                f"{mm(s['lift_max'])} mm at step {s['lift_max_step']}, final "
                f"{mm(s['lift_final'])} mm")  # fmt: skip
        if "held_steps" in s:
            line += (f"; held {s['held_steps'][0]}/{s['held_steps'][1]} steps (left/right), "
                     f"both from step {s['both_held_step']}, lift max while both held "
                     f"{mm(s['lift_max_both_held'])} mm, opened while held "
                     f"{s['open_while_held'][0]}/{s['open_while_held'][1]}")  # fmt: skip
        lines.append(line)
    return "\n".join(lines)


def write_traces(path: str, traces: list[dict]) -> str:
    """Writes the traces to one ``.npz`` (each field stacked over episodes, axis 0 =
    episode) atomically; returns ``path``."""
    if not traces:
        raise ValueError("no traces to write")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    arrays = {name: np.stack([t[name] for t in traces]) for name in traces[0]}
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path


def plot_traces(path: str, traces: list[dict], tracked_object: int, title: str = "",
                columns: int = 4) -> str:  # fmt: skip
    """One panel pair per episode, ``columns`` episodes a row: the tracked object's lift (m)
    above, each hand's commanded openness and its hold on the object below; policy calls as
    grey lines. Writes a PNG; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not traces:
        raise ValueError("no traces to plot")
    n = len(traces)
    cols = min(n, columns)
    rows = math.ceil(n / cols)
    size = (2.8 * cols + 0.6, 3.6 * rows + 0.5)
    ratios = {"height_ratios": [3, 2] * rows}
    fig, axes = plt.subplots(2 * rows, cols, figsize=size, squeeze=False, gridspec_kw=ratios)
    for ax in axes.ravel():
        ax.set_visible(False)
    for i, trace in enumerate(traces):
        top, bottom = axes[2 * (i // cols), i % cols], axes[2 * (i // cols) + 1, i % cols]
        top.set_visible(True), bottom.set_visible(True)
        lift = object_lift(trace, tracked_object)
        steps = np.arange(lift.shape[0])
        top.plot(steps, lift, color="k", lw=1.2)
        top.set_title(f"episode {i}: {'success' if trace['success'] else 'failure'}",
                      fontsize=9)  # fmt: skip
        for step in np.asarray(trace["call_steps"]).ravel():
            if step >= 0:
                top.axvline(step, color="0.85", lw=0.6, zorder=0)
        for hand, (label, colour) in enumerate((("left", "tab:blue"), ("right", "tab:orange"))):
            offset = 1.2 * hand
            bottom.plot(steps, offset + np.asarray(trace["action"])[:, hand, 7], color=colour,
                        lw=1.0, label=f"{label}: commanded openness")  # fmt: skip
            if "grasp" in trace:
                held = np.asarray(trace["grasp"], bool)[:, hand, tracked_object]
                bottom.fill_between(steps, offset, offset + held, step="post", color=colour,
                                    alpha=0.25, lw=0, label=f"{label}: holds")  # fmt: skip
        bottom.set_yticks([0.5, 1.7], ["left", "right"])
        bottom.set_xlabel("env step", fontsize=8)
        if i % cols == 0:
            top.set_ylabel("object lift (m)")
    handles, labels = axes[1, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
