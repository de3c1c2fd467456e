"""envs_mjx: a batched bimanual manipulation benchmark on MuJoCo MJX (pure JAX)."""

import contextlib as _contextlib
import io as _io
import re as _re
import sys as _sys

from envs_mjx import xla_workarounds

xla_workarounds.apply()  # before any JAX computation: XLA reads its flags once

# mujoco-mjx imports its optional Warp backend (``mujoco.mjx.warp``) when it is imported and,
# without the ``warp`` package (the JAX backend this benchmark uses needs none), print()s
# "Failed to import warp: No module named 'warp'" and the same for ``mujoco_warp`` to stdout.
# Exactly these two lines are dropped while ``mujoco.mjx`` is imported here; anything else
# printed then passes through, and so does any other reason for warp failing to import.
WARP_MISSING = _re.compile(r"Failed to import (warp|mujoco_warp): No module named 'warp'")


class _DropLines(_io.TextIOBase):
    """A text stream that forwards whole lines to ``target``, except those ``pattern`` matches."""

    def __init__(self, target, pattern: _re.Pattern):
        super().__init__()
        self._target = target
        self._pattern = pattern
        self._pending = ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        self._pending += text
        *lines, self._pending = self._pending.split("\n")
        for line in lines:
            if not self._pattern.fullmatch(line):
                self._target.write(line + "\n")
        return len(text)

    def finish(self) -> None:
        """Forwards an unterminated last line, if any."""
        if self._pending and not self._pattern.fullmatch(self._pending):
            self._target.write(self._pending)
        self._pending = ""
        self._target.flush()


def _import_mjx_quietly() -> None:
    if "mujoco.mjx" in _sys.modules:  # imported already: its lines, if any, are out
        return
    if _sys.stdout is None:  # no stdout to print to (e.g. pythonw)
        import mujoco.mjx  # noqa: F401

        return
    stream = _DropLines(_sys.stdout, WARP_MISSING)
    try:
        with _contextlib.redirect_stdout(stream):
            import mujoco.mjx  # noqa: F401
    finally:
        stream.finish()


_import_mjx_quietly()

from envs_mjx.base import State, episode_limit, vmap_env  # noqa: E402
from envs_mjx.registry import ALL_TASKS, load  # noqa: E402
from envs_mjx.rollout import rollout  # noqa: E402

__all__ = ["ALL_TASKS", "State", "episode_limit", "load", "rollout", "vmap_env"]
