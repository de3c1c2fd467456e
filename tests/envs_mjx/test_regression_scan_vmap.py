"""Regression test: ``jit(lax.scan(vmap(mjx.step)))`` finishes on CPU at large batch.

Every batched rollout of the benchmark has this shape. XLA's CPU runtime in
jax 0.10.x can deadlock in it: all threads end up waiting on futexes, CPU time
stops, the call never returns. It is random per execution and more likely at
larger batch. Measured on the 2-core dev machine with the scene below (10
steps per call, compiled once, executed repeatedly):

* jax 0.9.2: no hang in 40 calls at batch 256 and 40 at batch 1024;
* jax 0.10.0: hung in call 13 at batch 256;
* jax 0.10.1: 150 calls fine at batch 64; hung in call 16 at batch 128, and
  within 4-16 calls at batch 256 (also with --xla_cpu_use_xnnpack=false,
  --xla_cpu_multi_thread_eigen=false or synchronous dispatch); in another series of runs
  the first call at batch 256 hung in every try (also with YNNPACK fusions
  off or any --xla_cpu_small_while_loop_byte_threshold);
* jax 0.10.1 with --xla_cpu_enable_concurrency_optimized_scheduler=false:
  no hang (10 + 10 + 10 + 40 calls at batch 256, 15 at batch 1024), and none
  pinned to one core (taskset) either;
* jax 0.10.2: 150 calls fine at batch 64; hung in the first call at 128 and 256.

``envs_mjx`` sets that flag when imported (``envs_mjx.xla_workarounds``), so the
script below imports it first, like every entry point, and runs without the
flag in its environment: the test checks the workaround as shipped. pyproject
excludes 0.10.2 (reported hanging at batch >= 64 elsewhere). Each case
runs in a subprocess with a time limit, so a hang fails the test instead of
freezing the test run.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import pytest

from envs_mjx import xla_workarounds

TIME_LIMIT_S = 240
NUM_STEPS = 10

# A contact-rich little scene: free boxes and spheres dropped onto a plane and
# onto each other, so the step runs collision detection and the solver.
# argv: batch, number of calls of the compiled function.
SCRIPT = textwrap.dedent(
    f"""
    import sys

    import envs_mjx  # noqa: F401  (applies the XLA workaround before JAX starts)
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import mjx

    XML = '''
    <mujoco>
      <option timestep="0.005"/>
      <worldbody>
        <geom name="floor" type="plane" size="2 2 0.1"/>
        <body pos="0 0 0.12"><freejoint/><geom type="box" size="0.1 0.1 0.1"/></body>
        <body pos="0.05 0 0.4"><freejoint/><geom type="box" size="0.05 0.08 0.05"/></body>
        <body pos="0.3 0 0.1"><freejoint/><geom type="sphere" size="0.1"/></body>
        <body pos="0.3 0.02 0.35"><freejoint/><geom type="sphere" size="0.06"/></body>
      </worldbody>
    </mujoco>
    '''

    batch, calls = int(sys.argv[1]), int(sys.argv[2])
    mj_model = mujoco.MjModel.from_xml_string(XML)
    model = mjx.put_model(mj_model)
    rng = np.random.default_rng(0)
    qpos = np.tile(mj_model.qpos0, (batch, 1))
    qpos[:, 0:3] += rng.uniform(-0.02, 0.02, (batch, 3))  # distinct envs
    data = jax.vmap(lambda q: mjx.make_data(model).replace(qpos=q))(jnp.asarray(qpos))

    def run(data):
        step = jax.vmap(mjx.step, in_axes=(None, 0))
        return jax.lax.scan(lambda d, _: (step(model, d), None), data, length={NUM_STEPS})[0]

    compiled = jax.jit(run).lower(data).compile()
    for call in range(calls):  # the deadlock is random per call: give it chances
        out = jax.block_until_ready(compiled(data))
        print("call", call, flush=True)
    qpos = np.asarray(out.qpos)
    assert qpos.shape == (batch, mj_model.nq), qpos.shape
    assert np.isfinite(qpos).all() and np.isfinite(np.asarray(out.qvel)).all()
    assert not np.allclose(qpos, np.asarray(data.qpos)), "the scene did not move"
    print("FINISHED", jax.__version__, flush=True)
    """
)


def test_installed_jax_is_not_the_excluded_release():
    assert jax.__version__ != "0.10.2", "jax 0.10.2 hangs in jit(scan(vmap(mjx.step))) on CPU"


@pytest.mark.parametrize(
    "batch,calls",
    [(256, 4), pytest.param(1024, 20, marks=pytest.mark.slow)],
)
def test_jit_scan_vmap_mjx_step_finishes(batch, calls):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1"}
    # Without the flag in the environment, so it is envs_mjx's import that sets it.
    flags = env.pop("XLA_FLAGS", "").replace(xla_workarounds.FLAG, "").strip()
    if flags:
        env["XLA_FLAGS"] = flags
    env.pop(xla_workarounds.OPT_OUT, None)
    command = [sys.executable, "-c", SCRIPT, str(batch), str(calls)]
    try:
        done = subprocess.run(
            command, capture_output=True, text=True, timeout=TIME_LIMIT_S, env=env
        )
    except subprocess.TimeoutExpired as error:
        output = error.stdout.decode() if isinstance(error.stdout, bytes) else error.stdout or ""
        finished_calls = output.count("call ")
        raise AssertionError(
            f"jit(scan(vmap(mjx.step))) at batch {batch} hung after {finished_calls} of "
            f"{calls} calls ({TIME_LIMIT_S} s limit, jax {jax.__version__}); see this "
            "module's docstring: jax 0.10.x deadlocks here without envs_mjx.xla_workarounds"
        ) from error
    assert done.returncode == 0, done.stderr[-3000:]
    assert "FINISHED" in done.stdout, done.stdout[-3000:]
    assert done.stdout.count("call ") == calls


def test_workaround_flag_rules(monkeypatch):
    # As before any JAX computation (other tests in this process have started the backends).
    monkeypatch.setattr(xla_workarounds, "_backends_running", lambda: False)
    env = {}
    assert xla_workarounds.apply(env, jax_version="0.10.1")
    assert env["XLA_FLAGS"] == xla_workarounds.FLAG
    assert not xla_workarounds.apply(env, jax_version="0.10.1")  # once only
    assert env["XLA_FLAGS"].count(xla_workarounds.FLAG_NAME) == 1
    env = {"XLA_FLAGS": "--xla_cpu_use_xnnpack=false"}
    assert xla_workarounds.apply(env, jax_version="0.10.2")
    assert env["XLA_FLAGS"] == f"--xla_cpu_use_xnnpack=false {xla_workarounds.FLAG}"
    # The user's own value of the flag wins; other versions and the opt-out are left alone.
    env = {"XLA_FLAGS": f"--{xla_workarounds.FLAG_NAME}=true"}
    assert not xla_workarounds.apply(env, jax_version="0.10.1")
    assert env["XLA_FLAGS"] == f"--{xla_workarounds.FLAG_NAME}=true"
    for version in ("0.9.2", "0.11.2", "1.0.0"):
        env = {}
        assert not xla_workarounds.apply(env, jax_version=version) and env == {}
    env = {xla_workarounds.OPT_OUT: "1"}
    assert not xla_workarounds.apply(env, jax_version="0.10.1") and "XLA_FLAGS" not in env


def test_envs_mjx_import_sets_the_flag_in_this_process():
    if xla_workarounds.needed(jax.__version__):
        assert xla_workarounds.FLAG in os.environ.get("XLA_FLAGS", "")


def test_workaround_warns_once_jax_has_started(monkeypatch):
    monkeypatch.setattr(xla_workarounds, "_backends_running", lambda: True)
    env = {}
    with pytest.warns(UserWarning, match="import envs_mjx before"):
        assert not xla_workarounds.apply(env, jax_version="0.10.1")
    assert env == {}
