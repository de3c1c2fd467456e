"""The errors a user causes and can fix, and JSON files that name themselves when broken.

Each error is a ValueError whose message names the file, key or argument at
fault. The command-line tools (``experiments/train.py``, ``evaluate.py``,
``generate_demos.py``) print a :class:`UserError` as one ``error: ...`` line
and exit with status 2; any other exception is a bug and keeps its traceback.

  ConfigError     a config key that does not exist, or a value out of range
  StoreError      a demonstration store that is missing, unreadable or inconsistent
  RunDirError     a run directory with missing, unreadable or mismatched files
  ArgumentError   a command-line argument out of range
  DivergedError   training metrics turned NaN or inf (lower the learning rate)

The "missing" variants are FileNotFoundErrors too, and :class:`DivergedError`
is a FloatingPointError, so callers that catch those keep working.

Every JSON file the project writes into a run directory goes through
:func:`write_json_atomic` (a temporary file in the same directory, then
``os.replace``), so a crash or a full disk leaves the old file or the new one,
never half of one; :func:`read_json` names the file when it does not parse.
"""

from __future__ import annotations

import json
import os
from typing import Any


class UserError(ValueError):
    """A problem with what the user gave; the message names the file, key or argument."""


class ConfigError(UserError):
    """A config key that does not exist, or a value of the wrong type or range."""


class StoreError(UserError):
    """A demonstration store that is unreadable or inconsistent."""


class MissingStoreError(StoreError, FileNotFoundError):
    """No demonstration store at the path."""


class RunDirError(UserError):
    """A run directory whose files are missing, unreadable or from another run."""


class MissingRunError(RunDirError, FileNotFoundError):
    """A run directory (or a file it needs) that does not exist."""


class ArgumentError(UserError):
    """A command-line argument out of range."""


class DivergedError(UserError, FloatingPointError):
    """Training metrics turned NaN or inf."""


def one_line(error: BaseException) -> str:
    """The message of ``error`` on one line (the ``error: ...`` line of the CLIs)."""
    return " ".join(part.strip() for part in str(error).splitlines() if part.strip())


def write_json_atomic(path: str, value: Any, **dump_kwargs) -> None:
    """Writes ``value`` as JSON to ``path`` through a temporary file and a rename."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".{os.path.basename(path)}.tmp{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            json.dump(value, f, **dump_kwargs)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_json(path: str, what: str = "file") -> Any:
    """The JSON value in ``path``; a file that does not parse raises RunDirError naming it.

    ``what`` says what the file is, for the message (e.g. "the run's config").
    """
    if not os.path.isfile(path):
        raise MissingRunError(f"{path}: no such file ({what})")
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise RunDirError(
            f"{path}: {what} is not valid JSON ({one_line(error)}); the file is damaged "
            "(a crash or a full disk): restore it, or start a new run directory"
        ) from error
