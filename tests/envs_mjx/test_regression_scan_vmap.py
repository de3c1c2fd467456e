"""Regression test: ``jit(lax.scan(vmap(mjx.step)))`` at batch 64 finishes on CPU.

jax 0.10.2 hangs on CPU in exactly this pattern at batch >= 64 (0.10.1 runs it),
and every batched rollout of the benchmark has this shape, so pyproject excludes
0.10.2. The compiled program runs in a subprocess with a time limit: a hang
fails the test instead of freezing the test session.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax

TIME_LIMIT_S = 240
BATCH = 64
NUM_STEPS = 10

# A contact-rich little scene: free boxes and spheres dropped onto a plane and
# onto each other, so the step runs collision detection and the solver.
SCRIPT = textwrap.dedent(
    f"""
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

    mj_model = mujoco.MjModel.from_xml_string(XML)
    model = mjx.put_model(mj_model)
    rng = np.random.default_rng(0)
    qpos = np.tile(mj_model.qpos0, ({BATCH}, 1))
    qpos[:, 0:3] += rng.uniform(-0.02, 0.02, ({BATCH}, 3))  # distinct envs
    data = jax.vmap(lambda q: mjx.make_data(model).replace(qpos=q))(jnp.asarray(qpos))

    def run(data):
        step = jax.vmap(mjx.step, in_axes=(None, 0))
        return jax.lax.scan(lambda d, _: (step(model, d), None), data, length={NUM_STEPS})[0]

    out = jax.block_until_ready(jax.jit(run)(data))
    qpos = np.asarray(out.qpos)
    assert qpos.shape == ({BATCH}, mj_model.nq), qpos.shape
    assert np.isfinite(qpos).all() and np.isfinite(np.asarray(out.qvel)).all()
    assert not np.allclose(qpos, np.asarray(data.qpos)), "the scene did not move"
    print("FINISHED", jax.__version__)
    """
)


def test_installed_jax_is_not_the_hanging_release():
    assert jax.__version__ != "0.10.2", "jax 0.10.2 hangs in jit(scan(vmap(mjx.step))) on CPU"


def test_jit_scan_vmap_mjx_step_at_batch_64_finishes():
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    try:
        done = subprocess.run(
            [sys.executable, "-c", SCRIPT],
            capture_output=True,
            text=True,
            timeout=TIME_LIMIT_S,
            env=env,
        )
    except subprocess.TimeoutExpired as error:
        raise AssertionError(
            f"jit(scan(vmap(mjx.step))) at batch {BATCH} did not finish in {TIME_LIMIT_S} s "
            f"(jax {jax.__version__}); jax 0.10.2 hangs here"
        ) from error
    assert done.returncode == 0, done.stderr[-3000:]
    assert "FINISHED" in done.stdout, done.stdout[-3000:]
