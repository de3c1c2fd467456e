"""Tests for envs_mjx.camera against MuJoCo's C ray caster and closed-form geometry."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import camera

# One of each primitive mjx.ray sees, at tilted poses, plus an invisible (alpha 0) sphere that
# both ray casters must skip. The box takes its colour from the material (which mjx.ray also
# needs to exist at all); the capsule sits on a free body so batches of Data can differ.
SCENE_XML = """
<mujoco>
  <asset>
    <material name="dummy" rgba="0.2 0.6 0.9 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0.6 0.5 0.05" rgba="0.8 0.8 0.7 1"/>
    <geom name="box" type="box" pos="0.1 -0.2 0.12" euler="20 15 40" size="0.08 0.12 0.05"
          material="dummy"/>
    <geom name="ball" type="sphere" pos="-0.2 0.15 0.15" size="0.1" rgba="0.9 0.3 0.2 1"
          group="2"/>
    <geom name="egg" type="ellipsoid" pos="-0.25 -0.22 0.1" euler="30 25 0"
          size="0.06 0.1 0.04" rgba="0.3 0.8 0.3 1"/>
    <geom name="ghost" type="sphere" pos="0.05 0.05 0.45" size="0.12" rgba="1 1 1 0"/>
    <body name="holder" pos="0.22 0.22 0.12">
      <freejoint/>
      <geom name="capsule" type="capsule" size="0.04 0.1" euler="70 0 25" rgba="0.7 0.7 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
"""

# Entity id per geom in SCENE_XML order (distinct, so a wrong gather shows).
GEOM_SEGMENT = np.array([0, 3, 4, 5, 6, 7], np.int32)

FRONT = camera.CameraSpec(
    "front", (0.6, -0.5, 0.5), (0.0, 0.0, 0.1), fovy=50.0, width=24, height=20
)
TOP = camera.CameraSpec(
    "top", (0.02, 0.01, 0.9), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fovy=50.0, width=20, height=20
)
# Looks across the table at grazing height: part floor, part objects, part sky.
SIDE = camera.CameraSpec(
    "side", (0.7, 0.25, 0.22), (0.0, 0.0, 0.15), fovy=60.0, width=24, height=14
)
SKY = camera.CameraSpec("sky", (0.0, 0.0, 1.0), (0.1, 0.0, 2.0), width=8, height=8)
SPECS = (FRONT, TOP, SIDE)

LIGHT = (-0.3, 0.2, -1.0)
AMBIENT = 0.3
BRIGHTNESS = 0.85


@pytest.fixture(scope="module")
def scene():
    mj_model = mujoco.MjModel.from_xml_string(SCENE_XML)
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, mj_data)
    # mj_forward already filled geom_xpos/xmat; skipping mjx.forward keeps the test fast.
    return mj_model, mj_data, mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data)


@pytest.fixture(scope="module")
def rendered(scene):
    """All SPECS rendered in one jitted call, plus MuJoCo C reference per ray."""
    mj_model, mj_data, m, d = scene
    origins, dirs = camera.stack_rays(SPECS)
    # ray_chunk=500 splits the rays into 3 chunks with 2 padding rays, so every parity test
    # below also checks the chunked path (test_render_camera_reshapes_render_rays compares it
    # with an unchunked render).
    render = jax.jit(
        lambda m, d: camera.render_rays(
            m,
            d,
            origins,
            dirs,
            light_dir=LIGHT,
            ambient=AMBIENT,
            brightness=BRIGHTNESS,
            ray_chunk=500,
        )
    )
    out = jax.tree.map(np.asarray, render(m, d))
    ref_depth, ref_id, ref_normal = [], [], []
    geomid, normal = np.zeros(1, np.int32), np.zeros(3)
    for o, v in zip(origins.astype(np.float64), dirs.astype(np.float64), strict=True):
        ref_depth.append(mujoco.mj_ray(mj_model, mj_data, o, v, None, 1, -1, geomid, normal))
        ref_id.append(geomid[0])
        ref_normal.append(normal.copy())
    ref = {
        "depth": np.array(ref_depth),
        "geom_id": np.array(ref_id),
        "normal": np.array(ref_normal),
    }
    return origins, dirs, out, ref


def _surface_residual(mj_model, mj_data, geom_id, xyz):
    """Closed-form implicit-surface residual (metres-ish) of world point xyz on geom geom_id."""
    p = mj_data.geom_xmat[geom_id].reshape(3, 3).T @ (xyz - mj_data.geom_xpos[geom_id])
    size = mj_model.geom_size[geom_id]
    kind = mj_model.geom_type[geom_id]
    if kind == mujoco.mjtGeom.mjGEOM_PLANE:
        return abs(p[2])
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return abs(np.linalg.norm(p) - size[0])
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        axis = np.array([0.0, 0.0, np.clip(p[2], -size[1], size[1])])
        return abs(np.linalg.norm(p - axis) - size[0])
    if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return abs(np.linalg.norm(p / size[:3]) - 1.0) * size[:3].min()
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        # On the surface: inside or on every slab and on at least one face.
        outside = np.maximum(np.abs(p) - size, 0.0).max()
        return max(outside, np.min(size - np.abs(p)))
    raise AssertionError(f"unexpected geom type {kind}")


def test_depth_and_ids_match_mujoco_c(rendered):
    _, _, out, ref = rendered
    # The scene must exercise hits on every visible geom and misses.
    assert set(np.unique(ref["geom_id"])) == {-1, 0, 1, 2, 3, 5}
    np.testing.assert_array_equal(out["geom_id"], ref["geom_id"])
    np.testing.assert_allclose(out["depth"], ref["depth"], atol=1e-4, rtol=0)
    np.testing.assert_array_equal(out["hit"], ref["geom_id"] >= 0)
    miss = ~out["hit"]
    assert np.all(out["depth"][miss] == -1.0)
    assert np.all(out["xyz"][miss] == 0.0) and np.all(out["rgb"][miss] == 0.0)


def test_normals_unit_facing_camera_and_match_mujoco_c(rendered):
    _, dirs, out, ref = rendered
    hit = out["hit"]
    normals = out["normal"][hit]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-5)
    assert np.all(np.sum(normals * dirs[hit], axis=-1) < 0.0)
    np.testing.assert_allclose(normals, ref["normal"][hit], atol=1e-3)


def test_sphere_shading_matches_lambert_formula(scene, rendered):
    mj_model, mj_data, _, _ = scene
    _, _, out, _ = rendered
    ball = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "ball")
    on_ball = out["geom_id"] == ball
    assert on_ball.sum() >= 10
    normal = out["xyz"][on_ball] - mj_data.geom_xpos[ball]
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    shade = AMBIENT + (1 - AMBIENT) * np.maximum(normal @ -light, 0.0)
    expected = mj_model.geom_rgba[ball, :3] * shade[:, None] * BRIGHTNESS
    np.testing.assert_allclose(out["rgb"][on_ball], expected, atol=1e-4)
    # Both lit and unlit (ambient-only) sides are seen, so the max(0, .) branch is covered.
    assert shade.max() > AMBIENT + 0.2 and np.isclose(shade.min(), AMBIENT)


def test_all_geom_colours_use_material_or_rgba(scene, rendered):
    mj_model, _, _, _ = scene
    _, _, out, ref = rendered
    hit = out["hit"]
    ids = ref["geom_id"][hit]
    matid = mj_model.geom_matid[ids]
    base = np.where(
        (matid >= 0)[:, None],
        mj_model.mat_rgba[np.maximum(matid, 0), :3],
        mj_model.geom_rgba[ids, :3],
    )
    light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    shade = AMBIENT + (1 - AMBIENT) * np.maximum(ref["normal"][hit] @ -light, 0.0)
    np.testing.assert_allclose(out["rgb"][hit], base * shade[:, None] * BRIGHTNESS, atol=2e-3)
    box = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "box")
    assert np.any(ids == box)  # the material path is exercised


def test_points_lie_on_geoms_and_reproject_to_their_pixel(scene, rendered):
    mj_model, mj_data, _, _ = scene
    origins, dirs, out, _ = rendered
    hit = out["hit"]
    np.testing.assert_allclose(
        out["xyz"][hit], origins[hit] + out["depth"][hit, None] * dirs[hit], atol=1e-5
    )
    for g, xyz in zip(out["geom_id"][hit], out["xyz"][hit], strict=True):
        assert _surface_residual(mj_model, mj_data, g, xyz.astype(np.float64)) < 1e-4

    start = 0
    for spec in SPECS:
        count = spec.height * spec.width
        xyz = out["xyz"][start : start + count]
        cam_hit = hit[start : start + count]
        start += count
        pixels, z = jax.jit(camera.project_points, static_argnums=0)(spec, xyz)
        rows, cols = np.divmod(np.arange(count), spec.width)
        np.testing.assert_allclose(np.asarray(pixels)[cam_hit, 0], rows[cam_hit], atol=1e-3)
        np.testing.assert_allclose(np.asarray(pixels)[cam_hit, 1], cols[cam_hit], atol=1e-3)
        assert np.all(np.asarray(z)[cam_hit] > 0)


def test_render_camera_matches_mujoco_camera_model():
    """camera_rays against an independent pinhole model built from MuJoCo's own camera.

    MuJoCo's targetbody camera mode computes the look-at orientation itself (world z up);
    its cam_xmat columns are the camera x (right), y (up), z (backwards) axes. Pixel (i, j)
    then sits at K R^T (x - pos) with f = (H / 2) / tan(fovy / 2) and centre (W / 2, H / 2).
    """
    spec = camera.CameraSpec("c", (0.9, -0.7, 0.8), (0.1, 0.2, 0.05), fovy=50.0, width=10, height=7)
    xml = f"""
    <mujoco><worldbody>
      <body name="target" pos="{" ".join(map(str, spec.lookat))}"/>
      <camera name="c" pos="{" ".join(map(str, spec.pos))}" fovy="{spec.fovy}"
              mode="targetbody" target="target"/>
    </worldbody></mujoco>"""
    mj_model = mujoco.MjModel.from_xml_string(xml)
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, mj_data)
    cam_to_world = mj_data.cam_xmat[0].reshape(3, 3)
    f = 0.5 * spec.height / np.tan(np.deg2rad(mj_model.cam_fovy[0]) / 2)
    # Camera coordinates have z < 0 in front and y up; image v grows downwards.
    intrinsics = np.array([[f, 0, -spec.width / 2], [0, -f, -spec.height / 2], [0, 0, -1.0]])

    origins, dirs = camera.camera_rays(spec)
    np.testing.assert_allclose(
        origins, np.broadcast_to(mj_data.cam_xpos[0], origins.shape), atol=1e-6
    )
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    homogeneous = (intrinsics @ cam_to_world.T @ dirs.T.astype(np.float64)).T
    uv = homogeneous[:, :2] / homogeneous[:, 2:]
    rows, cols = np.divmod(np.arange(spec.height * spec.width), spec.width)
    np.testing.assert_allclose(uv[:, 0], cols + 0.5, atol=1e-4)
    np.testing.assert_allclose(uv[:, 1], rows + 0.5, atol=1e-4)
    right, up, forward = camera.camera_frame(spec)
    np.testing.assert_allclose(np.stack([right, up, -forward], axis=1), cam_to_world, atol=1e-6)


def test_render_camera_reshapes_render_rays(scene, rendered):
    _, _, m, d = scene
    _, _, out, _ = rendered
    kw = dict(light_dir=LIGHT, ambient=AMBIENT, brightness=BRIGHTNESS)
    images = jax.jit(lambda m, d: camera.render_camera(m, d, TOP, **kw))(m, d)
    start = FRONT.height * FRONT.width  # TOP is the second of SPECS
    for name, image in images.items():
        assert image.shape[:2] == (TOP.height, TOP.width)
        flat = out[name][start : start + TOP.height * TOP.width]
        # Same rays in other chunks compile to other fusions: float32 rounding (depth ~2e-6 m,
        # normals of curved surfaces ~2e-5).
        np.testing.assert_allclose(np.asarray(image).reshape(flat.shape), flat, atol=1e-4)


CROP_LO = (-0.35, -0.35, -0.01)
CROP_HI = (0.35, 0.35, 0.3)
# A small camera that sees mostly cropped-in objects, and one that sees only sky: same ray
# count, so the tests below share compilations.
SMALL = camera.CameraSpec("small", (0.55, -0.1, 0.4), (0.12, 0.15, 0.1), fovy=45, width=8, height=8)


@functools.partial(jax.jit, static_argnames="num_points")
def _cloud(m, d, origins, dirs, key, num_points):
    return camera.point_cloud(
        m,
        d,
        origins,
        dirs,
        key,
        num_points=num_points,
        crop_lo=CROP_LO,
        crop_hi=CROP_HI,
        geom_segment=GEOM_SEGMENT,
        light_dir=LIGHT,
        ambient=AMBIENT,
        brightness=BRIGHTNESS,
    )


def _pixel_of(points, xyz):
    """Index of the rendered pixel each sampled point came from (exact match up to 1e-5)."""
    dist = np.linalg.norm(points[:, None, :] - xyz[None, :, :], axis=-1)
    pix = dist.argmin(axis=1)
    assert np.all(dist[np.arange(len(points)), pix] < 1e-5)
    return pix


def _valid_mask(out):
    xyz = out["xyz"]
    inside = np.all((xyz >= CROP_LO) & (xyz <= CROP_HI), axis=-1)
    return out["hit"] & inside


def test_point_cloud_samples_valid_pixels(scene, rendered):
    _, _, m, d = scene
    origins, dirs, out, _ = rendered
    valid = _valid_mask(out)
    num_valid = int(valid.sum())
    assert 64 < num_valid < out["hit"].sum()  # the crop removes real hits

    cloud = jax.tree.map(np.asarray, _cloud(m, d, origins, dirs, jax.random.key(0), 64))
    assert cloud["points"].shape == (64, 3) and cloud["colors"].shape == (64, 3)
    assert cloud["segment"].shape == (64,) and cloud["segment"].dtype == np.int32
    assert int(cloud["num_valid"]) == num_valid
    assert np.all(cloud["points"] >= CROP_LO) and np.all(cloud["points"] <= CROP_HI)

    pix = _pixel_of(cloud["points"], out["xyz"])
    assert np.all(valid[pix])
    assert len(np.unique(pix)) == 64  # without replacement
    np.testing.assert_array_equal(cloud["segment"], GEOM_SEGMENT[out["geom_id"][pix]])
    np.testing.assert_allclose(cloud["colors"], out["rgb"][pix], atol=1e-6)
    assert len(np.unique(cloud["segment"])) >= 4  # several entities, not just the floor


def test_point_cloud_reproducible_per_key(scene, rendered):
    _, _, m, d = scene
    origins, dirs, _, _ = rendered
    first = _cloud(m, d, origins, dirs, jax.random.key(7), 64)
    again = _cloud(m, d, origins, dirs, jax.random.key(7), 64)
    other = _cloud(m, d, origins, dirs, jax.random.key(8), 64)
    for name in ("points", "colors", "segment"):
        np.testing.assert_array_equal(first[name], again[name])
    assert not np.array_equal(first["points"], other["points"])


_MASK = np.zeros(40, bool)
_MASK[[1, 2, 3, 5, 8, 13, 21, 22, 30, 34, 38, 39]] = True  # 12 valid of 40


@pytest.mark.parametrize("num_points", [5, 12, 31, 60])
def test_sample_valid_indices_covers_valid_entries(num_points):
    """N <= num_valid: distinct valid entries; N > num_valid (cycling, N may exceed P)."""
    keys = jax.random.split(jax.random.key(2), 8)
    fn = jax.vmap(lambda k: camera.sample_valid_indices(jnp.asarray(_MASK), k, num_points))
    indices, num_valid = jax.tree.map(np.asarray, fn(keys))
    assert indices.shape == (8, num_points) and indices.dtype == np.int32
    assert np.all(num_valid == _MASK.sum())
    for row in indices:
        assert np.all(_MASK[row])
        counts = np.bincount(row, minlength=_MASK.size)[_MASK]
        if num_points <= _MASK.sum():
            assert counts.max() == 1
        else:
            assert counts.min() >= 1 and counts.max() - counts.min() <= 1
    assert len({tuple(row) for row in indices}) > 1  # the key matters


def test_sample_valid_indices_is_uniform():
    """Inclusion frequency of each valid entry over many keys is num_points / num_valid."""
    num_points, trials = 4, 4000
    keys = jax.random.split(jax.random.key(1), trials)
    fn = jax.jit(jax.vmap(lambda k: camera.sample_valid_indices(jnp.asarray(_MASK), k, num_points)))
    indices, _ = fn(keys)
    hits = np.zeros((trials, _MASK.size))
    np.put_along_axis(hits, np.asarray(indices), 1.0, axis=1)
    freq = hits.mean(axis=0)
    assert np.all(freq[~_MASK] == 0)
    p = num_points / _MASK.sum()
    sigma = np.sqrt(p * (1 - p) / trials)
    assert np.abs(freq[_MASK] - p).max() < 5 * sigma
    # First-position choice is uniform too (the order itself is random).
    first = np.bincount(np.asarray(indices)[:, 0], minlength=_MASK.size)[_MASK] / trials
    q = 1 / _MASK.sum()
    assert np.abs(first - q).max() < 5 * np.sqrt(q * (1 - q) / trials)


def test_sample_valid_indices_empty_mask_is_finite():
    indices, num_valid = camera.sample_valid_indices(jnp.zeros(6, bool), jax.random.key(0), 4)
    assert int(num_valid) == 0 and indices.shape == (4,)
    assert np.all((np.asarray(indices) >= 0) & (np.asarray(indices) < 6))


def test_point_cloud_all_miss_gives_zeros(scene):
    _, _, m, d = scene
    origins, dirs = camera.camera_rays(SKY)
    cloud = _cloud(m, d, origins, dirs, jax.random.key(3), 48)
    assert int(cloud["num_valid"]) == 0
    for name in ("points", "colors", "segment"):
        assert np.all(np.isfinite(cloud[name])) and np.all(cloud[name] == 0)


def test_point_cloud_vmaps_over_batched_data(scene):
    mj_model, mj_data, m, _ = scene
    origins, dirs = camera.camera_rays(SMALL)
    # Move the capsule's free body differently in each env (kinematics by MuJoCo C).
    envs = []
    for shift in ([0.0, 0.0, 0.0], [-0.06, 0.03, 0.02], [-0.12, -0.05, 0.0]):
        data = mujoco.MjData(mj_model)
        data.qpos[:] = mj_data.qpos
        data.qpos[:3] += shift
        mujoco.mj_forward(mj_model, data)
        envs.append(mjx.put_data(mj_model, data))
    batch = jax.tree.map(lambda *xs: np.stack(xs), *envs)
    keys = jax.random.split(jax.random.key(5), 3)
    batched = jax.jit(jax.vmap(_cloud, in_axes=(None, 0, None, None, 0, None)), static_argnums=5)
    # 48 > num_valid, so every valid pixel is in each cloud.
    clouds = jax.tree.map(np.asarray, batched(m, batch, origins, dirs, keys, 48))
    assert clouds["points"].shape == (3, 48, 3) and clouds["num_valid"].shape == (3,)
    for i in (0, 2):
        single = _cloud(m, envs[i], origins, dirs, keys[i], 48)
        for name in ("points", "colors", "segment", "num_valid"):
            np.testing.assert_allclose(clouds[name][i], single[name], atol=1e-5)
    capsule = clouds["segment"] == GEOM_SEGMENT[5]
    assert capsule[0].any() and capsule[1].any()
    # The moved capsule's points moved with it.
    assert not np.allclose(
        clouds["points"][0][capsule[0]].mean(0), clouds["points"][1][capsule[1]].mean(0)
    )


def test_geomgroup_hides_geoms_like_mujoco_c(scene):
    mj_model, mj_data, m, d = scene
    origins, dirs = camera.camera_rays(SMALL)
    groups = (1, 1, 0, 1, 1, 1)  # hide group 2: the ball
    out = jax.jit(lambda m, d: camera.render_rays(m, d, origins, dirs, geomgroup=groups))(m, d)
    geomid, mask = np.zeros(1, np.int32), np.array(groups, np.uint8)
    ref_depth, ref_id, all_id = [], [], []
    for o, v in zip(origins.astype(np.float64), dirs.astype(np.float64), strict=True):
        mujoco.mj_ray(mj_model, mj_data, o, v, None, 1, -1, geomid)
        all_id.append(geomid[0])
        ref_depth.append(mujoco.mj_ray(mj_model, mj_data, o, v, mask, 1, -1, geomid))
        ref_id.append(geomid[0])
    ball = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "ball")
    assert ball in all_id and ball not in ref_id  # the mask matters for these rays
    np.testing.assert_array_equal(out["geom_id"], ref_id)
    np.testing.assert_allclose(out["depth"], ref_depth, atol=1e-4)


def test_bad_inputs_raise_value_error(scene):
    _, _, m, d = scene
    origins, dirs = camera.camera_rays(SKY)
    with pytest.raises(ValueError, match="ray_chunk"):
        camera.render_rays(m, d, origins, dirs, ray_chunk=0)
    with pytest.raises(ValueError, match="origins and dirs"):
        camera.render_rays(m, d, origins, dirs[:5])
    with pytest.raises(ValueError, match="geom_segment"):
        camera.point_cloud(
            m,
            d,
            origins,
            dirs,
            jax.random.key(0),
            num_points=4,
            crop_lo=CROP_LO,
            crop_hi=CROP_HI,
            geom_segment=GEOM_SEGMENT[:3],
        )
    with pytest.raises(ValueError, match="crop_lo"):
        camera.point_cloud(
            m,
            d,
            origins,
            dirs,
            jax.random.key(0),
            num_points=4,
            crop_lo=(0, 0),
            crop_hi=CROP_HI,
            geom_segment=GEOM_SEGMENT,
        )
    with pytest.raises(ValueError, match="num_points"):
        camera.point_cloud(
            m,
            d,
            origins,
            dirs,
            jax.random.key(0),
            num_points=0,
            crop_lo=CROP_LO,
            crop_hi=CROP_HI,
            geom_segment=GEOM_SEGMENT,
        )
    with pytest.raises(ValueError, match="fovy"):
        camera.CameraSpec("bad", (0, 0, 1), (0, 0, 0), fovy=180.0)
    with pytest.raises(ValueError, match="parallel"):
        camera.CameraSpec("bad", (0, 0, 1), (0, 0, 0), up=(0, 0, 1))
    with pytest.raises(ValueError, match="lookat"):
        camera.CameraSpec("bad", (0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="width"):
        camera.CameraSpec("bad", (0, 0, 1), (0, 0, 0), up=(0, 1, 0), width=0)


def test_model_without_material_raises_clear_error():
    mj_model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="sphere" size="0.1"/></worldbody></mujoco>'
    )
    m, d = mjx.put_model(mj_model), mjx.make_data(mj_model)
    origins, dirs = camera.camera_rays(SKY)
    with pytest.raises(ValueError, match="material"):
        camera.render_rays(m, d, origins, dirs)
