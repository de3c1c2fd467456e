"""Orbax checkpoints of training runs: keep the last and the best, resume, restore params.

Layout of a run directory (``workdir``)::

  workdir/config.json          the full training config
  workdir/model_config.json    the model config   } ``policy.save_policy_spec``:
  workdir/normalizer.json      the normaliser     } enough to rebuild the policy
  workdir/metrics.jsonl        one JSON line per log step / validation
  workdir/store.json           the training store's identity (``data.store_identity``)
  workdir/checkpoints/<step>/  Orbax composite checkpoints with items
      params       the raw weights                  (StandardSave)
      ema_params   the EMA weights                  (StandardSave)
      opt_state    the optimizer state              (StandardSave)
      progress     {"step", "val_loss", ...}        (JsonSave)

Separate items let ``load_policy`` read one set of weights without knowing
the optimizer's state structure.

Saves are atomic (Orbax writes a temporary directory and renames it when the
save has committed; an interrupted save leaves only a temporary directory,
which is removed on the next start). The manager keeps the latest step, the
step with the lowest ``val_loss`` and, when the trainer evaluates closed-loop
success, the step with the highest ``success_rate``. Restoring always goes against an abstract
state (``jax.eval_shape``), so arrays come back with the right shapes, dtypes
and shardings without building a throwaway state first.

A step that does not restore (a truncated data file or manifest, an emptied
progress item) gives way to the newest step that does, with a warning naming
it: ``restore_newest_training`` when resuming (the trainer then moves the bad
steps to ``workdir/unreadable_checkpoints/``, ``set_aside``) and
``restore_params`` for ``load_policy``. The JSON files beside the checkpoints
are written atomically (``errors.write_json_atomic``).
"""

from __future__ import annotations

import os
import shutil
import sys
import warnings
from typing import Any

import orbax.checkpoint as ocp

from ppi_jax import errors

CHECKPOINT_DIR = "checkpoints"
BEST_METRIC = "val_loss"
SUCCESS_METRIC = "success_rate"  # closed-loop success, when the trainer evaluates it


def checkpoint_dir(workdir: str) -> str:
    return os.path.join(os.path.abspath(workdir), CHECKPOINT_DIR)


def make_manager(
    workdir: str, *, read_only: bool = False, async_save: bool = True
) -> ocp.CheckpointManager:
    """A manager keeping the latest checkpoint, the best by ``val_loss`` (lowest)
    and the best by ``success_rate`` (highest; only among evaluated checkpoints)."""
    keep = ocp.checkpoint_managers.AnyPreservationPolicy(
        [
            ocp.checkpoint_managers.LatestN(1),
            ocp.checkpoint_managers.BestN(
                get_metric_fn=lambda m: -float(m[BEST_METRIC]),
                n=1,
                keep_checkpoints_without_metrics=False,
            ),
            ocp.checkpoint_managers.BestN(
                # Unevaluated checkpoints rank last; among equal rates the later one wins.
                get_metric_fn=lambda m: float(m.get(SUCCESS_METRIC, -1.0)),
                n=1,
                keep_checkpoints_without_metrics=False,
            ),
        ]
    )
    directory = checkpoint_dir(workdir)
    if read_only and not os.path.isdir(directory):
        raise errors.MissingRunError(f"{directory}: no checkpoints (is {workdir} a training run?)")
    # A reader is not flagged read_only (Orbax then warns about overridden
    # options on every load); it never saves, so it never deletes either.
    options = ocp.CheckpointManagerOptions(
        preservation_policy=keep,
        best_fn=lambda m: float(m[BEST_METRIC]),
        best_mode="min",
        cleanup_tmp_directories=not read_only,
        enable_async_checkpointing=async_save and not read_only,
        create=not read_only,
    )
    return ocp.CheckpointManager(directory, options=options)


def save(
    manager: ocp.CheckpointManager,
    step: int,
    params: Any,
    opt_state: Any,
    ema_params: Any,
    progress: dict,
) -> bool:
    """Saves one step; ``progress`` must hold a finite ``val_loss`` (ranks the best)
    and may hold ``success_rate`` (ranks the best by success)."""
    if BEST_METRIC not in progress:
        raise ValueError(f"progress needs {BEST_METRIC!r} to rank checkpoints; got {progress}")
    metrics = {BEST_METRIC: float(progress[BEST_METRIC])}
    if progress.get(SUCCESS_METRIC) is not None:
        metrics[SUCCESS_METRIC] = float(progress[SUCCESS_METRIC])
    args = ocp.args.Composite(
        params=ocp.args.StandardSave(params),
        ema_params=ocp.args.StandardSave(ema_params),
        opt_state=ocp.args.StandardSave(opt_state),
        progress=ocp.args.JsonSave({"step": int(step), **progress}),
    )
    return manager.save(int(step), args=args, metrics=metrics, force=True)


def restore_training(
    manager: ocp.CheckpointManager, abstract: dict, step: int | None = None
) -> tuple[dict, dict]:
    """Restores a full training state.

    Args:
      abstract: ``{"params", "opt_state", "ema_params"}`` of ShapeDtypeStructs
        (with shardings), e.g. from ``jax.eval_shape``.
      step: which step (default: the latest).
    Returns:
      (``{"params", "opt_state", "ema_params", "step"}``, the progress dict).
    """
    step = manager.latest_step() if step is None else int(step)
    if step is None:
        raise errors.MissingRunError(f"{manager.directory}: no checkpoint to restore")
    names = ("params", "opt_state", "ema_params")
    out = manager.restore(
        step,
        args=ocp.args.Composite(
            progress=ocp.args.JsonRestore(),
            **{name: ocp.args.StandardRestore(abstract[name]) for name in names},
        ),
    )
    progress = dict(out["progress"])
    state = {name: out[name] for name in names}
    state["step"] = int(progress["step"])
    return state, progress


def read_progress(manager: ocp.CheckpointManager, step: int) -> dict:
    """The ``progress`` item of a saved step (``step``, ``val_loss``, maybe ``success_rate``)."""
    out = manager.restore(int(step), args=ocp.args.Composite(progress=ocp.args.JsonRestore()))
    return dict(out["progress"])


def best_success_step(manager: ocp.CheckpointManager) -> int:
    """The saved step with the highest ``success_rate`` (the later one on ties); a step
    whose progress item does not read is skipped with a warning."""
    rated = {}
    for step in manager.all_steps():
        try:
            progress = read_progress(manager, step)
        except Exception as error:  # noqa: BLE001 -- a damaged step is skipped, by name
            warnings.warn(
                f"{manager.directory}: the progress of checkpoint step {step} does not "
                f"read ({_failure(error)}); skipping that step",
                stacklevel=2,
            )
            continue
        rate = progress.get(SUCCESS_METRIC)
        if rate is not None:
            rated[step] = float(rate)
    if not rated:
        raise errors.RunDirError(
            f"{manager.directory}: no checkpoint has a {SUCCESS_METRIC} (train with "
            "train.eval_every > 0 and an evaluate function)"
        )
    return max(rated, key=lambda s: (rated[s], s))


def resolve_step(manager: ocp.CheckpointManager, which: str | int = "best") -> int:
    """A saved step: ``"best"`` (lowest val_loss), ``"best_success"`` (highest
    closed-loop success), ``"latest"`` or an explicit step."""
    steps = manager.all_steps()
    if not steps:
        raise errors.MissingRunError(f"{manager.directory}: no checkpoints")
    if which == "best":
        best = manager.best_step()
        return manager.latest_step() if best is None else best
    if which == "best_success":
        return best_success_step(manager)
    if which == "latest":
        return manager.latest_step()
    if isinstance(which, int) and not isinstance(which, bool):
        if which not in steps:
            raise errors.RunDirError(
                f"{manager.directory}: no checkpoint at step {which}; have {steps}"
            )
        return which
    raise errors.ArgumentError(
        f"which={which!r}; valid: 'best', 'best_success', 'latest' or a step in {steps}"
    )


def _failure(error: BaseException) -> str:
    """A restore failure in a few words (TensorStore's messages run to pages)."""
    text = errors.one_line(error)
    return f"{type(error).__name__}: {text[:240]}{'...' if len(text) > 240 else ''}"


def _drop_closed_loop_callbacks() -> None:
    """Silences the ``RuntimeError('Event loop is closed')`` TensorStore callbacks raise
    after a failed restore (reads of the other arrays finish once Orbax's event loop is
    gone; Python prints each one as an ignored exception). Every other unraisable
    exception still reaches the previous ``sys.unraisablehook``."""
    previous = sys.unraisablehook
    if getattr(previous, "drops_closed_loop_callbacks", False):
        return

    def hook(unraisable):
        error = unraisable.exc_value
        if isinstance(error, RuntimeError) and str(error) == "Event loop is closed":
            return
        previous(unraisable)

    hook.drops_closed_loop_callbacks = True
    sys.unraisablehook = hook


def _newest_that_restores(manager: ocp.CheckpointManager, steps: list[int], restore):
    """``(restore(step), step, unreadable)`` for the first step of ``steps`` that restores.

    Each step that fails is warned about by name; when none restores, RunDirError
    lists every failure.
    """
    failures = []
    for step in steps:
        try:
            out = restore(step)
        except Exception as error:  # noqa: BLE001 -- Orbax/TensorStore raise many types
            _drop_closed_loop_callbacks()
            failures.append((step, error))
            continue
        for bad, error in failures:
            warnings.warn(
                f"{manager.directory}: checkpoint step {bad} does not restore "
                f"({_failure(error)}); using step {step}, the newest that does",
                stacklevel=3,
            )
        return out, step, [bad for bad, _ in failures]
    details = "; ".join(f"step {s} does not restore ({_failure(e)})" for s, e in failures)
    raise errors.RunDirError(f"{manager.directory}: no checkpoint restores: {details}") from (
        failures[0][1] if failures else None
    )


def restore_newest_training(
    manager: ocp.CheckpointManager, abstract: dict
) -> tuple[dict, dict, list[int]]:
    """:func:`restore_training` of the newest step that restores.

    A step that fails (a truncated data file or manifest, an empty progress item)
    is skipped with a warning naming it.

    Returns:
      (state, progress, the newer steps that did not restore).
    """
    steps = sorted(manager.all_steps(), reverse=True)
    if not steps:
        raise errors.MissingRunError(f"{manager.directory}: no checkpoint to restore")
    (state, progress), _, unreadable = _newest_that_restores(
        manager, steps, lambda s: restore_training(manager, abstract, s)
    )
    return state, progress, unreadable


UNREADABLE_DIR = "unreadable_checkpoints"


def set_aside(workdir: str, steps) -> list[str]:
    """Moves checkpoint steps out of ``workdir/checkpoints`` into
    ``workdir/unreadable_checkpoints`` (kept for inspection, out of the manager's way);
    returns their new paths. Close any manager of ``workdir`` first."""
    target_dir = os.path.join(os.path.abspath(workdir), UNREADABLE_DIR)
    os.makedirs(target_dir, exist_ok=True)
    moved = []
    for step in steps:
        source = os.path.join(checkpoint_dir(workdir), str(int(step)))
        target, n = os.path.join(target_dir, str(int(step))), 1
        while os.path.exists(target):
            target, n = os.path.join(target_dir, f"{int(step)}-{n}"), n + 1
        shutil.move(source, target)
        warnings.warn(f"moved the unreadable checkpoint step {step} to {target}", stacklevel=2)
        moved.append(target)
    return moved


def restore_params(
    workdir: str, abstract_params: Any, which: str | int = "best", ema: bool = True
) -> tuple[Any, int]:
    """Restores the (EMA) weights of a run without its optimizer state.

    When the step ``which`` names ("best", "best_success", "latest") does not
    restore, the newest other step that does is used, with a warning naming the
    bad step; an explicit step number is restored or refused (RunDirError).

    Returns (params, step).
    """
    manager = make_manager(workdir, read_only=True)
    try:
        step = resolve_step(manager, which)
        name = "ema_params" if ema else "params"
        args = ocp.args.Composite(**{name: ocp.args.StandardRestore(abstract_params)})
        steps = [step]
        if isinstance(which, str):
            steps += [s for s in sorted(manager.all_steps(), reverse=True) if s != step]
        params, step, _ = _newest_that_restores(
            manager, steps, lambda s: manager.restore(s, args=args)[name]
        )
    finally:
        manager.close()
    return params, step
