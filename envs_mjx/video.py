"""Videos and stills of episodes: ray-cast RGB frames, projected 3D overlays, GIF / MP4 / PNG.

An episode is recorded as the geom poses of its states (:func:`recording_step`, a
``step_log`` for ``envs_mjx.rollout.rollout_episodes``: the ray caster reads nothing else
of an ``mjx.Data``) and rendered after the rollout by :func:`make_renderer`, so the
evaluation's compiled rollout does no extra ray casting. Frames come from one of the env's
cameras (`video_camera`), re-sized, through ``envs_mjx.camera.render_rays``; rays that hit
nothing show a background colour.

Overlays are world-frame 3D points projected with ``camera.project_points`` and drawn on
the frames in numpy (discs and line segments; no occlusion test, overlays sit on top):

  * points, e.g. a predicted pointflow ``(K, Nq, 3)``: one disc per point, one colour per
    keyframe k (`draw_pointflow`);
  * poses ``[x, y, z, qx, qy, qz, qw(, open)]``, e.g. predicted keyposes ``(2, K, 8)``: a
    gripper glyph per pose: a disc at the grasp point, a stem along the hand's -z (towards
    the wrist; the hand's z axis is its approach direction) and a cross-bar along its y axis
    (the fingers' travel), as wide as the opening (`draw_keyposes`).

Files: `write_video` writes ``.gif`` (Pillow, through imageio) or ``.mp4`` (needs the
``imageio-ffmpeg`` package); `write_image` writes a PNG. In a GIF, identical consecutive
frames merge into one longer frame (Pillow does this), so a GIF of a still scene reads back
with fewer frames but the same duration.

Pixel convention (``camera.project_points``): continuous ``[row, col]`` with pixel
``(i, j)``'s centre at exactly ``(i, j)``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import camera, quaternions

DEFAULT_WIDTH = 160
DEFAULT_HEIGHT = 120
BACKGROUND = (0.86, 0.89, 0.93)  # where a ray hits nothing
VIDEO_FORMATS = ("gif", "mp4")

# Overlay colours: pointflow keyframes run from yellow (first) to magenta (last); the
# keyposes of arm 0 (left) are blues, of arm 1 (right) oranges, lighter for later keyframes.
POINTFLOW_COLORS = ((1.0, 0.85, 0.1), (0.85, 0.1, 0.75))
ARM_COLORS = (((0.0, 0.35, 1.0), (0.55, 0.85, 1.0)), ((0.9, 0.25, 0.0), (1.0, 0.75, 0.35)))

# Points closer to the camera plane than this (m) are not drawn.
_NEAR = 1e-3


# ------------------------------------------------------------------------- cameras
def video_camera(
    cameras: Sequence[camera.CameraSpec],
    name: str = "front",
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
) -> camera.CameraSpec:
    """The camera called ``name`` among ``cameras`` (an env's ``cameras``), re-sized.

    Pose and vertical field of view are kept; the horizontal field of view follows the
    new aspect ratio.
    """
    by_name = {spec.name: spec for spec in cameras or ()}
    if name not in by_name:
        known = ", ".join(by_name) or "none"
        raise ValueError(f"no camera {name!r}; this env's cameras: {known}")
    return dataclasses.replace(by_name[name], width=width, height=height)


# ---------------------------------------------------------------------- recording
def geom_poses(data: mjx.Data) -> dict[str, jax.Array]:
    """What the ray caster needs of a state: ``geom_xpos (G, 3)`` and ``geom_xmat (G, 3, 3)``."""
    return {"geom_xpos": data.geom_xpos, "geom_xmat": data.geom_xmat}


def recording_step(state, action: jax.Array, next_state) -> dict[str, jax.Array]:
    """A ``step_log`` for ``rollout_episodes``: the geom poses of the state ``action`` was
    taken in, so step t of the log renders frame t of the episode (t = 0 is the reset)."""
    del action, next_state
    return geom_poses(state.data)


# ---------------------------------------------------------------------- rendering
def _check_poses(geom_xpos, geom_xmat, ngeom: int) -> None:
    xpos_ok = geom_xpos.ndim == 3 and geom_xpos.shape[1:] == (ngeom, 3)
    if not xpos_ok or geom_xmat.shape != geom_xpos.shape[:2] + (3, 3):
        raise ValueError(
            f"geom poses must be geom_xpos (T, {ngeom}, 3) and geom_xmat (T, {ngeom}, 3, 3); "
            f"got {geom_xpos.shape} and {geom_xmat.shape}"
        )


def make_renderer(
    m: mjx.Model,
    spec: camera.CameraSpec,
    *,
    background: Sequence[float] = BACKGROUND,
    **render_kw,
) -> Callable[[jax.Array, jax.Array], np.ndarray]:
    """A jitted renderer of frames from geom poses, for one model and camera.

    Args:
      m: the env's MJX model (colours, geom types and sizes come from it).
      spec: the camera (see `video_camera`).
      background: RGB in [0, 1] of pixels whose ray hits nothing.
      **render_kw: passed to ``camera.render_rays`` (light, ambient, geomgroup, ...).

    Returns:
      ``render(geom_xpos (T, G, 3), geom_xmat (T, G, 3, 3)) -> (T, H, W, 3) uint8`` frames
      (host numpy), one per pose set; frames are rendered one after the other (``lax.map``),
      so memory does not grow with T. One compilation per T.
    """
    origins, dirs = camera.camera_rays(spec)
    bg = jnp.asarray(background, jnp.float32)
    if bg.shape != (3,):
        raise ValueError(f"background must be 3 numbers in [0, 1], got {background!r}")

    def frame(poses):
        data = mjx.make_data(m).replace(geom_xpos=poses[0], geom_xmat=poses[1])
        out = camera.render_rays(m, data, origins, dirs, **render_kw)
        rgb = jnp.where(out["hit"][:, None], out["rgb"], bg)
        rgb = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)
        return rgb.reshape(spec.height, spec.width, 3)

    frames = jax.jit(lambda xpos, xmat: jax.lax.map(frame, (xpos, xmat)))
    ngeom = int(m.ngeom)

    def render(geom_xpos, geom_xmat) -> np.ndarray:
        geom_xpos = jnp.asarray(geom_xpos, jnp.float32)
        geom_xmat = jnp.asarray(geom_xmat, jnp.float32)
        _check_poses(geom_xpos, geom_xmat, ngeom)
        return np.asarray(frames(geom_xpos, geom_xmat))

    return render


# ------------------------------------------------------------------------ drawing
def ramp(start: Sequence[float], end: Sequence[float], n: int) -> np.ndarray:
    """(n, 3) colours from ``start`` to ``end`` (linear in RGB); n = 1 gives ``start``."""
    t = np.linspace(0.0, 1.0, n)[:, None] if n > 1 else np.zeros((n, 1))
    return (1.0 - t) * np.asarray(start, np.float64) + t * np.asarray(end, np.float64)


# One compilation per (camera, shape) instead of one per jnp op in eager mode.
_project = jax.jit(camera.project_points, static_argnums=0)


def to_pixels(spec: camera.CameraSpec, points) -> np.ndarray:
    """World points (..., 3) -> pixel coordinates (..., 2) [row, col], NaN behind the camera."""
    points = np.asarray(points, np.float32)
    pixels, z = _project(spec, points)
    pixels = np.asarray(pixels, np.float64)
    return np.where((np.asarray(z) > _NEAR)[..., None], pixels, np.nan)


def _check_image(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    return image


def _colors_for(colors, n: int) -> np.ndarray:
    """(3,) or (n, 3) colours in [0, 1] -> (n, 3) uint8."""
    colors = np.asarray(colors, np.float64)
    if colors.shape == (3,):
        colors = np.broadcast_to(colors, (n, 3))
    if colors.shape != (n, 3):
        raise ValueError(f"colors must be (3,) or ({n}, 3), got {colors.shape}")
    return np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)


def draw_discs(image, centers, radius: float, colors) -> np.ndarray:
    """Paints filled discs; returns a new image.

    Args:
      image: (H, W, 3) uint8.
      centers: (N, 2) [row, col] pixel coordinates; rows with a NaN are skipped.
      radius: in pixels; a pixel is painted when its centre is within ``radius`` of a disc
        centre (radius 0.5 paints the one pixel containing the centre).
      colors: (3,) or (N, 3) RGB in [0, 1].

    Returns:
      (H, W, 3) uint8 copy; where discs overlap, the later one is on top.
    """
    out = _check_image(image).copy()
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    colors = _colors_for(colors, centers.shape[0])
    keep = np.all(np.isfinite(centers), axis=-1)
    height, width = out.shape[:2]
    # Far off-screen centres cannot paint anything: drop them before building pixel boxes.
    keep &= (centers[:, 0] > -radius - 1) & (centers[:, 0] < height + radius)
    keep &= (centers[:, 1] > -radius - 1) & (centers[:, 1] < width + radius)
    centers, colors = centers[keep], colors[keep]
    if centers.shape[0] == 0:
        return out
    reach = int(np.ceil(radius)) + 1
    offsets = np.arange(-reach, reach + 1)
    dr, dc = np.meshgrid(offsets, offsets, indexing="ij")
    rows = np.rint(centers[:, :1]).astype(np.int64) + dr.reshape(1, -1)  # (N, M)
    cols = np.rint(centers[:, 1:]).astype(np.int64) + dc.reshape(1, -1)
    inside = (rows - centers[:, :1]) ** 2 + (cols - centers[:, 1:]) ** 2 <= radius**2
    inside &= (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    which = np.broadcast_to(np.arange(centers.shape[0])[:, None], rows.shape)[inside]
    flat = (rows * width + cols)[inside]
    # The last disc covering a pixel wins: first occurrence in the reversed order.
    flat_last, index = np.unique(flat[::-1], return_index=True)
    out.reshape(-1, 3)[flat_last] = colors[which[::-1][index]]
    return out


def _clip_segments(starts, ends, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Clips segments (N, 2) to the box ``lo <= p <= hi`` (Liang-Barsky); a segment that
    misses the box, or has a non-finite end, comes back as NaN."""
    d = ends - starts
    t0, t1 = np.zeros(len(starts)), np.ones(len(starts))
    reject = ~np.all(np.isfinite(starts) & np.isfinite(ends), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(2):
            for p, q in ((-d[:, axis], starts[:, axis] - lo[axis]),
                         (d[:, axis], hi[axis] - starts[:, axis])):  # fmt: skip
                t = q / p
                reject |= (p == 0) & (q < 0)
                t0 = np.where(p < 0, np.maximum(t0, t), t0)
                t1 = np.where(p > 0, np.minimum(t1, t), t1)
    reject |= t0 > t1
    clipped = starts[:, None] + np.stack([t0, t1], axis=1)[:, :, None] * d[:, None]
    clipped[reject] = np.nan
    return clipped[:, 0], clipped[:, 1]


def draw_segments(image, starts, ends, width: float, colors) -> np.ndarray:
    """Paints line segments ``width`` pixels wide; returns a new image.

    Args:
      image: (H, W, 3) uint8.
      starts, ends: (N, 2) [row, col] end points; segments with a NaN end are skipped.
      width: line width in pixels.
      colors: (3,) or (N, 3) RGB in [0, 1].
    """
    image = _check_image(image)
    starts = np.asarray(starts, np.float64).reshape(-1, 2)
    ends = np.asarray(ends, np.float64).reshape(-1, 2)
    if starts.shape != ends.shape:
        raise ValueError(f"starts and ends must match, got {starts.shape} and {ends.shape}")
    colors = _colors_for(colors, starts.shape[0])
    # Only the part of a segment near the image can paint; clipping bounds the work.
    margin = 0.5 * width + 1.0
    starts, ends = _clip_segments(
        starts, ends, (-margin, -margin), (image.shape[0] + margin, image.shape[1] + margin)
    )
    lengths = np.linalg.norm(ends - starts, axis=-1)
    if not np.any(np.isfinite(lengths)):
        return image.copy()
    # Discs every half pixel along each segment.
    num = int(np.ceil(2.0 * np.nanmax(lengths))) + 2
    t = np.linspace(0.0, 1.0, num)[None, :, None]
    samples = starts[:, None] + t * (ends - starts)[:, None]  # (N, num, 2)
    return draw_discs(
        image, samples.reshape(-1, 2), 0.5 * width, np.repeat(colors, num, axis=0) / 255.0
    )


def draw_points(image, spec: camera.CameraSpec, points, colors, radius: float = 1.5):
    """Projects world points (N, 3) and paints a disc at each; returns a new image."""
    return draw_discs(image, to_pixels(spec, np.asarray(points).reshape(-1, 3)), radius, colors)


def gripper_glyph(poses, length: float = 0.06) -> np.ndarray:
    """World-frame line segments drawing each pose as a gripper.

    Args:
      poses: (N, 7) or (N, 8) [x, y, z, qx, qy, qz, qw(, open)], the grasp point and hand
        orientation (hand z = approach direction, y = finger travel), openness in [0, 1]
        (1 when absent).
      length: stem length in metres; the cross-bar spans up to ``length`` at full opening.

    Returns:
      (N, 2, 2, 3): per pose the stem (grasp point -> grasp point - length * z) and the
      cross-bar (centred on the grasp point along y), each as [start, end] xyz.
    """
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2 or poses.shape[-1] not in (7, 8):
        raise ValueError(f"poses must be (N, 7) or (N, 8) [xyz, qxyzw(, open)], got {poses.shape}")
    pos, axes = poses[:, :3], quaternions.quat_to_mat_xyzw_np(poses[:, 3:7])
    opening = np.clip(poses[:, 7], 0.0, 1.0) if poses.shape[-1] == 8 else np.ones(len(poses))
    half_bar = 0.5 * length * (0.25 + 0.75 * opening)[:, None] * axes[:, :, 1]
    stem = np.stack([pos, pos - length * axes[:, :, 2]], axis=1)
    bar = np.stack([pos - half_bar, pos + half_bar], axis=1)
    return np.stack([stem, bar], axis=1)


def _check_keyposes(keyposes, leading: int) -> np.ndarray:
    keyposes = np.asarray(keyposes, np.float64)
    if keyposes.ndim != leading + 3 or keyposes.shape[-1] not in (7, 8):
        axes = "P, " * leading
        raise ValueError(f"keyposes must be ({axes}A, K, 7 or 8), got {keyposes.shape}")
    return keyposes


def _check_pointflow(pointflow, leading: int) -> np.ndarray:
    pointflow = np.asarray(pointflow, np.float64)
    if pointflow.ndim != leading + 3 or pointflow.shape[-1] != 3:
        axes = "P, " * leading
        raise ValueError(f"pointflow must be ({axes}K, Nq, 3), got {pointflow.shape}")
    return pointflow


def _keypose_pixels(spec: camera.CameraSpec, keyposes: np.ndarray, length: float):
    """(..., A, K, D) poses -> glyph segment end points (..., A, K, 2, 2, 2) and grasp
    points (..., A, K, 2) in pixels, projected in one call."""
    flat = keyposes.reshape(-1, keyposes.shape[-1])
    points = np.concatenate([gripper_glyph(flat, length).reshape(-1, 3), flat[:, :3]])
    pixels = to_pixels(spec, points)
    n = flat.shape[0]
    lead = keyposes.shape[:-1]
    return pixels[: 4 * n].reshape(lead + (2, 2, 2)), pixels[4 * n :].reshape(lead + (2,))


def _paint_keyposes(image, segments, centers, width: float, radius: float) -> np.ndarray:
    """segments (A, K, 2, 2, 2) and centers (A, K, 2) in pixels -> painted image."""
    arms, k = centers.shape[:2]
    colors = np.concatenate([ramp(*ARM_COLORS[a % 2], k) for a in range(arms)])  # (A*K, 3)
    segments = segments.reshape(arms * k * 2, 2, 2)  # per pose: stem, cross-bar
    image = draw_segments(image, segments[:, 0], segments[:, 1], width,
                          np.repeat(colors, 2, axis=0))  # fmt: skip
    return draw_discs(image, centers.reshape(-1, 2), radius, colors)


def _paint_pointflow(image, pixels, radius: float) -> np.ndarray:
    """pixels (K, Nq, 2) -> painted image, keyframe k in colour k of POINTFLOW_COLORS."""
    k, nq = pixels.shape[:2]
    colors = np.repeat(ramp(*POINTFLOW_COLORS, k), nq, axis=0)
    return draw_discs(image, pixels.reshape(-1, 2), radius, colors)


def draw_keyposes(
    image,
    spec: camera.CameraSpec,
    keyposes,
    *,
    length: float = 0.06,
    width: float = 1.5,
    radius: float = 2.0,
) -> np.ndarray:
    """Paints predicted keyposes as gripper glyphs (`gripper_glyph`); returns a new image.

    Args:
      keyposes: (A, K, 7 or 8) per arm a (K,) sequence of poses [xyz, qxyzw(, open)]; arm a
        uses ``ARM_COLORS[a % 2]``, lighter for later keyframes.
      length: glyph size in metres; width: line width and radius: grasp-point disc, pixels.
    """
    keyposes = _check_keyposes(keyposes, 0)
    segments, centers = _keypose_pixels(spec, keyposes, length)
    return _paint_keyposes(image, segments, centers, width, radius)


def draw_pointflow(image, spec: camera.CameraSpec, pointflow, *, radius: float = 1.5):
    """Paints a pointflow (K, Nq, 3): the Nq points of keyframe k in colour k of a ramp
    (``POINTFLOW_COLORS``, first to last keyframe); returns a new image."""
    pointflow = _check_pointflow(pointflow, 0)
    return _paint_pointflow(image, to_pixels(spec, pointflow), radius)


def overlay_episode(
    frames,
    spec: camera.CameraSpec,
    call_steps,
    *,
    pointflow=None,
    keyposes=None,
    length: float = 0.06,
    width: float = 1.5,
    radius: float = 2.0,
    point_radius: float = 1.5,
) -> np.ndarray:
    """Draws each prediction on the frames it was acting on.

    Args:
      frames: (T, H, W, 3) uint8, frame t = the state at env step t (H, W of ``spec``).
      call_steps: (P,) non-decreasing env steps at which predictions were made; frame t
        shows the latest prediction with ``call_steps[p] <= t`` (none before the first).
      pointflow: optional (P, K, Nq, 3) world points per prediction (`draw_pointflow`).
      keyposes: optional (P, A, K, 7 or 8) poses per prediction (`draw_keyposes`; length,
        width and radius as there); keyposes are drawn over the pointflow.
      point_radius: pointflow disc radius in pixels.

    Returns:
      (T, H, W, 3) uint8 new frames.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[1:] != (spec.height, spec.width, 3):
        raise ValueError(
            f"frames must be (T, {spec.height}, {spec.width}, 3) for camera {spec.name!r}, "
            f"got {frames.shape}"
        )
    call_steps = np.asarray(call_steps)
    if call_steps.ndim != 1 or np.any(np.diff(call_steps) < 0):
        raise ValueError(f"call_steps must be (P,) and non-decreasing, got {call_steps!r}")
    num_calls = call_steps.shape[0]
    flow_px = keypose_px = None
    if pointflow is not None:
        pointflow = _check_pointflow(pointflow, 1)
        flow_px = to_pixels(spec, pointflow)
    if keyposes is not None:
        keyposes = _check_keyposes(keyposes, 1)
        keypose_px = _keypose_pixels(spec, keyposes, length)
    for name, value in (("pointflow", pointflow), ("keyposes", keyposes)):
        if value is not None and value.shape[0] != num_calls:
            raise ValueError(
                f"{name} must have one prediction per call: P={num_calls} first, got {value.shape}"
            )
    # calls[t]: index of the prediction acting at frame t, -1 before the first one.
    calls = np.searchsorted(call_steps, np.arange(frames.shape[0]), side="right") - 1
    out = frames.copy()
    for t, p in enumerate(calls):
        if p < 0:
            continue
        if flow_px is not None:
            out[t] = _paint_pointflow(out[t], flow_px[p], point_radius)
        if keypose_px is not None:
            out[t] = _paint_keyposes(out[t], keypose_px[0][p], keypose_px[1][p], width, radius)
    return out


# -------------------------------------------------------------------------- files
def _has_ffmpeg() -> bool:
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def check_video_path(path: str) -> str:
    """The format of a video path ("gif" or "mp4"); ValueError when it cannot be written."""
    extension = os.path.splitext(str(path))[1].lower().lstrip(".")
    if extension not in VIDEO_FORMATS:
        raise ValueError(
            f"cannot write video {path!r}: the extension must be .gif or .mp4, got "
            f"{('.' + extension) if extension else 'none'}"
        )
    if extension == "mp4" and not _has_ffmpeg():
        raise ValueError(
            f"cannot write video {path!r}: .mp4 needs the imageio-ffmpeg package "
            "(pip install imageio-ffmpeg, or the extra ppi-jax[video]); .gif needs nothing extra"
        )
    return extension


def _check_frames(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(
            f"frames must be (T >= 1, H, W, 3) uint8, got {frames.shape} {frames.dtype}"
        )
    return frames


def write_video(path: str, frames, fps: float = 10.0) -> str:
    """Writes frames (T, H, W, 3) uint8 to ``path`` (.gif or .mp4) at ``fps``; returns path.

    An .mp4 is H.264 (yuv420p, needs even sizes: odd ones are padded by one edge pixel).
    """
    extension = check_video_path(path)
    frames = _check_frames(frames)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    import imageio.v3 as iio

    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    if extension == "gif":
        # duration is per frame in milliseconds; loop=0 loops forever.
        iio.imwrite(path, frames, plugin="pillow", duration=1000.0 / fps, loop=0)
    else:
        pad = ((0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0))
        frames = np.pad(frames, pad, mode="edge")
        iio.imwrite(path, frames, extension=".mp4", fps=fps, macro_block_size=1)
    return path


def write_image(path: str, image) -> str:
    """Writes one (H, W, 3) uint8 image as a PNG; returns path."""
    if os.path.splitext(str(path))[1].lower() != ".png":
        raise ValueError(f"cannot write image {path!r}: the extension must be .png")
    image = _check_image(image)
    import imageio.v3 as iio

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    iio.imwrite(path, image, plugin="pillow", optimize=True)
    return path
