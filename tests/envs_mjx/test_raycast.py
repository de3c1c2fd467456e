"""envs_mjx.raycast against one mjx.ray per ray and MuJoCo's C mj_ray, on awkward rays."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import camera, raycast

# Every handled type, tilted, overlapping pairs (ties within float error), a zero-size
# (infinite) plane, a transparent geom, a geom in group 3, and a cylinder both casters ignore.
XML = """
<mujoco>
  <asset><material name="see_through" rgba="1 1 1 0"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" pos="0 0 -0.02"/>
    <geom name="mat" type="plane" size="0.2 0.1 0.05" pos="0.1 0 0.001" euler="0 0 30"/>
    <geom name="box" type="box" pos="0.1 -0.2 0.12" euler="20 15 40" size="0.08 0.12 0.05"/>
    <geom name="flat" type="box" pos="-0.1 0.3 0.05" size="0.2 0.02 0.05"/>
    <geom name="ball" type="sphere" pos="-0.2 0.15 0.15" size="0.1"/>
    <geom name="egg" type="ellipsoid" pos="-0.25 -0.22 0.1" euler="30 25 0" size="0.06 0.1 0.04"/>
    <geom name="pill" type="capsule" pos="0.22 0.22 0.12" size="0.04 0.1" euler="70 0 25"/>
    <geom name="pill2" type="capsule" pos="0.22 0.22 0.22" size="0.04 0.1"/>
    <geom name="ghost" type="sphere" pos="0.05 0.05 0.45" size="0.12" rgba="1 1 1 0"/>
    <geom name="glass" type="box" pos="0 0 0.6" size="0.1 0.1 0.02" material="see_through"/>
    <geom name="grouped" type="sphere" pos="0.3 -0.3 0.1" size="0.07" group="3"/>
    <geom name="can" type="cylinder" pos="-0.3 0 0.1" size="0.05 0.05"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def scene():
    mj_model = mujoco.MjModel.from_xml_string(XML)
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, mj_data)
    return mj_model, mj_data, mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data)


def _rays(n: int = 600, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rays from outside and inside geoms, some axis-parallel, some not unit length."""
    rng = np.random.default_rng(seed)
    origins = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 0.8], (n, 3))
    targets = rng.uniform([-0.35, -0.35, -0.05], [0.35, 0.35, 0.3], (n, 3))
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Origins inside the box, the ball and the capsule (exit hits).
    origins[:30] = [0.1, -0.2, 0.12]
    origins[30:60] = [-0.2, 0.15, 0.15]
    origins[60:90] = [0.22, 0.22, 0.12]
    # Axis-parallel directions (exact zeros: the slab test's divisions by zero).
    axes = np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0], [0, 0, 1]], float)
    dirs[90:170] = axes[np.arange(80) % 4]
    # Non-unit directions: distances are in units of the direction's length.
    dirs[170:220] *= rng.uniform(0.3, 3.0, (50, 1))
    return origins.astype(np.float32), dirs.astype(np.float32)


def _mjx_reference(m, d, origins, dirs, geomgroup=()):
    fn = jax.jit(jax.vmap(lambda o, v: mjx.ray(m, d, o, v, geomgroup=geomgroup)))
    depth, geom_id = fn(jnp.asarray(origins), jnp.asarray(dirs))
    return np.asarray(depth), np.asarray(geom_id)


def _assert_same_hits(depth, geom_id, ref_depth, ref_id, atol=1e-5, max_grazing=2):
    """Same distances and geoms, up to float32 rounding. Two kinds of disagreement are real
    rounding, not bugs, and are bounded: ids differ where two geoms are hit at the same
    distance (overlaps, edges), and at most ``max_grazing`` rays that graze a surface
    (discriminant ~0) are a hit for one caster and a miss or a farther hit for the other."""
    far = np.abs(depth - ref_depth) > atol
    assert far.sum() <= max_grazing, (
        f"{far.sum()} rays disagree: rays {np.nonzero(far)[0][:10]}, depth {depth[far][:10]} "
        f"vs {ref_depth[far][:10]}"
    )
    differ = (geom_id != ref_id) & ~far
    assert differ.mean() < 0.01, f"{differ.sum()} of {differ.size} rays hit another geom"


def test_cast_rays_matches_mjx_ray(scene):
    _, _, m, d = scene
    origins, dirs = _rays()
    depth, geom_id = jax.jit(lambda d: raycast.cast_rays(m, d, origins, dirs))(d)
    ref_depth, ref_id = _mjx_reference(m, d, origins, dirs)
    assert (ref_id >= 0).mean() > 0.7 and (ref_id < 0).any()  # hits and misses both tested
    assert len(np.unique(ref_id[ref_id >= 0])) >= 7  # every visible geom seen
    _assert_same_hits(np.asarray(depth), np.asarray(geom_id), ref_depth, ref_id)


def test_cast_rays_matches_c_mj_ray(scene):
    mj_model, mj_data, m, d = scene
    origins, dirs = _rays(seed=1)
    depth, geom_id = jax.jit(lambda d: raycast.cast_rays(m, d, origins, dirs))(d)
    out = np.zeros(1, np.int32)
    ref_depth, ref_id = [], []
    for o, v in zip(origins.astype(np.float64), dirs.astype(np.float64), strict=True):
        ref_depth.append(mujoco.mj_ray(mj_model, mj_data, o, v, None, 1, -1, out))
        ref_id.append(out[0])
    # C ignores the same geoms (alpha 0, cylinders are hit by C, so drop rays that hit it).
    ref_depth, ref_id = np.array(ref_depth), np.array(ref_id)
    can = mj_model.geom("can").id
    keep = ref_id != can
    assert keep.mean() > 0.9
    _assert_same_hits(
        np.asarray(depth)[keep], np.asarray(geom_id)[keep], ref_depth[keep], ref_id[keep], 1e-4
    )


def test_cast_rays_geomgroup_and_transparency(scene):
    mj_model, _, m, d = scene
    grouped = mj_model.geom("grouped").id
    origins = np.array([[0.3, -0.3, 0.5], [0.05, 0.05, 0.9], [0.0, 0.0, 0.9]], np.float32)
    dirs = np.array([[0, 0, -1]] * 3, np.float32)
    groups = (1, 1, 1, 0, 1, 1)
    depth, geom_id = raycast.cast_rays(m, d, origins, dirs)
    assert int(geom_id[0]) == grouped
    np.testing.assert_allclose(float(depth[0]), 0.5 - 0.1 - 0.07, atol=1e-5)
    # The ghost (rgba alpha 0) and the glass (material alpha 0) are looked through.
    assert int(geom_id[1]) not in (mj_model.geom("ghost").id, mj_model.geom("glass").id)
    assert int(geom_id[2]) != mj_model.geom("glass").id
    depth_g, geom_id_g = raycast.cast_rays(m, d, origins, dirs, geomgroup=groups)
    ref_depth, ref_id = _mjx_reference(m, d, origins, dirs, geomgroup=groups)
    assert int(geom_id_g[0]) != grouped
    np.testing.assert_array_equal(np.asarray(geom_id_g), ref_id)
    np.testing.assert_allclose(np.asarray(depth_g), ref_depth, atol=1e-5)


def test_cast_rays_vmaps_over_data(scene):
    mj_model, mj_data, m, _ = scene
    origins, dirs = _rays(seed=2)
    datas = []
    for shift in (0.0, 0.05):
        data = mujoco.MjData(mj_model)
        mujoco.mj_forward(mj_model, data)
        data.geom_xpos[mj_model.geom("ball").id, 2] += shift
        datas.append(mjx.put_data(mj_model, data))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *datas)
    depth, geom_id = jax.jit(jax.vmap(lambda d: raycast.cast_rays(m, d, origins, dirs)))(batch)
    for i, data in enumerate(datas):
        ref_depth, ref_id = _mjx_reference(m, data, origins, dirs)
        _assert_same_hits(np.asarray(depth[i]), np.asarray(geom_id[i]), ref_depth, ref_id)
    assert not np.allclose(depth[0], depth[1])  # the moved ball changes some hits


def test_meshes_fall_back_to_mjx_ray():
    xml = """
    <mujoco>
      <asset>
        <material name="m"/>
        <mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/>
      </asset>
      <worldbody><geom type="mesh" mesh="tet"/><geom type="sphere" size="0.05" pos="0.3 0 0"/>
      </worldbody>
    </mujoco>
    """
    mj_model = mujoco.MjModel.from_xml_string(xml)
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, mj_data)
    m, d = mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data)
    assert not raycast.supports(m)
    origins = np.array([[0.02, 0.02, 0.5], [0.3, 0.0, 0.5]], np.float32)
    dirs = np.array([[0, 0, -1], [0, 0, -1]], np.float32)
    with pytest.raises(ValueError, match="handles"):
        raycast.cast_rays(m, d, origins, dirs)
    out = camera.render_rays(m, d, origins, dirs)  # the mjx.ray path
    np.testing.assert_array_equal(np.asarray(out["geom_id"]), [0, 1])
    np.testing.assert_allclose(np.asarray(out["depth"]), [0.5 - 0.06, 0.45], atol=1e-5)


def test_render_rays_casters_agree(scene):
    _, _, m, d = scene
    origins, dirs = _rays(seed=3)
    render = jax.jit(
        lambda d, caster: camera.render_rays(m, d, origins, dirs, caster=caster),
        static_argnames="caster",
    )
    fast, ref = render(d, caster="raycast"), render(d, caster="mjx")
    _assert_same_hits(
        np.asarray(fast["depth"]), np.asarray(fast["geom_id"]), ref["depth"], ref["geom_id"]
    )
    same = np.asarray(fast["geom_id"] == ref["geom_id"])
    np.testing.assert_allclose(
        np.asarray(fast["rgb"])[same], np.asarray(ref["rgb"])[same], atol=1e-4
    )
    with pytest.raises(ValueError, match="caster"):
        camera.render_rays(m, d, origins, dirs, caster="optix")
