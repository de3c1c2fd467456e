"""Pure ray-cast cameras: RGB-D, segmentation and world-frame point clouds on MuJoCo MJX.

A camera is a pinhole model described by a `CameraSpec` (position, look-at point, up vector,
vertical field of view, resolution). `camera_rays` turns it into one world-frame ray per
pixel (numpy, computed once at trace time); `render_rays` casts those rays into an
`mjx.Data` (with `envs_mjx.raycast`, which returns what one `mjx.ray` per ray returns, 3-8x
faster; models with meshes use `mjx.ray` itself) and shades each hit from the hit geom alone;
`point_cloud` keeps the hits inside a crop box and samples a fixed number of them.

Everything on the traced side is jittable and `vmap`-able over `mjx.Data` (batched envs).

Conventions:
  * Pixels are row-major from the top-left pixel; pixel (i, j) looks through the point
    (j + 0.5, i + 0.5) of the image plane, so the principal point sits at the image centre.
    Square pixels, focal length f = (height / 2) / tan(fovy / 2) in pixels, as in MuJoCo.
  * depth is the distance along the unit ray (the value `mujoco.mj_ray` returns), -1 on a miss.
  * Only plane, sphere, capsule, ellipsoid, box (and mesh) geoms are seen: `mjx.ray` ignores
    cylinders, so scenes built for these cameras should use capsules or boxes instead.
  * Colour is the material's rgba when the geom has a material, else the geom's rgba (the
    rule `mjx.ray` uses for visibility; MuJoCo's OpenGL renderer instead lets a non-default
    geom rgba override the material). Textures are ignored.
  * `mjx.ray` gathers material colours unconditionally and crashes on a model with no
    materials: give every model at least one (a dummy `<material name="dummy"/>` will do).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import raycast

# Surface-normal rules this module knows; other geom types (mesh) get the normal that faces
# the camera head-on, which keeps shading finite without per-triangle work.
_PLANE, _SPHERE, _CAPSULE = raycast.PLANE, raycast.SPHERE, raycast.CAPSULE
_ELLIPSOID, _BOX = raycast.ELLIPSOID, raycast.BOX

_EPS = 1e-9


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera placed by position and look-at point.

    Attributes:
      name: label for logs and image keys.
      pos: (3,) camera centre, world frame.
      lookat: (3,) point the optical axis passes through.
      up: (3,) approximate up direction; only its component orthogonal to the view matters.
      fovy: vertical field of view in degrees, in (0, 180).
      width, height: image size in pixels.
    """

    name: str
    pos: tuple[float, float, float]
    lookat: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fovy: float = 60.0
    width: int = 48
    height: int = 48

    def __post_init__(self):
        for field in ("pos", "lookat", "up"):
            value = np.asarray(getattr(self, field), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ValueError(
                    f"CameraSpec {self.name!r}: {field} must be 3 finite numbers, "
                    f"got {getattr(self, field)!r}"
                )
        for field in ("width", "height"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(
                    f"CameraSpec {self.name!r}: {field} must be a positive int, got {value!r}"
                )
        if not 0.0 < float(self.fovy) < 180.0:
            raise ValueError(
                f"CameraSpec {self.name!r}: fovy must be in (0, 180) degrees, got {self.fovy!r}"
            )
        forward = np.subtract(self.lookat, self.pos, dtype=np.float64)
        if np.linalg.norm(forward) < 1e-9:
            raise ValueError(
                f"CameraSpec {self.name!r}: lookat must differ from pos, both are {self.pos!r}"
            )
        side = np.cross(forward / np.linalg.norm(forward), np.asarray(self.up, np.float64))
        if np.linalg.norm(side) < 1e-6:
            raise ValueError(
                f"CameraSpec {self.name!r}: up {self.up!r} is parallel to the view direction "
                f"{tuple(forward)!r}"
            )


def camera_frame(spec: CameraSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal camera axes in the world frame.

    Returns:
      right, up, forward: each (3,) float64, right-handed (right x up = -forward). forward is
      the optical axis; (right, up) are the `xyaxes` of the equivalent MuJoCo camera, which
      looks along its own -z.
    """
    forward = np.subtract(spec.lookat, spec.pos, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(spec.up, np.float64))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return right, up, forward


def focal_length(spec: CameraSpec) -> float:
    """Focal length in pixels from the vertical field of view (square pixels)."""
    return 0.5 * spec.height / np.tan(np.deg2rad(spec.fovy) / 2.0)


def camera_rays(spec: CameraSpec) -> tuple[np.ndarray, np.ndarray]:
    """One world-frame ray per pixel of a pinhole camera.

    Returns:
      origins: (P, 3) float32, every row the camera centre; P = height * width.
      dirs: (P, 3) float32 unit directions, row-major from the top-left pixel.
    """
    right, up, forward = camera_frame(spec)
    f = focal_length(spec)
    # Image-plane coordinates of pixel centres at unit distance: x to the right, y upwards.
    x = (np.arange(spec.width) + 0.5 - 0.5 * spec.width) / f
    y = (0.5 * spec.height - np.arange(spec.height) - 0.5) / f
    xx, yy = np.meshgrid(x, y)  # (H, W) each, row index = image row
    dirs = forward + xx[..., None] * right + yy[..., None] * up
    dirs = dirs.reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    origins = np.broadcast_to(np.asarray(spec.pos, np.float64), dirs.shape)
    return origins.astype(np.float32), dirs.astype(np.float32)


def stack_rays(specs: Sequence[CameraSpec]) -> tuple[np.ndarray, np.ndarray]:
    """Rays of several cameras concatenated in the order given.

    Returns:
      origins, dirs: (sum_c height_c * width_c, 3) float32.
    """
    if len(specs) == 0:
        raise ValueError("stack_rays needs at least one CameraSpec, got none")
    rays = [camera_rays(spec) for spec in specs]
    return (
        np.concatenate([o for o, _ in rays], axis=0),
        np.concatenate([d for _, d in rays], axis=0),
    )


def project_points(spec: CameraSpec, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Pinhole projection of world points into a camera's pixel grid (inverse of camera_rays).

    Args:
      spec: the camera.
      points: (..., 3) world-frame xyz.

    Returns:
      pixels: (..., 2) continuous [row, col] with pixel (i, j)'s centre at exactly (i, j).
      z: (...,) distance along the optical axis; points with z <= 0 are behind the camera
        and their pixels are meaningless.
    """
    points = jnp.asarray(points)
    if points.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {points.shape}")
    right, up, forward = (jnp.asarray(a, points.dtype) for a in camera_frame(spec))
    rel = points - jnp.asarray(spec.pos, points.dtype)
    z = rel @ forward
    f = focal_length(spec)
    safe_z = jnp.where(jnp.abs(z) > _EPS, z, _EPS)
    col = f * (rel @ right) / safe_z + 0.5 * spec.width - 0.5
    row = 0.5 * spec.height - 0.5 - f * (rel @ up) / safe_z
    return jnp.stack([row, col], axis=-1), z


def _normalize(v: jax.Array) -> jax.Array:
    """v / |v| along the last axis, finite for zero vectors. v: (..., 3)."""
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def _local_normal(
    geom_type: jax.Array, size: jax.Array, p: jax.Array, v: jax.Array, present: frozenset
) -> jax.Array:
    """Outward surface normal of one primitive at a surface point, in the geom's frame.

    Args:
      geom_type: () int mjtGeom code of the hit geom.
      size: (3,) the geom's size parameters.
      p: (3,) hit point in the geom frame.
      v: (3,) ray direction in the geom frame (the fallback normal is -v).
      present: the geom types in the model; rules for absent types are not traced.

    Returns:
      (3,) unit normal.
    """
    cases = []
    if _PLANE in present:
        # mjx.ray only hits a plane from its front (+z) side.
        cases.append((_PLANE, jnp.array([0.0, 0.0, 1.0], p.dtype)))
    if _SPHERE in present:
        cases.append((_SPHERE, p))
    if _CAPSULE in present:
        # Offset from the nearest point of the capsule's axis segment.
        axis_point = jnp.clip(p[2], -size[1], size[1])
        cases.append((_CAPSULE, p - jnp.array([0.0, 0.0, 1.0], p.dtype) * axis_point))
    if _ELLIPSOID in present:
        # Gradient of sum((p / size)^2).
        cases.append((_ELLIPSOID, p / jnp.maximum(size * size, _EPS)))
    if _BOX in present:
        # The face whose slab the point is deepest against (largest |p_i| / size_i).
        ratio = jnp.abs(p) / jnp.maximum(size, _EPS)
        axis = jnp.argmax(ratio)
        cases.append((_BOX, jnp.where(jnp.arange(3) == axis, jnp.sign(p), 0.0)))
    normal = -v
    for code, value in cases:
        normal = jnp.where(geom_type == code, value, normal)
    return _normalize(normal)


def _check_rays(origins: jax.Array, dirs: jax.Array) -> None:
    if origins.ndim != 2 or origins.shape[-1] != 3 or origins.shape != dirs.shape:
        raise ValueError(
            f"origins and dirs must both have shape (P, 3), got {origins.shape} and {dirs.shape}"
        )


def render_rays(
    m: mjx.Model,
    d: mjx.Data,
    origins: jax.Array,
    dirs: jax.Array,
    *,
    light_dir: Sequence[float] = (-0.3, 0.2, -1.0),
    ambient: float = 0.35,
    geomgroup: Sequence[int] | None = None,
    brightness: float | jax.Array = 1.0,
    ray_chunk: int | None = 2304,
    caster: str = "raycast",
) -> dict[str, jax.Array]:
    """Casts rays into the scene and shades the hits (`raycast.cast_rays`, or one `mjx.ray`
    per ray for models with meshes).

    The model needs at least one material (an `mjx.ray` requirement, see the module docstring).
    `d` must have its geom poses computed (`mjx.forward` or `mjx.kinematics`).

    Args:
      m: MJX model.
      d: MJX data (unbatched; `jax.vmap` this function for batches).
      origins: (P, 3) ray origins, world frame.
      dirs: (P, 3) unit ray directions, world frame.
      light_dir: (3,) direction the directional light travels (need not be unit).
      ambient: fraction of the base colour lit regardless of orientation, in [0, 1].
      geomgroup: optional per-group visibility flags as in `mjx.ray` (static), None = all.
      brightness: scalar multiplier on the shaded colour (traced ok, e.g. per-env flicker).
      ray_chunk: most rays cast at once (static); larger ray sets run as a `lax.map` over
        equal chunks, which bounds memory under a wide vmap (with one `mjx.ray` per ray
        at batch 4096, 4 x 48x48 rays and 28 geoms on an H200, peak memory fell from 36 GiB
        unchunked to 9 GiB and time did not rise; with `raycast` on a 2-core CPU, chunks of
        2304 rays are about as fast as one pass). None casts all rays in one pass.
      caster: "raycast" (`envs_mjx.raycast`; models with meshes fall back to `mjx.ray`) or
        "mjx" (one `mjx.ray` per ray), static. Both return the same hits up to rounding.

    Returns:
      dict with
        depth: (P,) distance along the ray, -1 on a miss;
        geom_id: (P,) int32 hit geom, -1 on a miss;
        rgb: (P, 3) colour in [0, 1], 0 on a miss;
        xyz: (P, 3) world hit point, 0 on a miss;
        normal: (P, 3) outward unit surface normal, world frame, 0 on a miss;
        hit: (P,) bool.
    """
    origins = jnp.asarray(origins, jnp.float32)
    dirs = jnp.asarray(dirs, jnp.float32)
    _check_rays(origins, dirs)
    if m.nmat == 0:
        raise ValueError(
            "render_rays: the model has no materials, which mjx.ray cannot handle; "
            "add one, e.g. <asset><material name='dummy'/></asset>"
        )
    if caster not in raycast.CASTERS:
        raise ValueError(f"caster must be one of {raycast.CASTERS}, got {caster!r}")
    group = () if geomgroup is None else tuple(int(g) for g in geomgroup)
    light = _normalize(jnp.asarray(light_dir, jnp.float32))

    def cast(o, v):
        return _cast_and_shade(m, d, o, v, group, light, ambient, brightness, caster)

    if ray_chunk is not None and (
        isinstance(ray_chunk, bool) or not isinstance(ray_chunk, (int, np.integer)) or ray_chunk < 1
    ):
        raise ValueError(f"ray_chunk must be a positive int or None, got {ray_chunk!r}")
    num_rays = origins.shape[0]
    if ray_chunk is None or ray_chunk >= num_rays:
        return cast(origins, dirs)
    # Equal chunks of at most ray_chunk rays; the few padding rays repeat the first ray.
    num_chunks = -(-num_rays // ray_chunk)
    size = -(-num_rays // num_chunks)
    pad = num_chunks * size - num_rays

    def chunks(x):
        x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, 3))], axis=0)
        return x.reshape(num_chunks, size, 3)

    out = jax.lax.map(lambda ov: cast(*ov), (chunks(origins), chunks(dirs)))
    return {k: v.reshape((num_chunks * size,) + v.shape[2:])[:num_rays] for k, v in out.items()}


def _cast_and_shade(
    m: mjx.Model,
    d: mjx.Data,
    origins: jax.Array,
    dirs: jax.Array,
    group: tuple[int, ...],
    light: jax.Array,
    ambient: float,
    brightness: float | jax.Array,
    caster: str,
) -> dict[str, jax.Array]:
    """render_rays for one chunk of rays. origins, dirs: (P, 3); light: (3,) unit."""

    if caster == "raycast" and raycast.supports(m):
        depth, geom_id = raycast.cast_rays(m, d, origins, dirs, geomgroup=group)
    else:  # meshes: one mjx.ray per ray

        def cast(origin, direction):
            return mjx.ray(m, d, origin, direction, geomgroup=group)

        depth, geom_id = jax.vmap(cast)(origins, dirs)
    geom_id = geom_id.astype(jnp.int32)
    hit = geom_id >= 0
    safe_id = jnp.maximum(geom_id, 0)
    xyz = origins + depth[:, None] * dirs

    # Shading touches only the hit geom: gather its pose, size, type and colour.
    rot = d.geom_xmat[safe_id]  # (P, 3, 3) local -> world
    local_p = jnp.einsum("pji,pj->pi", rot, xyz - d.geom_xpos[safe_id])
    local_v = jnp.einsum("pji,pj->pi", rot, dirs)
    geom_type = jnp.asarray(np.asarray(m.geom_type, np.int32))[safe_id]
    present = frozenset(int(t) for t in np.unique(np.asarray(m.geom_type)))
    local_n = jax.vmap(lambda t, s, p, v: _local_normal(t, s, p, v, present))(
        geom_type, m.geom_size[safe_id], local_p, local_v
    )
    normal = jnp.einsum("pij,pj->pi", rot, local_n)

    mat_id = jnp.asarray(m.geom_matid)[safe_id]
    mat_rgb = m.mat_rgba[jnp.maximum(mat_id, 0), :3]
    base_rgb = jnp.where((mat_id >= 0)[:, None], mat_rgb, m.geom_rgba[safe_id, :3])
    lambert = jnp.maximum(normal @ -light, 0.0)
    shade = ambient + (1.0 - ambient) * lambert
    rgb = jnp.clip(base_rgb * shade[:, None] * brightness, 0.0, 1.0)

    mask = hit[:, None]
    return {
        "depth": jnp.where(hit, depth, -1.0),
        "geom_id": geom_id,
        "rgb": jnp.where(mask, rgb, 0.0),
        "xyz": jnp.where(mask, xyz, 0.0),
        "normal": jnp.where(mask, normal, 0.0),
        "hit": hit,
    }


def render_camera(m: mjx.Model, d: mjx.Data, spec: CameraSpec, **render_kw) -> dict:
    """`render_rays` for one camera, reshaped to images.

    Returns:
      dict of (height, width) arrays (depth, geom_id, hit) and (height, width, 3) arrays
      (rgb, xyz, normal).
    """
    origins, dirs = camera_rays(spec)
    flat = render_rays(m, d, origins, dirs, **render_kw)
    return {k: v.reshape((spec.height, spec.width) + v.shape[1:]) for k, v in flat.items()}


def _check_num_points(num_points) -> None:
    if isinstance(num_points, bool) or not isinstance(num_points, (int, np.integer)):
        raise ValueError(f"num_points must be a static positive int, got {num_points!r}")
    if num_points < 1:
        raise ValueError(f"num_points must be positive, got {num_points}")


def sample_valid_indices(
    valid: jax.Array, key: jax.Array, num_points: int
) -> tuple[jax.Array, jax.Array]:
    """Uniformly samples a fixed number of indices of True entries of a mask.

    A uniformly random ordering of the valid entries is drawn and indices are taken from it
    in turn, cycling when there are fewer than num_points: with at least num_points valid
    entries none repeats (sampling without replacement); with fewer, every valid entry is
    used and counts differ by at most one.

    Args:
      valid: (P,) bool mask.
      key: PRNG key.
      num_points: N, static number of indices.

    Returns:
      indices: (N,) int32 into the mask; meaningless (all point at one entry) when no entry is
        valid, so callers mask with num_valid > 0.
      num_valid: () int32 number of True entries.
    """
    _check_num_points(num_points)
    if valid.ndim != 1:
        raise ValueError(f"valid must have shape (P,), got {valid.shape}")
    num_valid = jnp.sum(valid, dtype=jnp.int32)
    # Random scores rank valid entries first (scores in [0, 1) vs -1) in uniformly random
    # order; only the top min(N, P) ranks can ever be used, so top_k beats a full sort.
    num_entries = valid.shape[0]
    k = min(num_points, num_entries)
    score = jnp.where(valid, jax.random.uniform(key, (num_entries,)), -1.0)
    _, ranked = jax.lax.top_k(score, k)
    pool = jnp.maximum(jnp.minimum(num_valid, k), 1)
    return ranked[jnp.arange(num_points) % pool].astype(jnp.int32), num_valid


def point_cloud(
    m: mjx.Model,
    d: mjx.Data,
    origins: jax.Array,
    dirs: jax.Array,
    key: jax.Array,
    *,
    num_points: int,
    crop_lo: Sequence[float] | jax.Array,
    crop_hi: Sequence[float] | jax.Array,
    geom_segment: jax.Array,
    **render_kw,
) -> dict[str, jax.Array]:
    """Renders the rays and samples a fixed-size, segmented point cloud inside a crop box.

    Valid points are hits with crop_lo <= xyz <= crop_hi; they are sampled uniformly by
    `sample_valid_indices` (no repeats when at least num_points are valid, else every valid
    point, cycled).

    Args:
      m, d: MJX model and (unbatched) data with geom poses computed.
      origins, dirs: (P, 3) rays, e.g. from `stack_rays`.
      key: PRNG key for the sample.
      num_points: N, the static number of output points.
      crop_lo, crop_hi: (3,) corners of the world-frame crop box.
      geom_segment: (ngeom,) int32 entity id of each geom.
      **render_kw: passed to `render_rays` (light_dir, ambient, geomgroup, brightness,
        ray_chunk, caster).

    Returns:
      dict with points (N, 3), colors (N, 3), segment (N,) int32 and num_valid () int32;
      all zeros when no pixel is valid.
    """
    _check_num_points(num_points)
    lo = jnp.asarray(crop_lo, jnp.float32)
    hi = jnp.asarray(crop_hi, jnp.float32)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"crop_lo and crop_hi must have shape (3,), got {lo.shape} and {hi.shape}")
    geom_segment = jnp.asarray(geom_segment, jnp.int32)
    if geom_segment.shape != (m.ngeom,):
        raise ValueError(
            f"geom_segment must have shape (ngeom,) = ({m.ngeom},), got {geom_segment.shape}"
        )

    image = render_rays(m, d, origins, dirs, **render_kw)
    xyz = image["xyz"]
    valid = image["hit"] & jnp.all((xyz >= lo) & (xyz <= hi), axis=-1)
    picks, num_valid = sample_valid_indices(valid, key, num_points)

    any_valid = num_valid > 0
    return {
        "points": jnp.where(any_valid, xyz[picks], 0.0),
        "colors": jnp.where(any_valid, image["rgb"][picks], 0.0),
        "segment": jnp.where(any_valid, geom_segment[image["geom_id"][picks]], 0),
        "num_valid": num_valid,
    }
