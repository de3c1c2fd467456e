"""Executes notebooks/01_quickstart.ipynb and 02_interfaces.ipynb in tiny mode.

Each notebook runs top to bottom in a fresh ``python3`` kernel (ipykernel's own kernel
spec, which jupyter_client starts with this interpreter) with ``PPI_NOTEBOOK_TINY=1`` and
``PPI_NOTEBOOK_WORKDIR`` in a temporary directory, notebook 02 after notebook 01 so that it
reuses 01's demonstrations and trained policy. The tests then check what the notebooks
printed and wrote: the expert succeeds, the store holds the demonstrations, the GIF
animates, the attention figure exists, the kernel ran this interpreter.

Most of the run is XLA compiling the real lift_ball env's MJX programs (two resets, two
batched rollouts) and the training step. The kernels share a persistent JAX compilation cache in
pytest's cache directory (or ``$JAX_COMPILATION_CACHE_DIR`` when set), so runs after the
first skip the XLA compilation; ``pytest -p no:cacheprovider`` runs without it.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from pathlib import Path

import jax
import nbclient
import nbformat
import numpy as np
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"
CELL_TIMEOUT_S = 600  # per cell; a cold compile of an MJX rollout takes about a minute
TINY_DEMOS = 2  # NUM_DEMOS of 01_quickstart in tiny mode


def kernel_env(workdir: Path, cache_dir: str | None) -> dict:
    env = dict(os.environ, PPI_NOTEBOOK_TINY="1", PPI_NOTEBOOK_WORKDIR=str(workdir))
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.pop("PPI_NOTEBOOK_RUN", None)  # notebook 02 must pick up notebook 01's run
    if cache_dir:
        env.setdefault("JAX_COMPILATION_CACHE_DIR", cache_dir)
    return env


def execute(name: str, workdir: Path, cache_dir: str | None) -> dict:
    """Runs one notebook; returns the executed notebook, its stdout and the wall time."""
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(
        notebook,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(workdir)}},  # the kernel's working directory
    )
    start = time.perf_counter()
    try:
        client.execute(env=kernel_env(workdir, cache_dir))
    finally:  # the executed copy (outputs included) helps when a cell fails
        nbformat.write(notebook, workdir / f"executed_{name}")
    wall_s = time.perf_counter() - start
    stdout = "".join(
        output.get("text", "")
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if output.get("output_type") == "stream" and output.get("name") == "stdout"
    )
    return {"notebook": notebook, "stdout": stdout, "wall_s": wall_s}


def displayed(notebook, mime: str) -> int:
    """How many outputs of the notebook carry ``mime`` data."""
    return sum(
        mime in output.get("data", {})
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
    )


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("notebooks")


@pytest.fixture(scope="module")
def cache_dir():
    """The compilation cache of the test processes (tests/conftest.py), for the kernels."""
    return jax.config.jax_compilation_cache_dir or None


@pytest.fixture(scope="module")
def quickstart(workdir, cache_dir):
    return execute("01_quickstart.ipynb", workdir, cache_dir)


@pytest.fixture(scope="module")
def interfaces(quickstart, workdir, cache_dir):
    return execute("02_interfaces.ipynb", workdir, cache_dir)


MAX_STORED_BYTES = 5_000_000


def test_notebooks_are_stored_executed_at_full_size():
    """A reader of the repository sees every output of a full-size run: each code cell
    ran, in order, in one kernel, not in tiny mode, and the file stays a few MB."""
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        notebook = nbformat.read(path, as_version=4)
        code = [cell for cell in notebook.cells if cell.cell_type == "code"]
        assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), path.name
        errors = [o for c in code for o in c.outputs if o.output_type == "error"]
        assert not errors, (path.name, errors[:1])
        text = "".join(o.get("text", "") for c in code for o in c.outputs)
        assert "tiny: False" in text, path.name
        assert path.stat().st_size < MAX_STORED_BYTES, path.name
    assert displayed(nbformat.read(NOTEBOOKS / "01_quickstart.ipynb", as_version=4),
                         "image/png") >= 3  # fmt: skip


def test_quickstart_runs_the_pipeline(quickstart, workdir):
    out = quickstart["stdout"]
    # The kernel is this interpreter (its prefix is this environment's), with no kernel
    # spec installed by hand.
    assert f"prefix: {sys.prefix}\n" in out
    assert "tiny: True" in out
    assert re.search(rf"expert success: 1\.00 \({TINY_DEMOS}/{TINY_DEMOS} episodes\)", out)

    run = workdir / "quickstart_tiny"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["expert_success"] == 1.0
    assert summary["train_step"] == 10
    assert summary["eval"]["num_episodes"] == 2
    assert 0.0 <= summary["eval"]["success_rate"] <= 1.0

    from envs_mjx import demos

    store = demos.read_demos(summary["demos"], load=False)
    assert store["num_episodes"] == TINY_DEMOS
    assert store["attrs"]["env_config"]["num_points"] == 2048  # the full-size env, tiny mode too
    assert (run / "train" / "training.png").stat().st_size > 1000

    from PIL import Image

    gif = Path(summary["video"])
    assert gif.parent == (run / "videos").resolve()
    with Image.open(gif) as image:
        assert image.format == "GIF" and image.n_frames > 1
    # Five figures (clouds, cameras, variant, expert, training curves) and the GIF, inline.
    assert displayed(quickstart["notebook"], "image/png") >= 5
    assert displayed(quickstart["notebook"], "image/gif") == 1
    print(f"01_quickstart: {quickstart['wall_s']:.0f} s")


def test_interfaces_uses_the_trained_policy_and_draws_attention(interfaces, workdir):
    out = interfaces["stdout"]
    assert "trained policy: " in out
    summary = json.loads((workdir / "interfaces_tiny" / "summary.json").read_text())
    assert summary["trained"]
    assert Path(summary["run"]) == (workdir / "quickstart_tiny" / "train").resolve()
    # Per picked frame: the pointflow error, and per keyframe the keypose errors.
    assert np.shape(summary["pointflow_error"]) == (2,) and len(summary["frames"]) == 2
    assert np.shape(summary["keypose_pos_error"]) == np.shape(summary["keypose_rot_error"])
    assert np.shape(summary["keypose_pos_error"]) == (2, 4)
    for name in ("pointflow_error", "keypose_pos_error", "keypose_rot_error"):
        values = np.asarray(summary[name])
        assert np.all(np.isfinite(values) & (values >= 0.0)), name
    shares = summary["scene_share"]
    assert {"pointflow", "keypose_left", "keypose_right"} <= set(shares)
    assert all(0.0 < s <= 1.0 + 1e-6 for s in shares.values())
    png = Path(summary["attention_png"])
    assert png.parent == (workdir / "interfaces_tiny").resolve()
    assert png.stat().st_size > 10_000
    assert displayed(interfaces["notebook"], "image/png") >= 4  # keyframes, interfaces, 2 maps
    print(f"02_interfaces: {interfaces['wall_s']:.0f} s")
