"""Importing envs_mjx prints nothing about mujoco-mjx's optional Warp backend.

mujoco-mjx print()s "Failed to import warp: No module named 'warp'" (and the same for
``mujoco_warp``) when it is imported without the ``warp`` package; ``envs_mjx`` drops
exactly those lines and lets every other line through.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys

import envs_mjx

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_import_prints_no_warp_message():
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, "-c", "import envs_mjx; print('imported')"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    both = out.stdout + out.stderr
    assert "Failed to import warp" not in both, both
    assert "Failed to import mujoco_warp" not in both, both
    assert out.stdout.splitlines()[-1] == "imported"


def test_filter_drops_only_the_missing_warp_lines():
    target = io.StringIO()
    stream = envs_mjx._DropLines(target, envs_mjx.WARP_MISSING)
    print("Failed to import warp:", "No module named 'warp'", file=stream)
    print("Failed to import mujoco_warp:", "No module named 'warp'", file=stream)
    print("another line", file=stream)
    print("Failed to import warp:", "CUDA driver not found", file=stream)
    stream.write("no newline at the end")
    stream.finish()
    assert target.getvalue() == (
        "another line\nFailed to import warp: CUDA driver not found\nno newline at the end"
    )
