"""Tests of envs_mjx.video: projection and drawing, rendering from geom poses, video files.

One real env (lift_ball, built but never stepped: its geom poses come from C MuJoCo's
mj_forward) and tiny images keep the file fast.
"""

from __future__ import annotations

import importlib.util

import imageio.v3 as iio
import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import camera, registry, video

# A camera at the origin looking along +x with square pixels: right = -y, up = +z and
# f = (11 / 2) / tan(45 deg) = 5.5 px, so pos + 5.5 forward + 3 right + 2 up projects to
# row 5 - 5.5 * 2 / 5.5 = 3, col 7 + 5.5 * 3 / 5.5 = 10.
PINHOLE = camera.CameraSpec("pinhole", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), fovy=90.0,
                            width=15, height=11)  # fmt: skip
POINT = (5.5, -3.0, 2.0)
PIXEL = (3, 10)
AMBIENT, LIGHT = 0.35, np.array([-0.3, 0.2, -1.0])  # camera.render_rays defaults


def blank(spec=PINHOLE) -> np.ndarray:
    return np.zeros((spec.height, spec.width, 3), np.uint8)


def painted(image) -> set:
    return {tuple(int(i) for i in ij) for ij in np.argwhere(image.any(axis=-1))}


def to_uint8(rgb) -> np.ndarray:
    return np.round(np.clip(np.asarray(rgb, np.float64), 0, 1) * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def env():
    return registry.load("lift_ball", num_points=64, camera_width=8, camera_height=8)


@pytest.fixture(scope="module")
def scene(env):
    """(mjx data with the geom poses of qpos0, C MjData) of the lift_ball scene."""
    mj_data = mujoco.MjData(env.mj_model)
    mujoco.mj_forward(env.mj_model, mj_data)
    return mjx.put_data(env.mj_model, mj_data), mj_data


def test_projected_point_lands_on_the_pixel_of_the_projection_formula():
    np.testing.assert_allclose(video.to_pixels(PINHOLE, np.array([POINT])), [PIXEL], atol=1e-4)
    behind = video.to_pixels(PINHOLE, np.array([[-1.0, 0.0, 0.0]]))
    assert np.all(np.isnan(behind))
    # Radius 0.5 paints exactly the pixel whose centre is the projection; behind: nothing.
    image = video.draw_points(blank(), PINHOLE, [POINT, (-1.0, 0.0, 0.0)], (1.0, 0.0, 0.0), 0.5)
    assert painted(image) == {PIXEL}
    np.testing.assert_array_equal(image[PIXEL], [255, 0, 0])


def test_discs_segments_and_pointflow_colours():
    image = video.draw_discs(blank(), [[5.0, 5.0], [5.0, 6.0]], 1.0, [(1, 0, 0), (0, 0, 1)])
    assert painted(image) == {(5, 5), (4, 5), (6, 5), (5, 4), (5, 6), (4, 6), (6, 6), (5, 7)}
    np.testing.assert_array_equal(image[5, 6], [0, 0, 255])  # the later disc is on top
    np.testing.assert_array_equal(image[5, 4], [255, 0, 0])
    line = video.draw_segments(blank(), [[2.0, 1.0]], [[2.0, 9.0]], 1.0, (0, 1, 0))
    assert painted(line) == {(2, c) for c in range(1, 10)}
    # A segment reaching far off-screen is clipped to the image, not thinned out.
    far = video.draw_segments(blank(), [[2.0, 1.0], [np.nan, 0.0]], [[2.0, 1e9], [3.0, 3.0]],
                              1.0, (0, 1, 0))  # fmt: skip
    assert painted(far) == {(2, c) for c in range(1, PINHOLE.width)}
    # A pointflow of 2 keyframes: first keyframe yellow, last magenta (POINTFLOW_COLORS).
    flow = np.array([[POINT], [(5.5, 0.0, 0.0)]])
    image = video.draw_pointflow(blank(), PINHOLE, flow, radius=0.5)
    np.testing.assert_array_equal(image[PIXEL], to_uint8(video.POINTFLOW_COLORS[0]))
    np.testing.assert_array_equal(image[5, 7], to_uint8(video.POINTFLOW_COLORS[1]))


def test_gripper_glyph_follows_the_pose():
    length, opening = 0.1, 0.6
    half = 0.5 * length * (0.25 + 0.75 * opening)
    identity = np.array([[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, opening]])
    stem, bar = video.gripper_glyph(identity, length)[0]
    np.testing.assert_allclose(stem, [[0.1, 0.2, 0.3], [0.1, 0.2, 0.2]], atol=1e-12)
    np.testing.assert_allclose(bar, [[0.1, 0.2 - half, 0.3], [0.1, 0.2 + half, 0.3]], atol=1e-12)
    # 90 deg about x: the hand's z (approach) points along world -y, its y along +z.
    s = np.sqrt(0.5)
    turned = np.array([[0.0, 0.0, 0.0, s, 0.0, 0.0, s]])  # no openness: fully open
    stem, bar = video.gripper_glyph(turned, length)[0]
    np.testing.assert_allclose(stem[1], [0.0, length, 0.0], atol=1e-12)
    np.testing.assert_allclose(bar, [[0, 0, -0.5 * length], [0, 0, 0.5 * length]], atol=1e-12)
    # Drawn: the grasp point's disc in the arm-0 colour of keyframe 0.
    image = video.draw_keyposes(blank(), PINHOLE, np.array([[[*POINT, 0, 0, 0, 1, 1.0]]]))
    np.testing.assert_array_equal(image[PIXEL], to_uint8(video.ARM_COLORS[0][0]))


def test_overlay_shows_the_latest_prediction_from_its_step_on():
    frames = np.zeros((5, PINHOLE.height, PINHOLE.width, 3), np.uint8)
    flow = np.array([[[POINT]], [[(5.5, 0.0, 0.0)]]])  # (P=2, K=1, Nq=1, 3)
    out = video.overlay_episode(frames, PINHOLE, [1, 3], pointflow=flow)
    assert painted(out[0]) == set()
    first, second = (painted(video.draw_pointflow(blank(), PINHOLE, f)) for f in flow)
    assert first != second
    assert painted(out[1]) == painted(out[2]) == first
    assert painted(out[3]) == painted(out[4]) == second
    assert not frames.any()  # inputs untouched


def test_renderer_matches_render_camera_and_shades_the_table(env, scene):
    data, mj_data = scene
    spec = video.video_camera(env.cameras, "front", width=24, height=18)
    assert (spec.width, spec.height, spec.pos) == (24, 18, env.cameras[0].pos)
    frames = video.make_renderer(env.mjx_model, spec)(data.geom_xpos[None], data.geom_xmat[None])
    assert frames.shape == (1, 18, 24, 3) and frames.dtype == np.uint8
    ref = jax.jit(lambda d: camera.render_camera(env.mjx_model, d, spec))(data)
    hit = np.asarray(ref["hit"])
    assert hit.any() and not hit.all()
    expected = np.where(hit[..., None], to_uint8(ref["rgb"]), to_uint8(video.BACKGROUND))
    np.testing.assert_allclose(frames[0].astype(int), expected.astype(int), atol=1)  # rounding

    # A table-top point near the camera-side edge, away from the objects: the table's colour
    # lit head-on from above (Lambert: ambient + (1 - ambient) * n.-light, n = +z).
    table = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    top = mj_data.geom_xpos[table] + np.array([0.7, 0.55, 1.0]) * env.mj_model.geom_size[table]
    row, col = np.rint(video.to_pixels(spec, top[None])[0]).astype(int)
    assert int(ref["geom_id"][row, col]) == table
    shade = AMBIENT + (1 - AMBIENT) * (-LIGHT / np.linalg.norm(LIGHT))[2]
    table_rgb = env.mj_model.geom_rgba[table, :3] * shade
    np.testing.assert_allclose(frames[0, row, col], to_uint8(table_rgb), atol=1)


def test_gif_round_trip(tmp_path):
    colours = np.array([(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255)], np.uint8)
    frames = np.broadcast_to(colours[:, None, None], (4, 6, 10, 3)).copy()
    frames[:, 2, 3] = 0
    path = video.write_video(str(tmp_path / "sub" / "clip.gif"), frames, fps=5)
    back = iio.imread(path, index=None, plugin="pillow")
    assert back.shape == (4, 6, 10, 3)
    np.testing.assert_array_equal(back, frames)
    assert iio.immeta(path, plugin="pillow")["duration"] == 200  # ms per frame at 5 fps


@pytest.mark.skipif(importlib.util.find_spec("imageio_ffmpeg") is None,
                    reason="imageio-ffmpeg not installed")  # fmt: skip
def test_mp4_round_trip_pads_odd_sizes(tmp_path):
    frames = np.full((3, 7, 9, 3), 128, np.uint8)
    frames[1] = 30
    path = video.write_video(str(tmp_path / "clip.mp4"), frames, fps=10)
    back = iio.imread(path, index=None)
    assert back.shape == (3, 8, 10, 3)
    np.testing.assert_allclose(back[:, :7, :9].mean(axis=(1, 2, 3)), [128, 30, 128], atol=6)


def test_png_round_trip(tmp_path):
    image = video.draw_points(blank(), PINHOLE, [POINT], (0.2, 0.4, 0.6), 1.5)
    path = video.write_image(str(tmp_path / "still.png"), image)
    np.testing.assert_array_equal(iio.imread(path), image)


def test_bad_input_raises_clear_errors(env, tmp_path, monkeypatch):
    frames = np.zeros((2, PINHOLE.height, PINHOLE.width, 3), np.uint8)
    with pytest.raises(ValueError, match=r"pointflow must have one prediction per call: P=2"):
        video.overlay_episode(frames, PINHOLE, [0, 1], pointflow=np.zeros((3, 1, 1, 3)))
    with pytest.raises(ValueError, match=r"keyposes must be \(P, A, K, 7 or 8\)"):
        video.overlay_episode(frames, PINHOLE, [0, 1], keyposes=np.zeros((2, 2, 8)))
    with pytest.raises(ValueError, match=r"frames must be \(T, 11, 15, 3\)"):
        video.overlay_episode(frames[:, :5], PINHOLE, [0, 1])
    with pytest.raises(ValueError, match=r"non-decreasing"):
        video.overlay_episode(frames, PINHOLE, [1, 0])
    with pytest.raises(ValueError, match=r"pointflow must be \(K, Nq, 3\)"):
        video.draw_pointflow(blank(), PINHOLE, np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"keyposes must be \(A, K, 7 or 8\)"):
        video.draw_keyposes(blank(), PINHOLE, np.zeros((2, 3, 5)))
    with pytest.raises(ValueError, match=r"colors must be \(3,\) or \(2, 3\)"):
        video.draw_discs(blank(), np.zeros((2, 2)), 1.0, np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"image must be \(H, W, 3\) uint8"):
        video.draw_discs(blank().astype(np.float32), np.zeros((1, 2)), 1.0, (1, 1, 1))
    with pytest.raises(ValueError, match=r"must be \.gif or \.mp4, got \.avi"):
        video.write_video(str(tmp_path / "clip.avi"), frames)
    with pytest.raises(ValueError, match=r"must be \.gif or \.mp4, got none"):
        video.write_video(str(tmp_path / "clip"), frames)
    with pytest.raises(ValueError, match=r"frames must be \(T >= 1, H, W, 3\) uint8"):
        video.write_video(str(tmp_path / "clip.gif"), frames.astype(np.float32))
    with pytest.raises(ValueError, match=r"the extension must be \.png"):
        video.write_image(str(tmp_path / "still.jpg"), blank())
    monkeypatch.setattr(video, "_has_ffmpeg", lambda: False)
    with pytest.raises(ValueError, match=r"\.mp4 needs the imageio-ffmpeg package"):
        video.write_video(str(tmp_path / "clip.mp4"), frames)
    assert not any(tmp_path.iterdir())  # nothing written by a refused call
    with pytest.raises(ValueError, match=r"no camera 'nope'; this env's cameras: front, "):
        video.video_camera(env.cameras, "nope")
    render = video.make_renderer(env.mjx_model, PINHOLE)  # shapes are checked before tracing
    ngeom = env.mj_model.ngeom
    with pytest.raises(ValueError, match=rf"geom_xpos \(T, {ngeom}, 3\)"):
        render(np.zeros((2, ngeom - 1, 3)), np.zeros((2, ngeom - 1, 3, 3)))
