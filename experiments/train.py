"""Train a PPI policy on envs_mjx demonstrations, checkpoint it, evaluate it closed loop.

    python -m experiments.train                     # CPU demo: lift_ball, cpu preset
    python -m experiments.train --config=experiments/configs/ppi.py:push_box,paper \\
        --config.train.num_steps=50000 --workdir=runs/push_box

Steps: (1) if the demonstration store ``config.data.path`` is missing or holds
fewer than ``config.demos.num_episodes`` episodes, generate (or finish) it
with the task's scripted expert; (2) ``ppi_jax.train.train_and_evaluate``
(resumes automatically from ``--workdir``); (3) load the policy back from the
directory alone (``ppi_jax.policy.load_policy``), roll out
``config.eval.num_episodes`` episodes with ``envs_mjx.rollout`` and print the
success rate with a 95 % Wilson interval; ``workdir/eval.json`` keeps it.
The config is checked before any work: unknown keys or bad values stop with
a message naming them, and so does a store of another task (its ``task``
attribute), a damaged store or run directory, or a resumed run whose store
changed since its first checkpoint (``workdir/store.json``): one ``error: ...``
line and exit status 2 (``ppi_jax.errors``); a traceback means a bug.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import sys
import time

import ml_collections
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

from experiments.configs import ppi as ppi_configs
from ppi_jax import errors
from ppi_jax.evaluation import wilson_interval  # noqa: F401  (re-exported)

CONFIG_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", "ppi.py")
# Without --config, ml_collections loads the default config, overrides included, while
# the flag is defined: a misspelt --config.x.y fails here, and main() reports it.
_CONFIG_ERROR: Exception | None = None
try:
    _CONFIG = config_flags.DEFINE_config_file(
        "config", f"{CONFIG_FILE}:{ppi_configs.DEFAULT_ARG}", "training config (file:arg)"
    )
except (AttributeError, KeyError, TypeError, ValueError) as _error:
    _CONFIG, _CONFIG_ERROR = None, _error
_WORKDIR = flags.DEFINE_string("workdir", "", "run directory (default: runs/<config.run_name>)")
_EVAL = flags.DEFINE_bool("eval", True, "evaluate closed loop after training")


# ------------------------------------------------------------------------ checks
def validate(config: ml_collections.ConfigDict) -> None:
    """Everything ``train_and_evaluate`` does not check: task, demos, eval sections."""
    from ppi_jax import train

    if "task" not in config or config.task not in ppi_configs.known_tasks():
        raise errors.ConfigError(
            f"config.task={config.get('task')!r}; valid: {ppi_configs.known_tasks()}"
        )
    reference = ppi_configs.get_config(f"{config.task},cpu")
    extra = sorted(set(config.keys()) - set(reference.keys()))
    if extra:
        raise errors.ConfigError(
            f"unknown config key(s) {extra}; valid: {sorted(reference.keys())}"
        )
    for section in ("demos", "eval"):
        train.check_keys(config[section], reference[section], f"{section}.")
    train.validate_config(config)
    d, e = config.demos, config.eval
    for name in ("num_episodes", "batch", "settle_steps", "num_points"):
        _positive_int(d[name], f"demos.{name}")
    scales = d.get("size_scales", ())
    if not isinstance(scales, tuple | list) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) and x > 0 for x in scales
    ):
        raise errors.ConfigError(
            f"config.demos.size_scales must be a list of positive size factors, got {scales!r}"
        )
    if d.num_points < config.model.num_points:
        raise errors.ConfigError(
            f"config.demos.num_points={d.num_points} < model.num_points="
            f"{config.model.num_points}: the trainer subsamples the stored clouds"
        )
    for name in ("num_episodes", "replan_every"):
        _positive_int(e[name], f"eval.{name}")
    epochs = config.train_epochs
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 0:
        raise errors.ConfigError(f"config.train_epochs must be an int >= 0, got {epochs!r}")
    if e.replan_every >= config.model.horizon:
        raise errors.ConfigError(
            f"config.eval.replan_every={e.replan_every} must be < model.horizon="
            f"{config.model.horizon} (index 0 of a chunk is the current pose)"
        )
    if e.which not in ("best", "best_success", "latest"):
        raise errors.ConfigError(
            f"config.eval.which={e.which!r}; valid: best, best_success, latest"
        )
    if e.which == "best_success" and not config.train.eval_every:
        raise errors.ConfigError(
            "config.eval.which='best_success' needs config.train.eval_every > 0 "
            "(success is only known for checkpoints evaluated during training)"
        )
    _positive_int(e.train_episodes, "eval.train_episodes")
    if e.sampler not in ("", "ddpm", "ddim"):
        raise errors.ConfigError(f"config.eval.sampler={e.sampler!r}; valid: '', ddpm, ddim")
    for name in ("max_steps", "num_inference_steps", "seed"):
        if not isinstance(e[name], int) or e[name] < 0:
            raise errors.ConfigError(f"config.eval.{name} must be an int >= 0, got {e[name]!r}")


def _positive_int(value, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise errors.ConfigError(f"config.{name} must be a positive int, got {value!r}")


# ------------------------------------------------------------------------- steps
def committed_episodes(path: str) -> int:
    """Episodes committed in a demo store (0 if there is none).

    An existing store is checked first (``ppi_jax.data.inspect_store``: format,
    array lengths, chunk files); a damaged one raises errors.StoreError naming it.
    """
    from ppi_jax import data

    if not os.path.exists(path):
        return 0
    return len(data.inspect_store(path)["episode_ends"])


def check_store_task(config, env=None) -> None:
    """Refuses a store made in another task than the one the run trains and evaluates.

    The task is the env's (``env.name``) when one is given, else ``config.task``;
    the store's is its ``task`` attribute, for ``data.path`` and each of
    ``data.extra_paths``. No store yet: nothing to check.
    """
    wanted = env.name if env is not None else config.task
    for path in (config.data.path, *config.data.get("extra_paths", ())):
        _check_one_store_task(path, wanted)


def _check_one_store_task(path: str, wanted: str) -> None:
    from ppi_jax import data

    if not os.path.exists(path):
        return
    stored = data.open_store(path)[1].get("task")
    if stored != wanted:
        held = "no task attribute" if stored is None else f"{stored!r} demonstrations"
        raise errors.StoreError(
            f"{path} holds {held} but the run trains {wanted!r} (config.task): point "
            f"--config.data.path at a {wanted} store (a path with no store is generated "
            "there), or use the config of the store's task"
        )


def size_store_path(path: str, scale: float) -> str:
    """Where the demonstrations of object size ``scale`` go beside the store ``path``:
    ``data/lift_ball.zarr``, 0.9 -> ``data/lift_ball_size0.9.zarr``."""
    root, ext = os.path.splitext(os.path.normpath(path))
    return f"{root}_size{float(scale):g}{ext}"


def size_stores(config) -> list[tuple[str, float]]:
    """``(path, size scale)`` of every store the run trains on: ``data.path`` at scale 1,
    then one store per ``demos.size_scales`` entry other than 1 (its own object size)."""
    scales = [float(s) for s in config.demos.get("size_scales", ())]
    return [(config.data.path, 1.0)] + [
        (size_store_path(config.data.path, s), s) for s in dict.fromkeys(scales) if s != 1.0
    ]


def with_size_stores(config):
    """``config`` with ``data.extra_paths`` naming the stores of ``demos.size_scales``
    (unchanged when there are none)."""
    extra = [path for path, _ in size_stores(config)[1:]]
    if not extra:
        return config
    if tuple(config.data.extra_paths) not in ((), tuple(extra)):
        raise errors.ConfigError(
            f"config.demos.size_scales makes the extra stores {extra}, but "
            f"config.data.extra_paths names {list(config.data.extra_paths)}: set one of them"
        )
    out = ml_collections.ConfigDict(config.to_dict())
    out.data.extra_paths = tuple(extra)
    out.lock()
    return out


def with_epoch_budget(config):
    """``config`` with ``train.num_steps`` set from ``train_epochs`` (unchanged when 0).

    Steps = ceil(train_epochs * training-split frames / batch size), from the store's
    episode ends and the trainer's own split (``data.split_episodes``), so the same
    store and config always give the same number (and a resumed run matches).
    """
    if not config.train_epochs:
        return config
    from ppi_jax import data

    per_store = int(config.data.get("episodes_per_store", 0))
    lengths = []
    for path in (config.data.path, *config.data.get("extra_paths", ())):
        ends = np.asarray(data.inspect_store(path)["episode_ends"])
        ends = ends[:per_store] if per_store > 0 else ends
        lengths.append(np.diff(np.concatenate([[0], ends])))
    lengths = np.concatenate(lengths)
    train_eps, _ = data.split_episodes(len(lengths), config.data.val_fraction, int(config.seed))
    frames = int(lengths[train_eps].sum())
    steps = math.ceil(config.train_epochs * frames / config.train.batch_size)
    out = ml_collections.ConfigDict(config.to_dict())
    out.train.num_steps = steps
    out.lock()
    return out


@contextlib.contextmanager
def store_lock(path: str):
    """Holds an exclusive lock on ``<path>.lock`` (``fcntl.flock``): processes that
    make the same store take turns instead of appending episodes side by side."""
    lock = os.path.abspath(path) + ".lock"
    os.makedirs(os.path.dirname(lock), exist_ok=True)
    with open(lock, "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def ensure_demos(config, env=None, log=print) -> None:
    """Generates (or completes) each store of :func:`size_stores` short of episodes.

    ``demos.num_episodes`` each, or ``data.episodes_per_store`` where that is smaller
    (the trainer reads no more). Under :func:`store_lock`: a second process wanting
    the same store waits, then finds it complete.
    """
    d = config.demos
    wanted = int(d.num_episodes)
    per_store = int(config.data.get("episodes_per_store", 0))
    for path, scale in size_stores(config):
        num = min(wanted, per_store) if per_store > 0 and scale != 1.0 else wanted
        if committed_episodes(path) >= num or not d.generate:
            continue
        with store_lock(path):
            _make_demos(config, path, num, scale, env, log)


def scaled_env(config, scale: float, env=None):
    """The demonstrations' env: ``env`` (when None, the task's with the demos' cloud
    size) with the tracked object's size (``TaskDef.size_keys``) times ``scale``."""
    from envs_mjx import registry, variants

    if scale == 1.0:
        return env or registry.load(config.task, num_points=int(config.demos.num_points))
    base = registry.default_config(config.task) if env is None else env.config
    if env is None:
        base.num_points = int(config.demos.num_points)
    task = registry.task_def(config.task)
    return registry.load(config.task, config=variants.scale_sizes(base, task.size_keys, scale))


def _make_demos(config, path: str, num_episodes: int, scale: float, env, log) -> None:
    d = config.demos
    have = committed_episodes(path)
    if have >= num_episodes:
        return
    from envs_mjx import demos

    env = scaled_env(config, scale, env)
    log(f"generating {num_episodes} {config.task} demonstrations into {path} (have {have})")
    start = time.perf_counter()
    summary = demos.generate_demos(
        env, path, num_episodes, seed=d.seed, batch=d.batch, settle_steps=d.settle_steps
    )
    if not summary["complete"]:
        raise RuntimeError(
            f"the expert produced only {summary['num_episodes']} of {num_episodes} "
            f"successful episodes in {summary['attempts']} attempts"
        )
    log(f"demonstrations ready in {time.perf_counter() - start:.0f} s")


def eval_env(config):
    """The env the demonstrations were made in (the store's env_config), or the task default."""
    from experiments import bridge

    return bridge.make_env(config.task, run_config=config)


def evaluate(config, workdir: str, env=None, log=print) -> dict:
    """Closed-loop success of the policy in ``workdir``; writes ``workdir/eval.json``.

    The same code path as ``python -m experiments.evaluate`` (``evaluate_policy``),
    in batches of ``bridge.default_batch_size``; besides the success rate the report has
    the harness's steps to success, interface errors and hand-table contacts, and
    under ``summary`` the harness's whole summary.
    """
    from experiments import bridge
    from ppi_jax.evaluation import keyframe_rule

    e = config.eval
    env = env or eval_env(config)
    rollout_policy, params = bridge.ppi_policy(
        workdir, env, config, which=e.which, ema=e.ema, sampler=e.sampler or None,
        steps=e.num_inference_steps or None,
    )  # fmt: skip
    max_steps = e.max_steps or env.max_episode_steps
    result = bridge.evaluate_policy(
        env, rollout_policy, params, num_episodes=e.num_episodes, max_steps=max_steps,
        replan_every=e.replan_every, seed=e.seed,
        settle_steps=config.demos.settle_steps, rule=keyframe_rule(config.data),
    )  # fmt: skip
    summary, wall = result["summary"], result["wall_s"]
    lo, hi = summary["success_ci95"]
    report = {
        "task": config.task,
        "num_episodes": summary["num_episodes"],
        "success_rate": summary["success_rate"],
        "success_ci95": [lo, hi],
        "final_success_rate": summary["final_success_rate"],
        "max_steps": int(max_steps),
        "replan_every": int(e.replan_every),
        "checkpoint": e.which,
        "wall_s": wall,
        **{k: summary[k] for k in ("mean_steps_to_success", "pointflow_error",
                                   "keypose_pos_error", "keypose_rot_error",
                                   "table_contacts_per_episode")},
        "summary": summary,  # the harness's whole summary (medians, counts)
    }  # fmt: skip
    errors.write_json_atomic(os.path.join(workdir, "eval.json"), report, indent=2)
    log(
        f"{config.task}: success {100 * report['success_rate']:.1f}% "
        f"({summary['successes']}/{summary['num_episodes']}, "
        f"95% CI {100 * lo:.0f}-{100 * hi:.0f}%) in {wall:.0f} s"
    )
    return report


# The in-training evaluations draw their episodes from this offset of eval.seed, so
# the checkpoint picked by success is not picked on the final evaluation's episodes.
TRAIN_EVAL_SEED_OFFSET = 7919


def success_evaluator(config, env=None):
    """``evaluate(policy, params, step)`` for ``train_and_evaluate``: closed-loop success.

    Runs ``config.eval.train_episodes`` episodes through the harness
    (``experiments.bridge``: one jitted rollout, compiled once and reused at
    every evaluation) and returns ``success_rate``, ``final_success_rate``,
    ``episodes`` and ``eval_s``.
    """
    from experiments import bridge
    from ppi_jax.data import input_crop
    from ppi_jax.evaluation import keyframe_rule

    e = config.eval
    env = env or eval_env(config)
    crop = input_crop(config.data)

    def evaluate_fn(policy, params, step):
        del step
        rollout_policy = bridge.rollout_policy(
            policy, env, crop=crop, sampler=e.sampler or None, steps=e.num_inference_steps or None
        )  # fmt: skip
        result = bridge.evaluate_policy(
            env, rollout_policy, params, num_episodes=e.train_episodes,
            max_steps=e.max_steps or env.max_episode_steps, replan_every=e.replan_every,
            seed=e.seed + TRAIN_EVAL_SEED_OFFSET, batch_size=e.train_episodes,
            settle_steps=config.demos.settle_steps, rule=keyframe_rule(config.data),
        )  # fmt: skip
        summary = result["summary"]
        return {
            "success_rate": summary["success_rate"],
            "final_success_rate": summary["final_success_rate"],
            "episodes": summary["num_episodes"],
            "eval_s": result["wall_s"],
        }

    return evaluate_fn


def _fmt(value, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def run(config, workdir: str, *, do_eval: bool = True, env=None, log=print) -> dict:
    """demos -> train -> evaluate; returns ``{"train": summary, "eval": report, times}``."""
    from ppi_jax import train

    validate(config)
    config = with_size_stores(config)
    start = time.perf_counter()
    check_store_task(config, env)
    ensure_demos(config, env=env, log=log)
    check_store_task(config, env)
    if config.train_epochs:
        config = with_epoch_budget(config)
        log(f"{config.train_epochs} epochs of the training split: {config.train.num_steps} steps")
    t_demos = time.perf_counter()
    evaluate_fn = success_evaluator(config, env) if config.train.eval_every else None
    summary = train.train_and_evaluate(config, workdir, evaluate=evaluate_fn)
    t_train = time.perf_counter()
    from ppi_jax import plots

    log(f"training curves: {plots.plot_training(workdir, title=config.run_name)}")
    log(
        f"trained to step {summary['step']}: train loss {_fmt(summary['train_loss'])}, "
        f"val loss {_fmt(summary['val_loss'])}, best step {summary['best_step']}, "
        f"{_fmt(summary['samples_per_s'], 1)} samples/s, {t_train - t_demos:.0f} s"
    )
    out = {"train": summary, "demos_s": t_demos - start, "train_s": t_train - t_demos}
    if do_eval:
        out["eval"] = evaluate(config, workdir, env=env, log=log)
    out["total_s"] = time.perf_counter() - start
    log(f"total {out['total_s']:.0f} s")
    return out


def _config_flag_error(error: BaseException, argv) -> str:
    """One line for a --config flag that does not parse, with ml_collections' suggestion."""
    inner = error
    while inner.args and isinstance(inner.args[0], BaseException):
        inner = inner.args[0]  # AttributeError(KeyError("'key'\nDid you mean ..."))
    if isinstance(inner, KeyError) and inner.args:
        text = errors.one_line(str(inner.args[0]))  # "'key' Did you mean ...?"
        key = text.split("'")[1] if text.count("'") >= 2 else ""
        flags_given = [a.split("=", 1)[0] for a in argv if a.lstrip("-").startswith("config.")]
        flag = next((f for f in flags_given if key in f.lstrip("-").split(".")[1:]), None)
        where = f" in {flag}" if flag else ""
        hint = text.split("' ", 1)[1] if "' " in text else ""
        return f"unknown config key {key!r}{where}" + (f": {hint}" if hint else "")
    lines = [line.strip() for line in str(inner).splitlines() if line.strip()]
    if any(line.startswith("Traceback") for line in lines):
        # A config file that raised: its flag, then the exception's last line.
        return f"{lines[0].split(': Error whilst', 1)[0]}: {lines[-1]}"
    return " ".join(lines)


def parse_flags(argv):
    """absl's flag parsing, with a bad --config flag reported as one ``error:`` line (exit 2)."""
    from absl import flags

    try:
        if _CONFIG_ERROR is not None:
            raise _CONFIG_ERROR
        return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, TypeError, ValueError) as error:
        print(f"error: {_config_flag_error(error, argv)}", file=sys.stderr)
        sys.exit(2)


def main(argv) -> int:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    # Orbax logs every save and restore at INFO through absl; keep the console readable.
    logging.set_verbosity(logging.WARNING)
    try:  # ml_collections raises a config file's loading error on first use
        config = _CONFIG.value
        config.keys()
        workdir = _WORKDIR.value or os.path.join("runs", config.run_name)
    except (OSError, AttributeError, KeyError, TypeError, ValueError) as error:
        print(f"error: --config: {_config_flag_error(error, sys.argv)}", file=sys.stderr)
        return 2
    try:
        validate(config)
        run(config, workdir, do_eval=_EVAL.value)
    except errors.UserError as error:  # a bad config, store or run directory: named
        print(f"error: {errors.one_line(error)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags)
