"""Scripted-expert demonstrations, generated in batches, stored as zarr.

Layout (DESIGN.md §3; the replay-buffer layout of Diffusion Policy and DP3, in zarr's
on-disk format 2 so that their zarr-2 readers open it; ``ZARR_FORMAT``):

``data/<key>``: per-step arrays concatenated over all episodes along time,
  ``points (T, N, 3) f32``, ``colors (T, N, 3) uint8`` (0..255), ``segment
  (T, N) int16``, ``proprio (T, 2, 8) f32``, ``joint_pos, joint_vel (T, 18)
  f32`` (and any other observation the env has), ``action (T, 2, 8) f32``,
  ``object_pose (T, n_obj, 7) f32``, ``grasp (T, 2, n_obj) bool`` and every
  other per-step info array as ``info_<key>``. Frame t is the observation the
  expert acted on and the action it took there.
``meta/episode_ends (E,) int64``: one past each episode's last frame.
``meta/episode_seed (E,) int64``: the attempt index ``i`` whose key
  ``fold_in(key(seed), i)`` produced the episode.
``meta/instruction (E,) int32`` and ``meta/steps_to_success (E,) int32``.
Root attributes: ``format`` (= FORMAT_NAME), ``format_version``, ``task``,
  ``instructions``, ``env_config`` (the env's ConfigDict as JSON), ``seed``,
  ``tracked_object``, ``n_objects``, ``control_dt``, ``max_episode_steps``,
  the generation settings ``batch`` and ``settle_steps``, and the progress
  counters ``attempts``, ``dropped``, ``num_episodes``.

Episodes: attempt ``i`` runs the expert from ``fold_in(key(seed), i)`` for
``max_episode_steps`` steps; only successful attempts are kept, truncated
``settle_steps`` frames after the first success (so the last frames show the
task done and the arms settling), or at the episode limit if that comes first.
Attempts run in batches of ``batch`` consecutive indices.

Interrupt safety: a batch is written in the order data arrays -> per-episode
meta arrays -> ``episode_ends`` -> the attribute counters, each write atomic
(zarr's local store renames complete files into place). The counters are the
commit record: on restart with matching settings, every array is truncated to
the committed counts and generation goes on from the committed attempt, so an
interrupted-then-resumed run ends with the same arrays as an uninterrupted one.
Until then the store stays readable: episodes up to the committed count are
complete (zarr grows an array's shape before it writes the new rows, so rows
past the counters -- even a trailing ``episode_ends`` entry -- may be unwritten;
:func:`read_demos` reads only the committed part).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import zarr
from tqdm.auto import tqdm

from envs_mjx.rollout import episode_keys, expert_policy, rollout_episodes

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "ZARR_FORMAT",
    "demo_lengths",
    "generate_demos",
    "is_zarr_group",
    "read_demos",
]

FORMAT_NAME = "ppi_jax.envs_mjx.demos"
FORMAT_VERSION = 1
# The zarr on-disk format stores are written in. Format 2 (``.zgroup`` / ``.zarray`` /
# ``.zattrs``, blosc-compressed chunks) is what zarr-python 2 reads, and with it the
# replay-buffer readers of Diffusion Policy and DP3 (zarr 2.12); zarr-python 3 reads and
# writes it too. Stores in format 3 (``zarr.json``) are read as well.
ZARR_FORMAT = 2
# The file that marks a directory as a zarr group, per on-disk format.
_GROUP_FILES = (".zgroup", "zarr.json")

# Per-step info entries that are not stored per frame: the PRNG keys are dropped
# by the rollout, the instruction is per episode (meta/instruction), the step
# counter is implied by the position in the episode.
_INFO_NOT_STORED = ("key", "obs_key", "instruction", "step")
_INFO_STORED_AS_IS = ("object_pose", "grasp")
# Settings that must match for an existing store to be resumed.
_RESUME_KEYS = ("format", "format_version", "task", "env_config", "seed", "batch", "settle_steps")
_CHUNK_BYTES = 2**21  # ~2 MiB per chunk along time: large enough to read fast


def _field_name(group: str, key: str) -> str:
    """Name under data/ of an obs or info entry."""
    if group == "info" and key not in _INFO_STORED_AS_IS:
        return f"info_{key}"
    return key


def _storage_dtype(name: str, dtype) -> np.dtype:
    """On-disk dtype: colours as bytes, segment ids as int16, floats as float32."""
    if name == "colors":
        return np.dtype(np.uint8)
    if name == "segment":
        return np.dtype(np.int16)
    if np.issubdtype(dtype, np.floating):
        return np.dtype(np.float32)
    return np.dtype(dtype)


def _to_storage(name: str, values: np.ndarray) -> np.ndarray:
    """Converts per-step values (T, ...) to their on-disk dtype."""
    if name == "colors":
        return np.round(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)
    if name == "segment":
        if values.size and (values.min() < np.iinfo(np.int16).min or values.max() > 32767):
            raise ValueError(
                f"segment ids must fit int16; got range [{values.min()}, {values.max()}]"
            )
        return values.astype(np.int16)
    return values.astype(_storage_dtype(name, values.dtype))


def _step_fields(env) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-frame (shape, on-disk dtype) of every data/ array, from the env's reset spec."""
    spec = jax.eval_shape(env.reset, jax.random.key(0))
    fields = {}
    for key, leaf in spec.obs.items():
        fields[_field_name("obs", key)] = (tuple(leaf.shape), _storage_dtype(key, leaf.dtype))
    fields["action"] = (tuple(env.action_shape), np.dtype(np.float32))
    for key, leaf in spec.info.items():
        if key in _INFO_NOT_STORED or jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            continue
        name = _field_name("info", key)
        fields[name] = (tuple(leaf.shape), _storage_dtype(name, leaf.dtype))
    return fields


def _per_step_arrays(trajectory: dict) -> dict[str, np.ndarray]:
    """The rollout's trajectory (B, T, ...) as data/ arrays named like the store."""
    arrays = {_field_name("obs", k): v for k, v in trajectory["obs"].items()}
    arrays["action"] = trajectory["action"]
    for key, value in trajectory["info"].items():
        if key not in _INFO_NOT_STORED:
            arrays[_field_name("info", key)] = value
    return arrays


def demo_lengths(steps_to_success: np.ndarray, settle_steps: int, max_steps: int) -> np.ndarray:
    """Frames kept per episode: up to ``settle_steps`` past the first success.

    Args:
      steps_to_success: (B,) int, env steps until the first success, -1 if never.
      settle_steps: frames kept after the first successful state (>= 1, so the
        successful state itself is stored).
      max_steps: frames in the rollout.

    Returns:
      lengths: (B,) int64, 0 for episodes not kept (no success, or success at reset).
    """
    steps = np.asarray(steps_to_success, np.int64)
    lengths = np.minimum(steps + settle_steps, max_steps)
    return np.where(steps > 0, lengths, 0)


def _chunk_rows(frame_shape: tuple[int, ...], dtype: np.dtype) -> int:
    frame_bytes = max(1, int(np.prod(frame_shape, dtype=np.int64)) * dtype.itemsize)
    return int(np.clip(_CHUNK_BYTES // frame_bytes, 16, 4096))


def _generation_attrs(env, seed: int, batch: int, settle_steps: int) -> dict[str, Any]:
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "task": env.name,
        "instructions": list(env.instructions),
        "env_config": json.loads(env.config.to_json(sort_keys=True)),
        "seed": int(seed),
        "tracked_object": int(env.tracked_object),
        "n_objects": int(env.n_objects),
        "control_dt": float(env.control_dt),
        "max_episode_steps": int(env.max_episode_steps),
        "batch": int(batch),
        "settle_steps": int(settle_steps),
    }


def is_zarr_group(path: str) -> bool:
    """Whether ``path`` is a directory holding a zarr group's metadata (format 2 or 3)."""
    return any(os.path.isfile(os.path.join(path, name)) for name in _GROUP_FILES)


def _create_store(path: str, env, attrs: dict) -> zarr.Group:
    root = zarr.open_group(path, mode="w-", zarr_format=ZARR_FORMAT)
    data = root.create_group("data")
    for name, (shape, dtype) in _step_fields(env).items():
        chunks = (_chunk_rows(shape, dtype),) + shape
        data.create_array(name, shape=(0,) + shape, dtype=dtype, chunks=chunks)
    meta = root.create_group("meta")
    for name, dtype in _META_DTYPES.items():
        meta.create_array(name, shape=(0,), dtype=dtype, chunks=(4096,))
    root.update_attributes({**attrs, "attempts": 0, "dropped": 0, "num_episodes": 0})
    return root


# Per-episode arrays; episode_ends is written last of them (see _append_batch).
_META_DTYPES = {
    "episode_seed": np.dtype(np.int64),
    "instruction": np.dtype(np.int32),
    "steps_to_success": np.dtype(np.int32),
    "episode_ends": np.dtype(np.int64),
}


def _truncate_to_commit(root: zarr.Group) -> None:
    """Drops whatever an interrupted batch wrote past the committed counters."""
    num_episodes = int(root.attrs["num_episodes"])
    ends = root["meta/episode_ends"]
    if ends.shape[0] < num_episodes:
        raise ValueError(
            f"corrupt demo store: attributes commit {num_episodes} episodes but "
            f"meta/episode_ends has {ends.shape[0]}"
        )
    num_frames = int(ends[num_episodes - 1]) if num_episodes else 0
    for name in _META_DTYPES:
        array = root[f"meta/{name}"]
        if array.shape[0] != num_episodes:
            array.resize((num_episodes,))
    for name, array in root["data"].arrays():
        if array.shape[0] < num_frames:
            raise ValueError(
                f"corrupt demo store: data/{name} has {array.shape[0]} frames, "
                f"episode_ends needs {num_frames}"
            )
        if array.shape[0] != num_frames:
            array.resize((num_frames,) + array.shape[1:])


def _open_for_generation(path: str, env, attrs: dict, overwrite: bool) -> zarr.Group:
    """Creates the store, or reopens a matching one for resumption.

    Raises:
      FileExistsError: ``path`` holds something else, or a store made with other
        settings, and ``overwrite`` is False.
    """
    if os.path.exists(path):
        is_zarr = is_zarr_group(path)
        if overwrite:
            if not is_zarr and not (os.path.isdir(path) and not os.listdir(path)):
                raise FileExistsError(
                    f"{path} exists and is not a zarr store; refusing to delete it "
                    "even with overwrite"
                )
            shutil.rmtree(path)
            return _create_store(path, env, attrs)
        if not is_zarr:
            raise FileExistsError(f"{path} exists and is not a demo store; choose another path")
        root = zarr.open_group(path, mode="r+")
        stored = dict(root.attrs)
        different = [k for k in _RESUME_KEYS if stored.get(k) != attrs[k]]
        if different:
            details = ", ".join(f"{k}: stored {stored.get(k)!r} vs {attrs[k]!r}" for k in different)
            raise FileExistsError(
                f"{path} holds demos made with other settings ({details}); "
                "pass overwrite (--overwrite) to replace them or choose another path"
            )
        _truncate_to_commit(root)
        return root
    return _create_store(path, env, attrs)


def _append_episodes_meta(root: zarr.Group, meta: dict[str, np.ndarray]) -> None:
    for name in _META_DTYPES:
        if name != "episode_ends":
            root[f"meta/{name}"].append(meta[name].astype(_META_DTYPES[name]))


def _append_episode_ends(root: zarr.Group, ends: np.ndarray) -> None:
    root["meta/episode_ends"].append(ends.astype(np.int64))


def _commit(root: zarr.Group, counters: dict[str, int]) -> None:
    # One metadata write (attrs.update would write once per key).
    root.update_attributes(counters)


def _append_batch(root: zarr.Group, frames: dict[str, np.ndarray], meta: dict) -> None:
    """Writes one batch of kept episodes in the crash-safe order (module docstring)."""
    if len(meta["episode_ends"]) == 0:
        return
    for name, values in frames.items():
        root[f"data/{name}"].append(_to_storage(name, values))
    _append_episodes_meta(root, meta)
    _append_episode_ends(root, meta["episode_ends"])


def _select_episodes(
    result: dict, lengths: np.ndarray, keep: np.ndarray, first_attempt: int, frames_before: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Concatenates the kept episodes' frames and builds their meta rows."""
    per_step = _per_step_arrays(result["trajectory"])
    frames = {
        name: np.concatenate([values[i, : lengths[i]] for i in keep]) if keep.size else None
        for name, values in per_step.items()
    }
    meta = {
        "episode_seed": first_attempt + keep,
        "instruction": np.asarray(result["trajectory"]["info"]["instruction"])[keep, 0],
        "steps_to_success": np.asarray(result["steps_to_success"])[keep],
        "episode_ends": frames_before + np.cumsum(lengths[keep]),
    }
    return frames, meta


def generate_demos(
    env,
    out: str,
    num_episodes: int,
    *,
    seed: int = 0,
    batch: int = 16,
    overwrite: bool = False,
    settle_steps: int = 10,
    max_attempts: int | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Runs the env's scripted expert in batches and stores the successful episodes.

    Args:
      env: an envs_mjx env (with ``expert_plan``).
      out: path of the zarr store (a directory).
      num_episodes: successful episodes wanted in the store.
      seed: attempt ``i`` uses ``fold_in(jax.random.key(seed), i)``.
      batch: attempts rolled out together (vmap); part of the store's identity,
        since the results are bit-identical only for the same batch size.
      overwrite: replace an existing demo store (only a zarr store or an empty dir).
      settle_steps: frames kept after the first success (>= 1).
      max_attempts: stop after this many attempts even if short of num_episodes
        (default: 4 * num_episodes + batch).
      progress: show a tqdm bar.
      log: where to send the summary line (None: silent).

    Returns:
      Summary: ``num_episodes`` stored, ``attempts`` made, ``dropped`` failures,
      ``num_frames``, ``complete`` (whether num_episodes was reached), ``path``.
    """
    for name, value in (("num_episodes", num_episodes), ("batch", batch)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int; got {value!r}")
    if isinstance(settle_steps, bool) or not isinstance(settle_steps, int) or settle_steps < 1:
        raise ValueError(f"settle_steps must be an int >= 1; got {settle_steps!r}")
    if max_attempts is None:
        max_attempts = 4 * num_episodes + batch

    root = _open_for_generation(
        out, env, _generation_attrs(env, seed, batch, settle_steps), overwrite
    )
    attempts = int(root.attrs["attempts"])
    dropped = int(root.attrs["dropped"])
    stored = int(root.attrs["num_episodes"])
    frames_stored = int(root["meta/episode_ends"][stored - 1]) if stored else 0
    expert = expert_policy(env)
    seed_key = jax.random.key(seed)
    max_steps = env.max_episode_steps

    bar = tqdm(
        total=num_episodes, initial=min(stored, num_episodes), desc=f"demos {env.name}",
        unit="ep", disable=not progress,
    )  # fmt: skip
    try:
        while stored < num_episodes and attempts < max_attempts:
            keys = episode_keys(seed_key, batch, first=attempts)
            result = rollout_episodes(
                env, expert, None, keys, max_steps, max_steps, return_trajectory=True
            )
            result = jax.device_get(result)
            lengths = demo_lengths(result["steps_to_success"], settle_steps, max_steps)
            successful = np.flatnonzero(lengths > 0)
            keep = successful[: num_episodes - stored]
            frames, meta = _select_episodes(result, lengths, keep, attempts, frames_stored)
            _append_batch(root, frames, meta)
            attempts += batch
            dropped += batch - successful.size
            stored += keep.size
            frames_stored += int(lengths[keep].sum())
            _commit(root, {"attempts": attempts, "dropped": dropped, "num_episodes": stored})
            bar.update(keep.size)
            bar.set_postfix(attempts=attempts, dropped=dropped)
    finally:
        bar.close()

    summary = {
        "path": out,
        "num_episodes": stored,
        "attempts": attempts,
        "dropped": dropped,
        "num_frames": frames_stored,
        "complete": stored >= num_episodes,
    }
    if log is not None:
        rate = 100.0 * (attempts - dropped) / max(attempts, 1)
        log(
            f"{env.name}: stored {stored}/{num_episodes} episodes ({frames_stored} frames) "
            f"in {out}; {attempts} attempts, dropped {dropped} unsuccessful "
            f"({rate:.1f}% expert success)"
        )
    return summary


def read_demos(path: str, load: bool = True) -> dict[str, Any]:
    """Opens a demo store written by :func:`generate_demos`.

    Args:
      path: the store's directory.
      load: read every array into memory (numpy); otherwise return zarr arrays
        (lazy, sliceable like numpy).

    Returns:
      ``data``: name -> (T, ...) per-frame arrays; ``meta``: name -> (E,) arrays;
      ``attrs``: the root attributes; ``episode_slices``: E slices into the data
      arrays, one per episode; ``num_episodes``, ``num_frames``.

    Raises:
      FileNotFoundError: nothing at ``path``.
      ValueError: not a demo store of this project, or another format version.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"no demo store at {path}")
    try:
        root = zarr.open_group(path, mode="r")
    except (FileNotFoundError, ValueError, zarr.errors.BaseZarrError) as error:
        raise ValueError(f"{path} is not a zarr group: {error}") from error
    attrs = dict(root.attrs)
    if attrs.get("format") != FORMAT_NAME or "data" not in root or "meta" not in root:
        raise ValueError(f"{path} is not a {FORMAT_NAME} store (format={attrs.get('format')!r})")
    if attrs.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} has format_version {attrs.get('format_version')!r}; this reader "
            f"reads version {FORMAT_VERSION}"
        )
    meta = {name: array for name, array in root["meta"].arrays()}
    # The attribute counter is the commit record: rows past it belong to an
    # interrupted batch (zarr grows an array's shape before writing its rows).
    num_episodes = int(attrs.get("num_episodes", meta["episode_ends"].shape[0]))
    ends = np.asarray(meta["episode_ends"][:num_episodes], np.int64)
    num_frames = int(ends[-1]) if num_episodes else 0
    data = {name: array for name, array in root["data"].arrays()}
    if load:
        data = {name: array[:num_frames] for name, array in data.items()}
        meta = {name: array[:num_episodes] for name, array in meta.items()}
    starts = np.concatenate([np.zeros(1, np.int64), ends])[:-1]
    return {
        "data": data,
        "meta": meta,
        "attrs": attrs,
        "episode_slices": [slice(int(s), int(e)) for s, e in zip(starts, ends, strict=True)],
        "num_episodes": num_episodes,
        "num_frames": num_frames,
    }
