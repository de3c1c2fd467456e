"""Training data from demonstration stores: labels, cache, normaliser, split, batches.

A demonstration store is a zarr group in the Diffusion Policy / DP3 replay
layout (DESIGN.md section 3, written by ``envs_mjx.demos``):
``data/<key>`` per-frame arrays concatenated over episodes (``points (T, N, 3)``,
``colors (T, N, 3) uint8``, ``segment (T, N)``, ``proprio (T, 2, 8)``,
``action (T, 2, 8)``, ``joint_vel (T, 2 * J)``, ``object_pose (T, n_obj, 7)``),
``meta/episode_ends (E,)``, ``meta/instruction (E,)`` and root attributes
(``format``, ``format_version``, ``seed``, ``tracked_object``, ``instructions``,
``env_config``). This module reads that layout with zarr directly, so ppi_jax
works on stores written by any robot without importing envs_mjx.

Every timestep of every episode is a sample. Its inputs and targets:
  points, features  (N', 3), (N', 3)  the cloud (optionally cropped to
                    ``data.crop_lo/hi``) subsampled to ``model.num_points``;
                    features are the colours in [0, 1]
  proprio           (2, 8)            current hand poses
  query_points      (Nq, 3)           tracked-object points at frame 0
  lang              (Dl,)             one-hot instruction id, zero-padded to Dl
  actions           (2, H, 8)         [current pose, action_t, action_t+1, ...]
  keyposes          (2, K, 8)         commands at the next K keyframes
  pointflow         (K, Nq, 3)        query points carried to the next K keyframes

The inputs follow the observation contract (``ppi_jax.observation``: crop, draw rules,
features, one-hot, segment ids), which closed-loop inference follows too; the draws
here use seeded numpy generators.

Labels (``ppi_jax.labels``) and per-episode position/feature bounds are
computed once and cached beside the store as ``<store>.labels-<hash>.npz``
(no pickle). The file holds a fingerprint of the store's attributes, episode
ends and the label settings; a mismatch recomputes it. The normaliser is fitted
on the training episodes' bounds (identical to ``normalize.fit`` on all their
positions), or taken from the env's crop box.

Batches are a pure function of ``(seed, step)``: epoch ``step // num_batches``
shuffles the training frames with ``default_rng([seed, epoch])``, the last
partial batch is dropped, and the point subsample of a batch uses its own
seeded generator. A resumed run therefore sees exactly the data order of an
uninterrupted one. :class:`Prefetcher` assembles batches on a host thread and
records how long the consumer waited for them.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import queue
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import numpy as np
import zarr
from zarr.core.sync import sync

from ppi_jax import errors, labels, normalize, observation

FORMAT_NAME = "ppi_jax.envs_mjx.demos"
FORMAT_VERSION = 1
# zarr on-disk format of the stores written here (``envs_mjx.demos.ZARR_FORMAT``); both
# formats 2 and 3 are read.
ZARR_FORMAT = 2
CACHE_VERSION = 1
REQUIRED_DATA = ("points", "colors", "segment", "proprio", "action", "joint_vel", "object_pose")
NORMALIZER_MODES = ("data", "crop")
# Stream ids that keep the seeded generators of different purposes apart.
_SUBSAMPLE_STREAM = 1
_VAL_STREAM = 2


class LabelSettings(NamedTuple):
    """Everything the cached labels depend on besides the store itself."""

    horizon: int
    num_keyposes: int
    num_query: int
    cooldown: int
    pad_to: int
    vel_threshold: float
    arm_joints: int
    padding: str = "linspace"


def label_settings(model_cfg, data_cfg) -> LabelSettings:
    """Label settings of a model config (``presets.model_config``) and a data config."""
    return LabelSettings(
        horizon=int(model_cfg.horizon),
        num_keyposes=int(model_cfg.num_keyposes),
        num_query=int(model_cfg.num_query),
        cooldown=int(data_cfg.cooldown),
        pad_to=int(data_cfg.pad_to),
        vel_threshold=float(data_cfg.vel_threshold),
        arm_joints=int(data_cfg.arm_joints),
        padding=str(data_cfg.get("keyframe_padding", "linspace")),
    )


# ----------------------------------------------------------------------------- reading
# Arrays every frame of a demonstration sets to values other than zarr's fill value
# (0): zarr writes no file for a chunk that holds only the fill value and reads an
# absent chunk back as zeros, so a missing chunk of these is a lost file. Other arrays
# (joint_pos, grasp flags, instruction ids, ...) may hold only zeros over a whole
# chunk, and their absent chunks are read as zeros, as zarr defines.
ALWAYS_WRITTEN = (
    "data/points",
    "data/proprio",
    "data/action",
    "data/joint_vel",
    "data/object_pose",
    "meta/episode_ends",
)


def open_store(path: str) -> tuple[zarr.Group, dict]:
    """Opens a demonstration store read-only and checks its format.

    Returns:
      (root group, root attributes).
    Raises:
      errors.MissingStoreError: nothing at ``path``.
      errors.StoreError: unreadable zarr metadata, another format or format version
        (the message names the path).
    """
    if not os.path.exists(path):
        raise errors.MissingStoreError(
            f"{path}: no demonstration store here (generate one with "
            "`python -m experiments.generate_demos --task TASK --episodes N --out PATH`)"
        )
    try:
        root = zarr.open_group(path, mode="r")
        attrs = dict(root.attrs)
    except Exception as e:  # zarr raises several unrelated types for unreadable metadata
        raise errors.StoreError(
            f"{path}: not a readable zarr store ({type(e).__name__}: {errors.one_line(e)})"
        ) from e
    if attrs.get("format") != FORMAT_NAME:
        raise errors.StoreError(
            f"{path}: not a {FORMAT_NAME} store (attribute format={attrs.get('format')!r})"
        )
    if attrs.get("format_version") != FORMAT_VERSION:
        raise errors.StoreError(
            f"{path}: format_version {attrs.get('format_version')!r}, this reader reads "
            f"version {FORMAT_VERSION}; regenerate the store"
        )
    return root, attrs


def _chunk_exists(array, key: str) -> bool:
    store_path = array.store_path
    full = f"{store_path.path}/{key}" if store_path.path else key
    root = getattr(store_path.store, "root", None)
    if root is not None:  # a LocalStore: one stat per chunk
        return os.path.exists(os.path.join(str(root), full))
    return bool(sync(store_path.store.exists(full)))


def missing_chunks(array, rows: int) -> list[str]:
    """Keys of the chunk (or shard) files covering the first ``rows`` rows that are absent."""
    if rows <= 0 or array.ndim == 0:
        return []
    grid = array.shards or array.chunks
    counts = [-(-rows // grid[0])] + [
        -(-s // c) for s, c in zip(array.shape[1:], grid[1:], strict=True)
    ]
    keys = (array.metadata.encode_chunk_key(c) for c in itertools.product(*map(range, counts)))
    return [key for key in keys if not _chunk_exists(array, key)]


def inspect_store(path: str) -> dict[str, Any]:
    """Checks a store's layout and files without reading its frames.

    Checks the format (:func:`open_store`), that the required arrays exist, that
    the committed episode count (attribute ``num_episodes``, else the length of
    ``meta/episode_ends``) fits ``episode_ends``, that every ``data/`` array holds
    the committed frames and every ``meta/`` array the committed episodes, and that
    every chunk file of the :data:`ALWAYS_WRITTEN` arrays covering them is present
    (a few hundred file checks for a large store). A store with no committed
    episode passes (an interrupted writer's first batch).

    Returns:
      ``root``, ``attrs``, ``groups`` ({"data": {name: array}, "meta": ...}),
      ``episode_ends`` (E,) int64 of the committed episodes, ``num_frames``.
    Raises:
      errors.MissingStoreError, errors.StoreError naming the path and the problem.
    """
    root, attrs = open_store(path)
    try:
        groups = {name: dict(root[name].arrays()) for name in ("data", "meta")}
    except KeyError as e:
        raise errors.StoreError(f"{path}: corrupt store, group {e} is missing") from e
    except Exception as e:
        raise errors.StoreError(
            f"{path}: corrupt store, unreadable array metadata ({type(e).__name__}: "
            f"{errors.one_line(e)})"
        ) from e
    missing = [k for k in REQUIRED_DATA if k not in groups["data"]]
    if "episode_ends" not in groups["meta"]:
        missing.append("meta/episode_ends")
    if missing:
        raise errors.StoreError(f"{path}: corrupt store, missing arrays {missing}")
    ends_array = groups["meta"]["episode_ends"]
    num_episodes = int(attrs.get("num_episodes", ends_array.shape[0]))
    if not 0 <= num_episodes <= ends_array.shape[0]:
        raise errors.StoreError(
            f"{path}: corrupt or empty store: attributes commit {num_episodes} episodes, "
            f"episode_ends has {ends_array.shape[0]}"
        )
    _check_chunks(path, "meta/episode_ends", ends_array, num_episodes)
    try:
        ends = np.asarray(ends_array[:num_episodes], np.int64)
    except Exception as e:  # unreadable chunks: codec errors, truncated files
        raise errors.StoreError(
            f"{path}: corrupt store, reading meta/episode_ends failed ({type(e).__name__}: "
            f"{errors.one_line(e)})"
        ) from e
    if np.any(np.diff(np.concatenate([[0], ends])) < 2):
        raise errors.StoreError(
            f"{path}: corrupt or empty store: episode_ends {ends.tolist()} has an episode "
            "shorter than 2 frames"
        )
    num_frames = int(ends[-1]) if num_episodes else 0
    for group, rows, unit in (("data", num_frames, "frames"), ("meta", num_episodes, "rows")):
        for name, array in sorted(groups[group].items()):
            if array.ndim == 0 or array.shape[0] < rows:
                have = array.shape[0] if array.ndim else "no"
                need = "episode_ends needs" if group == "data" else "the store commits"
                raise errors.StoreError(
                    f"{path}: corrupt or empty store: {group}/{name} has {have} {unit}, "
                    f"{need} {rows}"
                )
            if f"{group}/{name}" in ALWAYS_WRITTEN:
                _check_chunks(path, f"{group}/{name}", array, rows)
    return {"root": root, "attrs": attrs, "groups": groups, "episode_ends": ends,
            "num_frames": num_frames}  # fmt: skip


def _check_chunks(path: str, name: str, array, rows: int) -> None:
    missing = missing_chunks(array, rows)
    if missing:
        shown = ", ".join(missing[:3]) + (
            f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        )
        raise errors.StoreError(
            f"{path}: corrupt store: {name} lacks chunk file(s) {shown} within its "
            f"{rows} committed rows (zarr would read them as zeros); regenerate the store"
        )


def read_store(path: str) -> dict[str, Any]:
    """Reads a demonstration store into memory.

    Args:
      path: the store's directory.
    Returns:
      ``data``: name -> (T, ...) numpy arrays (the committed frames only);
      ``meta``: name -> (E,) arrays; ``attrs``: root attributes;
      ``episode_ends``: (E,) int64; ``arrays``: ``"data/<name>"`` / ``"meta/<name>"``
      -> ``{"frame_shape", "dtype"}`` of every array of the store.
    Raises:
      errors.MissingStoreError (a FileNotFoundError): nothing at ``path``.
      errors.StoreError (a ValueError): not a demo store, another format version, no
        episodes, missing arrays or chunk files, inconsistent lengths, unreadable
        chunks (:func:`inspect_store`). The message names the path and the problem.
    """
    info = inspect_store(path)
    groups, attrs, ends = info["groups"], info["attrs"], info["episode_ends"]
    num_episodes, num_frames = len(ends), info["num_frames"]
    if num_episodes == 0:
        raise errors.StoreError(f"{path}: corrupt or empty store: it holds no episodes")
    try:
        data = {name: np.asarray(groups["data"][name][:num_frames]) for name in REQUIRED_DATA}
        meta = {name: np.asarray(a[:num_episodes]) for name, a in groups["meta"].items()}
    except Exception as e:  # unreadable chunks: codec errors, truncated files
        raise errors.StoreError(
            f"{path}: corrupt store, reading failed ({type(e).__name__}: {errors.one_line(e)})"
        ) from e
    _check_frame_shapes(path, data)
    arrays = {
        f"{group}/{name}": {"frame_shape": list(a.shape[1:]), "dtype": str(a.dtype)}
        for group in ("data", "meta")
        for name, a in sorted(groups[group].items())
    }
    return {"data": data, "meta": meta, "attrs": attrs, "episode_ends": ends, "arrays": arrays}


def store_identity(store: dict) -> dict[str, Any]:
    """What a training run records of its store (:func:`read_store` output).

    The task, the committed episodes and frames, every array's frame shape and
    dtype, and sha256 digests of the episode ends and of the root attributes. A
    store extended, truncated or regenerated with other settings has another
    identity; the same store moved elsewhere keeps it.
    """
    ends = np.asarray(store["episode_ends"], "<i8")
    attrs_text = json.dumps(store["attrs"], sort_keys=True, default=str)
    return {
        "task": store["attrs"].get("task"),
        "num_episodes": int(ends.shape[0]),
        "num_frames": int(ends[-1]) if ends.size else 0,
        "arrays": store.get("arrays", {}),
        "episode_ends_sha256": hashlib.sha256(ends.tobytes()).hexdigest(),
        "attrs_sha256": hashlib.sha256(attrs_text.encode()).hexdigest(),
    }


def _check_frame_shapes(path: str, data: dict) -> None:
    n = data["points"].shape[1]
    expected = {
        "points": (n, 3),
        "colors": (n, 3),
        "segment": (n,),
        "proprio": (2, 8),
        "action": (2, 8),
    }
    for name, shape in expected.items():
        if data[name].shape[1:] != shape:
            raise errors.StoreError(
                f"{path}: data/{name} frames have shape {data[name].shape[1:]}, expected {shape}"
            )
    if data["object_pose"].ndim != 3 or data["object_pose"].shape[2] != 7:
        raise errors.StoreError(
            f"{path}: data/object_pose frames have shape {data['object_pose'].shape[1:]}, "
            "expected (n_objects, 7)"
        )


def episode_slices(ends: np.ndarray) -> list[slice]:
    """(E,) one-past-the-end frame indices -> E slices."""
    starts = np.concatenate([[0], ends[:-1]])
    return [slice(int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


# ------------------------------------------------------------------------------ labels
def arm_joint_velocities(joint_vel: np.ndarray, arm_joints: int) -> np.ndarray:
    """Per-arm arm-joint velocities from the stored joint velocities.

    joint_vel: (T, 2 * J) (arm 0's J joints, then arm 1's; the first
    ``arm_joints`` of each arm are arm joints, the rest fingers) or (T, 2, J).
    Returns (T, 2, arm_joints).
    """
    v = np.asarray(joint_vel)
    if v.ndim == 2:
        if v.shape[1] % 2:
            raise ValueError(f"joint_vel (T, 2*J) needs an even width, got {v.shape}")
        v = v.reshape(v.shape[0], 2, -1)
    if v.ndim != 3 or v.shape[1] != 2 or v.shape[2] < arm_joints:
        raise ValueError(f"joint_vel must be (T, 2*J) or (T, 2, J) with J >= {arm_joints}")
    return v[:, :, :arm_joints]


def episode_labels(
    frames: dict[str, np.ndarray],
    settings: LabelSettings,
    tracked_object: int,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """Labels of one episode (T frames).

    Args:
      frames: the episode's ``REQUIRED_DATA`` arrays, each (T, ...).
      settings: label settings.
      tracked_object: index of the object whose points are the queries.
      rng: generator choosing the query points.
    Returns:
      ``keyframes (Kf,)``, ``actions (T, 2, H, 8)``, ``keyposes (T, 2, K, 8)``,
      ``pointflow (T, K, Nq, 3)``, ``query_points (Nq, 3)`` (world, frame 0).
    """
    action, proprio = frames["action"], frames["proprio"]
    t = action.shape[0]
    keyframes = labels.keyframe_indices(
        arm_joint_velocities(frames["joint_vel"], settings.arm_joints),
        action[:, :, 7],
        vel_threshold=settings.vel_threshold,
        cooldown=settings.cooldown,
        pad_to=settings.pad_to,
        padding=settings.padding,
    )
    next_kf = labels.next_keyframes(keyframes, t, settings.num_keyposes)
    pose = np.asarray(frames["object_pose"][:, tracked_object], np.float64)  # (T, 7)
    local = labels.object_points_in_object_frame(
        frames["points"][0],
        frames["segment"][0],
        pose[0],
        observation.object_segment_id(tracked_object),
        settings.num_query,
        rng,
    )
    tracks = labels.carry_points(local, pose).astype(np.float32)  # (T, Nq, 3)
    return {
        "keyframes": keyframes,
        "actions": labels.action_chunks(proprio, action, settings.horizon).astype(np.float32),
        "keyposes": labels.keypose_targets(action, next_kf).astype(np.float32),
        "pointflow": labels.pointflow_targets(tracks, next_kf),
        "query_points": tracks[0],
    }


def _episode_bounds(frames: dict, lab: dict) -> tuple[np.ndarray, ...]:
    """(3,) min and max of every position the policy normalises, (F,) feature bounds."""
    positions = np.concatenate(
        [
            frames["points"].reshape(-1, 3),
            frames["proprio"][..., :3].reshape(-1, 3),
            frames["action"][..., :3].reshape(-1, 3),
            lab["pointflow"].reshape(-1, 3),
        ]
    )
    colors = np.asarray(frames["colors"]).reshape(-1, 3)
    # Features grow with the colour byte: the bounds are the features of the extreme bytes.
    flo, fhi = observation.color_features(np.stack([colors.min(0), colors.max(0)]), xp=np)
    return positions.min(0), positions.max(0), flo, fhi


def compute_labels(store: dict, settings: LabelSettings, path: str = "") -> dict[str, np.ndarray]:
    """Labels of every episode of a store read by :func:`read_store`, concatenated.

    Query points of episode e are chosen by ``default_rng([store seed, episode
    seed])``, so they do not depend on the other episodes in the store.

    Returns:
      ``actions (T, 2, H, 8)``, ``keyposes (T, 2, K, 8)``, ``pointflow (T, K,
      Nq, 3)``, ``query_points (E, Nq, 3)``, ``keyframes`` (all episodes',
      episode-local) with ``keyframe_ends (E,)``, and per-episode bounds
      ``pos_lo, pos_hi (E, 3)``, ``feat_lo, feat_hi (E, F)``.
    """
    attrs, data = store["attrs"], store["data"]
    tracked = int(attrs.get("tracked_object", 0))
    if not 0 <= tracked < data["object_pose"].shape[1]:
        raise errors.StoreError(
            f"{path}: tracked_object={tracked} but the store has "
            f"{data['object_pose'].shape[1]} objects"
        )
    store_seed = int(attrs.get("seed", 0))
    ends = store["episode_ends"]
    episode_seeds = store["meta"].get("episode_seed", np.arange(len(ends)))
    parts: dict[str, list] = {}
    for e, frames_slice in enumerate(episode_slices(ends)):
        frames = {name: data[name][frames_slice] for name in REQUIRED_DATA}
        rng = np.random.default_rng([store_seed, int(episode_seeds[e])])
        try:
            lab = episode_labels(frames, settings, tracked, rng)
        except ValueError as err:
            raise errors.StoreError(f"{path}: episode {e}: {err}") from err
        lo, hi, flo, fhi = _episode_bounds(frames, lab)
        for name, value in (
            *lab.items(),
            ("pos_lo", lo),
            ("pos_hi", hi),
            ("feat_lo", flo),
            ("feat_hi", fhi),
        ):
            parts.setdefault(name, []).append(value)
    out = {name: np.concatenate(parts[name]) for name in ("actions", "keyposes", "pointflow")}
    out["keyframes"] = np.concatenate(parts["keyframes"]).astype(np.int64)
    out["keyframe_ends"] = np.cumsum([len(k) for k in parts["keyframes"]]).astype(np.int64)
    for name in ("query_points", "pos_lo", "pos_hi", "feat_lo", "feat_hi"):
        out[name] = np.stack(parts[name]).astype(np.float32)
    return out


def store_fingerprint(store: dict, settings: LabelSettings) -> str:
    """sha256 of what the labels depend on: attributes, episodes, shapes, settings."""
    desc = {
        "cache_version": CACHE_VERSION,
        "attrs": store["attrs"],
        "episode_ends": store["episode_ends"].tolist(),
        "episode_seed": np.asarray(store["meta"].get("episode_seed", [])).tolist(),
        "shapes": {name: list(store["data"][name].shape) for name in REQUIRED_DATA},
        "settings": settings._asdict(),
    }
    text = json.dumps(desc, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def cache_path(path: str, settings: LabelSettings) -> str:
    """Where the labels of ``path`` with ``settings`` are cached (beside the store)."""
    key = json.dumps(settings._asdict(), sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:10]
    return f"{os.path.normpath(path)}.labels-{digest}.npz"


def _read_cache(file: str, fingerprint: str) -> dict[str, np.ndarray] | None:
    """The cached labels, or None if absent, stale or unreadable."""
    if not os.path.exists(file):
        return None
    try:
        with np.load(file, allow_pickle=False) as z:
            if str(z["fingerprint"]) != fingerprint:
                return None
            return {k: z[k] for k in z.files if k != "fingerprint"}
    except Exception as e:  # a truncated or foreign file: recompute it
        warnings.warn(f"{file}: unreadable label cache ({e}); recomputing", stacklevel=3)
        return None


def _write_cache(file: str, fingerprint: str, arrays: dict[str, np.ndarray]) -> None:
    """Atomic write (temporary file, then rename); a read-only directory only warns."""
    tmp = f"{file}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, fingerprint=np.asarray(fingerprint), **arrays)
        os.replace(tmp, file)
    except OSError as e:
        warnings.warn(f"{file}: could not write the label cache ({e})", stacklevel=3)
        if os.path.exists(tmp):
            os.remove(tmp)


def load_labels(path: str, store: dict, settings: LabelSettings) -> dict[str, np.ndarray]:
    """Cached labels of a store, recomputed (and re-cached) when stale."""
    fingerprint = store_fingerprint(store, settings)
    file = cache_path(path, settings)
    cached = _read_cache(file, fingerprint)
    if cached is not None:
        return cached
    lab = compute_labels(store, settings, path)
    _write_cache(file, fingerprint, lab)
    return lab


# --------------------------------------------------------------------- split, normaliser
def split_episodes(num_episodes: int, val_fraction: float, seed: int):
    """Seeded split of episode indices into (train, val), both sorted.

    ``round(val_fraction * E)`` validation episodes, at least one when
    ``val_fraction > 0`` and ``E >= 2``; training keeps at least one.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise errors.ConfigError(f"data.val_fraction={val_fraction} must be in [0, 1)")
    num_val = int(round(val_fraction * num_episodes))
    if val_fraction > 0 and num_episodes >= 2:
        num_val = max(num_val, 1)
    num_val = min(num_val, num_episodes - 1)
    order = np.random.default_rng(seed).permutation(num_episodes)
    return np.sort(order[num_val:]), np.sort(order[:num_val])


def fit_normalizer(
    lab: dict, episodes: np.ndarray, mode: str, attrs: dict, margin: float = 0.02
) -> normalize.Normalizer:
    """Normaliser from the cached bounds of ``episodes`` (``mode="data"``) or the crop box.

    ``"data"`` equals ``normalize.fit`` on every point, hand and pointflow
    position of those episodes; ``"crop"`` uses the env's ``crop_lo``/``crop_hi``
    (from ``attrs["env_config"]``) for positions. Features always come from data.
    """
    feats = np.concatenate([lab["feat_lo"][episodes], lab["feat_hi"][episodes]])
    if mode == "data":
        positions = np.concatenate([lab["pos_lo"][episodes], lab["pos_hi"][episodes]])
        return normalize.fit(positions, feats, margin=margin)
    if mode == "crop":
        env_config = attrs.get("env_config") or {}
        if "crop_lo" not in env_config or "crop_hi" not in env_config:
            raise errors.ConfigError(
                "data.normalizer='crop' needs crop_lo/crop_hi in the store's env_config"
            )
        return normalize.from_bounds(
            env_config["crop_lo"], env_config["crop_hi"], feats.min(0), feats.max(0)
        )
    raise errors.ConfigError(f"data.normalizer={mode!r}; valid: {NORMALIZER_MODES}")


# ---------------------------------------------------------------------------- dataset
class Dataset(NamedTuple):
    """A store in memory with its labels, split and normaliser.

    Per-frame arrays have T = all frames; ``train_frames``/``val_frames`` index them.
    """

    path: str
    points: np.ndarray  # (T, N, 3) float32
    colors: np.ndarray  # (T, N, 3) uint8
    proprio: np.ndarray  # (T, 2, 8)
    instruction: np.ndarray  # (T,) int32, per frame
    episode: np.ndarray  # (T,) int32 episode of each frame
    query_points: np.ndarray  # (E, Nq, 3)
    actions: np.ndarray  # (T, 2, H, 8)
    keyposes: np.ndarray  # (T, 2, K, 8)
    pointflow: np.ndarray  # (T, K, Nq, 3)
    keyframes: list  # E arrays of episode-local keyframe steps
    train_episodes: np.ndarray
    val_episodes: np.ndarray
    train_frames: np.ndarray  # (T_train,) int64
    val_frames: np.ndarray  # (T_val,) int64
    normalizer: normalize.Normalizer
    num_points: int  # model.num_points (<= N)
    lang_dim: int
    crop: tuple | None  # ((3,), (3,)) policy-input crop box, or None
    attrs: dict
    identity: dict | None = None  # store_identity() of the store read
    # (T, N) bool: the points of the store's tracked object (its segment id), which
    # ``augment.jitter_object_colors`` may recolour; None: every point is the scene's.
    object_points: np.ndarray | None = None
    # (T, N) int8: what each point is, 0 static scene, 1 / 2 the left / right arm, 3 an
    # object (the segment ids clipped at 3); None: not loaded (load_dataset's with_follow).
    point_group: np.ndarray | None = None
    # How much of a move of the objects each hand pose would follow (labels.follow_weights):
    # {"proprio": (T, 2), "actions": (T, 2, H), "keyposes": (T, 2, K)}; None: not loaded.
    follow: dict | None = None


def input_crop(data_cfg) -> tuple | None:
    """The policy-input crop box ``(lo, hi)`` of a data config, None when unset.

    ``data.crop_lo``/``data.crop_hi`` (world units) select the points a sample
    is drawn from, before subsampling to ``model.num_points``
    (``observation.crop_mask``); inference applies the same box
    (``experiments/policy_adapter.py``).
    """
    lo, hi = tuple(data_cfg.get("crop_lo", ())), tuple(data_cfg.get("crop_hi", ()))
    if not lo and not hi:
        return None
    if len(lo) != 3 or len(hi) != 3 or any(a >= b for a, b in zip(lo, hi, strict=True)):
        raise errors.ConfigError(
            f"data.crop_lo={lo} / data.crop_hi={hi} must be 3 numbers each with lo < hi, "
            "or both empty"
        )
    return np.asarray(lo, np.float32), np.asarray(hi, np.float32)


# Label arrays by what they are indexed with (``compute_labels``).
_FRAME_LABELS = ("actions", "keyposes", "pointflow")
_EPISODE_LABELS = ("query_points", "pos_lo", "pos_hi", "feat_lo", "feat_hi")
# Store attributes that must agree between the stores of one dataset.
_SHARED_ATTRS = ("task", "instructions", "tracked_object", "n_objects")


def first_episodes(store: dict, lab: dict, num: int) -> tuple[dict, dict]:
    """A store (``read_store``) and its labels cut to their first ``num`` episodes.

    ``num`` 0, or at least the store's episodes, keeps them whole (the same dicts).
    """
    ends = store["episode_ends"]
    if num <= 0 or num >= len(ends):
        return store, lab
    frames, keyframes = int(ends[num - 1]), int(lab["keyframe_ends"][num - 1])
    store = {
        **store,
        "data": {name: value[:frames] for name, value in store["data"].items()},
        "meta": {name: value[:num] for name, value in store["meta"].items()},
        "episode_ends": ends[:num],
    }
    lab = {
        **{name: lab[name][:frames] for name in _FRAME_LABELS},
        **{name: lab[name][:num] for name in _EPISODE_LABELS},
        "keyframes": lab["keyframes"][:keyframes],
        "keyframe_ends": lab["keyframe_ends"][:num],
    }
    return store, lab


def concat_stores(parts: list[tuple[dict, dict]]) -> tuple[dict, dict]:
    """One store and its labels from several ``(store, labels)``, episodes in order.

    The attributes are the first store's; frame and episode indices (episode and
    keyframe ends) are offset by the stores before.
    """
    if len(parts) == 1:
        return parts[0]
    stores, labs = [p[0] for p in parts], [p[1] for p in parts]
    frame_offsets = np.cumsum([0] + [int(s["episode_ends"][-1]) for s in stores[:-1]])
    kf_offsets = np.cumsum([0] + [len(lab["keyframes"]) for lab in labs[:-1]])
    meta_names = set.intersection(*(set(s["meta"]) for s in stores))
    store = {
        **stores[0],
        "data": {name: np.concatenate([s["data"][name] for s in stores]) for name in REQUIRED_DATA},
        "meta": {name: np.concatenate([s["meta"][name] for s in stores]) for name in meta_names},
        "episode_ends": np.concatenate(
            [s["episode_ends"] + off for s, off in zip(stores, frame_offsets, strict=True)]
        ),
    }
    lab = {name: np.concatenate([x[name] for x in labs]) for name in (
        *_FRAME_LABELS, *_EPISODE_LABELS, "keyframes")}  # fmt: skip
    lab["keyframe_ends"] = np.concatenate(
        [x["keyframe_ends"] + off for x, off in zip(labs, kf_offsets, strict=True)]
    )
    return store, lab


def _check_same_scene(paths: list[str], stores: list[dict]) -> None:
    """Refuses stores of one dataset that differ in task, instructions, objects or cloud."""
    first = stores[0]
    for path, store in zip(paths[1:], stores[1:], strict=True):
        for key in _SHARED_ATTRS:
            if store["attrs"].get(key) != first["attrs"].get(key):
                raise errors.StoreError(
                    f"{path}: its {key} {store['attrs'].get(key)!r} differs from "
                    f"{first['attrs'].get(key)!r} of {paths[0]}: the stores of one "
                    "dataset (data.path and data.extra_paths) must share it"
                )
        if store["data"]["points"].shape[1] != first["data"]["points"].shape[1]:
            raise errors.StoreError(
                f"{path}: frames of {store['data']['points'].shape[1]} points, "
                f"{paths[0]}: {first['data']['points'].shape[1]}; the stores of one dataset "
                "need the same cloud size"
            )


def load_dataset(path: str, model_cfg, data_cfg, seed: int, with_follow: bool = False) -> Dataset:
    """Reads a store (and ``data.extra_paths``), its cached labels, splits it, fits the normaliser.

    Args:
      path: the zarr store.
      model_cfg: ``presets.model_config`` (num_points, num_query, horizon, ...).
      data_cfg: ``val_fraction, cooldown, pad_to, vel_threshold, arm_joints,
        normalizer``, optionally ``crop_lo, crop_hi``, ``extra_paths`` (stores of the
        same task whose episodes follow ``path``'s, e.g. demonstrations of other object
        sizes) and ``episodes_per_store`` (> 0: the first that many episodes of each
        store) (see ``ppi_jax.train.default_config``).
      seed: split seed.
      with_follow: also ``Dataset.point_group`` and ``Dataset.follow`` (the object shift's
        inputs, ``augment.shift_objects``); without them (None) the batches carry neither.
    """
    paths = [path, *data_cfg.get("extra_paths", ())]
    per_store = int(data_cfg.get("episodes_per_store", 0))
    settings = label_settings(model_cfg, data_cfg)
    parts = []
    for p in paths:
        store = read_store(p)
        parts.append(first_episodes(store, load_labels(p, store, settings), per_store))
    _check_same_scene(paths, [s for s, _ in parts])
    store, lab = concat_stores(parts)
    data = store["data"]
    n = data["points"].shape[1]
    if int(model_cfg.num_points) > n:
        raise errors.ConfigError(
            f"{path}: frames have {n} points but model.num_points={model_cfg.num_points}; "
            "generate demos with more points (--num_points) or lower model.num_points"
        )
    if int(model_cfg.feature_dim) != 3:
        raise errors.ConfigError(
            f"features are the stored colours (3 channels); model.feature_dim="
            f"{model_cfg.feature_dim}, expected 3"
        )
    ends = store["episode_ends"]
    instructions = np.asarray(store["meta"].get("instruction", np.zeros(len(ends))), np.int64)
    num_instr = max(len(store["attrs"].get("instructions", [])), int(instructions.max()) + 1)
    if num_instr > int(model_cfg.lang_dim):
        raise errors.ConfigError(
            f"{path}: {num_instr} instructions do not fit a one-hot of "
            f"model.lang_dim={model_cfg.lang_dim}"
        )
    identity = store_identity(parts[0][0])
    if len(parts) > 1:
        identity["extra_stores"] = [
            {"path": os.path.abspath(p), **store_identity(s)}
            for p, (s, _) in zip(paths[1:], parts[1:], strict=True)
        ]
    train_eps, val_eps = split_episodes(len(ends), float(data_cfg.val_fraction), seed)
    lengths = np.diff(np.concatenate([[0], ends]))
    episode = np.repeat(np.arange(len(ends), dtype=np.int32), lengths)
    kf_starts = np.concatenate([[0], lab["keyframe_ends"][:-1]])
    keyframes = [
        lab["keyframes"][s:e] for s, e in zip(kf_starts, lab["keyframe_ends"], strict=True)
    ]
    return Dataset(
        path=path,
        points=data["points"].astype(np.float32, copy=False),
        colors=data["colors"],
        proprio=data["proprio"].astype(np.float32, copy=False),
        instruction=instructions[episode].astype(np.int32),
        episode=episode,
        query_points=lab["query_points"],
        actions=lab["actions"],
        keyposes=lab["keyposes"],
        pointflow=lab["pointflow"],
        keyframes=keyframes,
        train_episodes=train_eps,
        val_episodes=val_eps,
        train_frames=np.flatnonzero(np.isin(episode, train_eps)),
        val_frames=np.flatnonzero(np.isin(episode, val_eps)),
        normalizer=fit_normalizer(lab, train_eps, data_cfg.normalizer, store["attrs"]),
        num_points=int(model_cfg.num_points),
        lang_dim=int(model_cfg.lang_dim),
        crop=input_crop(data_cfg),
        attrs=store["attrs"],
        identity=identity,
        object_points=observation.query_candidates(
            data["segment"], int(store["attrs"].get("tracked_object", 0)), xp=np
        ),
        point_group=point_groups(data["segment"]) if with_follow else None,
        follow=follow_labels(data, ends, keyframes, settings) if with_follow else None,
    )


def point_groups(segment: np.ndarray) -> np.ndarray:
    """(..., N) segment ids -> (..., N) int8 groups (``Dataset.point_group``): the segment
    ids with every object's clipped to ``observation.OBJECT_SEGMENT_OFFSET``."""
    return np.minimum(segment, observation.OBJECT_SEGMENT_OFFSET).astype(np.int8)


def follow_labels(data: dict, ends: np.ndarray, keyframes: list, settings: LabelSettings) -> dict:
    """``labels.follow_weights`` of every episode, concatenated (``Dataset.follow``).

    ``keyframes``: each episode's (padded) keyframes, ``Dataset.keyframes``. Each arm's
    first stop is the episode's first keyframe before padding (the keyframe rule on its
    joint velocities and commanded openness, ``pad_to`` 0).
    """
    parts: dict[str, list] = {}
    for e, sl in enumerate(episode_slices(ends)):
        action, proprio = data["action"][sl], data["proprio"][sl]
        unpadded = labels.keyframe_indices(
            arm_joint_velocities(data["joint_vel"][sl], settings.arm_joints), action[:, :, 7],
            vel_threshold=settings.vel_threshold, cooldown=settings.cooldown, pad_to=0,
        )  # fmt: skip
        next_kf = labels.next_keyframes(keyframes[e], len(action), settings.num_keyposes)
        reach = labels.first_stops(unpadded, action[:, :, 7])
        w = labels.follow_weights(proprio, action, reach, next_kf, settings.horizon)
        for name, value in w.items():
            parts.setdefault(name, []).append(value)
    return {name: np.concatenate(value) for name, value in parts.items()}


# ---------------------------------------------------------------------------- batches
# Batch entries that only the training-time augmentation reads (``make_batch``).
TRAINING_ONLY = ("object_mask", "point_group", "follow_proprio", "follow_actions",
                 "follow_keyposes")  # fmt: skip


def num_batches(num_frames: int, batch_size: int) -> int:
    """Full batches per epoch (the last partial batch is dropped)."""
    return num_frames // batch_size


def subsample_indices(rng: np.random.Generator, valid: np.ndarray, k: int) -> np.ndarray:
    """(B, N) bool -> (B, k) random indices of the valid points of each row.

    ``observation.sample_points_host``: the rule of ``observation.sample_points``
    (used at inference) with a numpy generator.
    """
    return observation.sample_points_host(rng, valid, k)


def make_batch(ds: Dataset, frames: np.ndarray, rng: np.random.Generator) -> dict:
    """Inputs and targets of the samples ``frames`` (B,) as numpy arrays.

    Shapes as in ``policy.expected_shapes`` with B = len(frames). The inputs are
    ``observation.policy_inputs`` (in numpy) of the frames, with ``ds.num_points``
    points drawn by ``subsample_indices`` from those inside the crop box, and
    ``object_mask (B, num_points)`` bool, which of them are the tracked object's (when
    ``ds.object_points`` is set), ``point_group (B, num_points)`` int8 (``Dataset.
    point_group``) and ``follow_proprio (B, 2)``, ``follow_actions (B, 2, H)``,
    ``follow_keyposes (B, 2, K)`` (``Dataset.follow``): training-time inputs only
    (``augment``, :data:`TRAINING_ONLY`), never the policy's.
    """
    frame_obs = {
        "points": ds.points[frames],
        "colors": ds.colors[frames],
        "proprio": ds.proprio[frames],
        "instruction": ds.instruction[frames],
    }
    valid = observation.crop_mask(frame_obs["points"], ds.crop, xp=np)
    idx = subsample_indices(rng, valid, ds.num_points)
    queries = ds.query_points[ds.episode[frames]]
    inputs = observation.policy_inputs(frame_obs, idx, queries, ds.lang_dim, xp=np)
    extra = {}
    if ds.object_points is not None:
        extra["object_mask"] = np.take_along_axis(ds.object_points[frames], idx, axis=-1)
    if ds.point_group is not None:
        extra["point_group"] = np.take_along_axis(ds.point_group[frames], idx, axis=-1)
    if ds.follow is not None:
        extra.update({f"follow_{name}": w[frames] for name, w in ds.follow.items()})
    return {
        **inputs,
        **extra,
        "actions": ds.actions[frames],
        "keyposes": ds.keyposes[frames],
        "pointflow": ds.pointflow[frames],
    }


def train_frames_at(ds: Dataset, step: int, batch_size: int, seed: int) -> np.ndarray:
    """(B,) frames of training step ``step``: epoch-wise seeded shuffles."""
    per_epoch = num_batches(len(ds.train_frames), batch_size)
    if per_epoch < 1:
        raise errors.ConfigError(
            f"{ds.path}: {len(ds.train_frames)} training frames are fewer than one batch of "
            f"{batch_size}"
        )
    epoch, index = divmod(int(step), per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(len(ds.train_frames))
    return ds.train_frames[perm[index * batch_size : (index + 1) * batch_size]]


def train_batch(ds: Dataset, step: int, batch_size: int, seed: int) -> dict:
    """The training batch of ``step``: a pure function of (seed, step)."""
    frames = train_frames_at(ds, step, batch_size, seed)
    rng = np.random.default_rng([seed, int(step), _SUBSAMPLE_STREAM])
    return make_batch(ds, frames, rng)


def val_batches(ds: Dataset, batch_size: int, max_batches: int, seed: int) -> list[dict]:
    """A fixed list of validation batches (same for every call with the same arguments).

    Frames come from a seeded shuffle of the validation frames, so a capped
    number of batches still spans the validation episodes.
    """
    count = min(int(max_batches), num_batches(len(ds.val_frames), batch_size))
    perm = np.random.default_rng([seed, _VAL_STREAM]).permutation(len(ds.val_frames))
    out = []
    for i in range(count):
        frames = np.sort(ds.val_frames[perm[i * batch_size : (i + 1) * batch_size]])
        out.append(make_batch(ds, frames, np.random.default_rng([seed, _VAL_STREAM, i])))
    return out


class Prefetcher:
    """Assembles items on a host thread, ``size`` ahead of the consumer.

    ``make(i)`` is called for ``i = start, start + 1, ...`` (in order, on the
    thread) and ``put(item)`` (e.g. ``jax.device_put`` to a sharding) is
    applied there too, so host work and transfers overlap the device's
    computation. ``wait_s`` accumulates the time ``next`` blocked: close to
    zero means the device never waited for data.
    """

    def __init__(
        self,
        make: Callable[[int], Any],
        start: int,
        stop: int | None = None,
        size: int = 2,
        put: Callable[[Any], Any] | None = None,
    ):
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(size)))
        self._stop = threading.Event()
        self.wait_s = 0.0
        self.count = 0

        def work():
            i = start
            try:
                while not self._stop.is_set() and (stop is None or i < stop):
                    item = make(i)
                    if put is not None:
                        item = put(item)
                    while not self._stop.is_set():
                        try:
                            self._queue.put((i, item, None), timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    i += 1
                self._queue.put((i, None, StopIteration()))
            except Exception as e:  # hand the failure to the consumer
                self._queue.put((i, None, e))

        self._thread = threading.Thread(target=work, daemon=True, name="ppi-prefetch")
        self._thread.start()

    def __iter__(self) -> Iterator:
        return self

    def __next__(self):
        t0 = time.perf_counter()
        _, item, error = self._queue.get()
        self.wait_s += time.perf_counter() - t0
        if error is not None:
            self._stop.set()
            if isinstance(error, StopIteration):
                raise StopIteration
            raise error
        self.count += 1
        return item

    def close(self) -> None:
        """Stops the thread (items not yet consumed are dropped)."""
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._queue.get(timeout=0.05)
            except queue.Empty:
                pass
        self._thread.join()


# ------------------------------------------------------------------- synthetic stores
def write_synthetic_store(
    path: str,
    num_episodes: int = 4,
    episode_len: int = 20,
    num_points: int = 64,
    seed: int = 0,
    num_instructions: int = 2,
    arm_joints: int = 7,
    zarr_format: int = ZARR_FORMAT,
) -> None:
    """Writes a small store in the demonstration layout (tests and benchmarks), in zarr's
    on-disk format ``zarr_format`` (2 or 3).

    Each episode: a ball (object 0, segment ``object_segment_id(0)``) at a random spot is carried up
    by the left hand along a straight line while rotating about z; the right
    hand holds still. The left gripper closes at a third of the episode.
    Joint velocities are the hands' finite differences spread over the arm
    joints (zero for the still arm), so keyframes and pointflow are
    well-defined. Everything is a function of ``seed``.
    """
    rng = np.random.default_rng(seed)
    t, n = episode_len, num_points
    cols: dict[str, list] = {k: [] for k in (*REQUIRED_DATA, "joint_pos")}
    for _ in range(num_episodes):
        start = np.array([0.45, 0.0, 0.80]) + rng.uniform(-0.08, 0.08, 3) * [1, 1, 0]
        s = np.linspace(0.0, 1.0, t)[:, None]
        ball = start + s * np.array([0.0, 0.0, 0.25])  # (T, 3)
        yaw = 0.6 * s[:, 0]
        quat = np.stack([0 * yaw, 0 * yaw, np.sin(yaw / 2), np.cos(yaw / 2)], -1)
        pose = np.concatenate([ball, quat], -1)[:, None]  # (T, 1, 7)
        left = np.concatenate(
            [ball + [0.0, 0.1, 0.0], quat, (np.arange(t) < t // 3)[:, None].astype(float)], -1
        )
        right = np.tile(np.array([0.45, -0.3, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0]), (t, 1))
        proprio = np.stack([left, right], 1)  # (T, 2, 8)
        action = np.concatenate([proprio[1:], proprio[-1:]])
        # Points: a third on the ball surface, the rest on the table, re-sampled per frame.
        m = n // 3
        dirs = rng.normal(size=(t, m, 3))
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        on_ball = ball[:, None] + 0.05 * dirs
        table = np.concatenate(
            [rng.uniform([0.2, -0.5], [0.8, 0.5], (t, n - m, 2)), np.full((t, n - m, 1), 0.75)],
            -1,
        )
        ball_id = observation.object_segment_id(0)
        segment = np.concatenate(
            [np.full((t, m), ball_id), np.full((t, n - m), observation.SEGMENT_BACKGROUND)], 1
        )
        colors = np.where(segment[..., None] == ball_id, [220, 40, 30], [120, 110, 100])
        speed = np.linalg.norm(np.diff(left[:, :3], axis=0, prepend=left[:1, :3]), axis=-1)
        vel = np.zeros((t, 2, arm_joints + 2))
        vel[:, 0, :arm_joints] = 20.0 * speed[:, None]
        for name, value in (
            ("points", np.concatenate([on_ball, table], 1)),
            ("colors", colors),
            ("segment", segment),
            ("proprio", proprio),
            ("action", action),
            ("joint_vel", vel.reshape(t, -1)),
            ("joint_pos", np.zeros((t, 2 * (arm_joints + 2)))),
            ("object_pose", pose),
        ):
            cols[name].append(value)
    dtypes = {"colors": np.uint8, "segment": np.int16}
    root = zarr.open_group(path, mode="w", zarr_format=zarr_format)
    data = root.create_group("data")
    for name, values in cols.items():
        data.create_array(name, data=np.concatenate(values).astype(dtypes.get(name, np.float32)))
    meta = root.create_group("meta")
    ends = np.arange(1, num_episodes + 1, dtype=np.int64) * t
    meta.create_array("episode_ends", data=ends)
    meta.create_array("episode_seed", data=np.arange(num_episodes, dtype=np.int64))
    meta.create_array(
        "instruction", data=(np.arange(num_episodes) % num_instructions).astype(np.int32)
    )
    root.update_attributes(
        {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "task": "synthetic_lift",
            "instructions": [f"instruction {i}" for i in range(num_instructions)],
            "env_config": {"crop_lo": [0.1, -0.6, 0.7], "crop_hi": [0.9, 0.6, 1.5]},
            "seed": int(seed),
            "tracked_object": 0,
            "n_objects": 1,
            "num_episodes": int(num_episodes),
        }
    )
