"""Damaged or mismatched inputs are refused by name, or recovered from with a warning.

Stores (missing chunk files, arrays of the wrong length, unreadable metadata),
run directories (a store changed under a resumed run, a log line or a JSON file
cut short, a damaged checkpoint beside an intact one) and non-finite policy
inputs. Training runs are the tiny config of test_train.py, in this process:
the first compiles, the others reuse its compiled functions
(``train.compiled_functions``), so each costs a few steps.
"""

from __future__ import annotations

import errno
import glob
import json
import os
import shutil
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zarr

sys.path.insert(0, os.path.dirname(__file__))
from test_train import flat_params, tiny_config, zeros_batch  # noqa: E402

from ppi_jax import checkpoint, data, errors, train  # noqa: E402
from ppi_jax import policy as policy_lib  # noqa: E402

STEPS, EVERY, CRASH_AT = 6, 2, 5  # checkpoints 2, 4, 6; the crashed run dies after step 5
T_EP, N_PTS = 16, 48


class Crash(RuntimeError):
    pass


def _evaluate(policy, params, step):
    """A stand-in closed-loop evaluation: the first checkpoint is the best by success,
    so it is kept beside the latest one."""
    del policy, params
    return {"success_rate": 1.0 if step == EVERY else 0.0}


def run_config(store: str):
    c = tiny_config(store)
    c.train.update(num_steps=STEPS, checkpoint_every=EVERY, eval_every=EVERY, log_every=1,
                   val_batches=1)  # fmt: skip
    return c


def train_run(workdir: str, store: str, crash_at: int = 0) -> dict:
    def callback(step, record):
        if step == crash_at and record["split"] == "train":
            raise Crash(f"crash after step {step}")

    return train.train_and_evaluate(
        run_config(store), workdir, callback=callback, evaluate=_evaluate
    )


def saved_steps(workdir: str) -> list[int]:
    directory = checkpoint.checkpoint_dir(workdir)
    return sorted(int(d) for d in os.listdir(directory) if d.isdigit())


def latest_raw_params(workdir: str) -> dict[str, np.ndarray]:
    return flat_params(policy_lib.load_policy(workdir, which="latest", ema=False)[1])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("store") / "store.zarr")
    data.write_synthetic_store(path, num_episodes=5, episode_len=T_EP, num_points=N_PTS, seed=1)
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory, store):
    """An uninterrupted run: its records and final raw weights."""
    workdir = str(tmp_path_factory.mktemp("reference") / "run")
    train_run(workdir, store)
    return train.read_metrics(workdir), latest_raw_params(workdir)


@pytest.fixture(scope="module")
def crashed(tmp_path_factory, store):
    """A run that crashed after logging step 5, with checkpoints 2 and 4 kept."""
    workdir = str(tmp_path_factory.mktemp("crashed") / "run")
    with pytest.raises(Crash):
        train_run(workdir, store, crash_at=CRASH_AT)
    assert saved_steps(workdir) == [2, 4]
    return workdir


@pytest.fixture
def run_copy(crashed, tmp_path):
    """A private copy of the crashed run to damage."""
    workdir = str(tmp_path / "run")
    shutil.copytree(crashed, workdir)
    return workdir


def assert_finished_like(workdir, reference):
    ref_records, ref_params = reference
    records = train.read_metrics(workdir)
    assert [(r["step"], r["split"]) for r in records] == [
        (r["step"], r["split"]) for r in ref_records
    ]
    losses = {r["step"]: r["loss"] for r in records if r["split"] == "train"}
    ref_losses = {r["step"]: r["loss"] for r in ref_records if r["split"] == "train"}
    assert losses == ref_losses  # resumed bit-identically
    params = latest_raw_params(workdir)
    for key, value in ref_params.items():
        np.testing.assert_array_equal(params[key], value, err_msg=key)


def truncate(path: str, size: int | None = None) -> None:
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2 if size is None else size)


def damage_checkpoint(workdir: str, step: int, how: str) -> None:
    """Truncates the data files or the manifest of a step's weights, or empties its progress."""
    base = os.path.join(checkpoint.checkpoint_dir(workdir), str(step))
    if how == "data file":
        files = [f for item in ("params", "ema_params", "opt_state")
                 for f in glob.glob(os.path.join(base, item, "d", "*"))]  # fmt: skip
    elif how == "manifest":
        files = glob.glob(os.path.join(base, "*", "manifest.ocdbt"))
    else:
        files = [os.path.join(base, "progress", "metadata")]
    assert files, how
    for f in files:
        truncate(f, 0 if how == "progress" else None)


# ------------------------------------------------------------------------ stores
def _store(tmp_path, name="s.zarr", **kwargs):
    path = str(tmp_path / name)
    data.write_synthetic_store(path, num_episodes=4, episode_len=T_EP, num_points=N_PTS, **kwargs)
    return path


def _rechunk(path: str, name: str, rows: int) -> None:
    """Rewrites ``data/<name>`` with chunks of ``rows`` frames."""
    group = zarr.open_group(path, mode="r+")["data"]
    values = np.asarray(group[name][:])
    del group[name]
    group.create_array(name, data=values, chunks=(rows,) + values.shape[1:])


def test_a_missing_chunk_file_is_refused_not_read_as_zeros(tmp_path):
    path = _store(tmp_path)
    _rechunk(path, "points", T_EP)  # one chunk per episode
    before = data.read_store(path)["data"]["points"]
    os.remove(os.path.join(path, "data", "points", "1.0.0"))
    expected = r"s\.zarr.*data/points lacks chunk file\(s\) 1\.0\.0 within its 64 committed rows"
    with pytest.raises(errors.StoreError, match=expected):
        data.read_store(path)
    with pytest.raises(errors.StoreError, match="data/points lacks"):
        data.load_dataset(path, tiny_config(path).model, tiny_config(path).data, 0)
    assert np.all(before[T_EP : 2 * T_EP] != 0)  # what zarr would have replaced by zeros


def test_a_missing_episode_ends_chunk_is_refused(tmp_path):
    path = _store(tmp_path)
    os.remove(os.path.join(path, "meta", "episode_ends", "0"))
    with pytest.raises(errors.StoreError, match="meta/episode_ends lacks chunk file"):
        data.read_store(path)


def test_arrays_that_hold_only_zeros_may_have_no_chunk_files(tmp_path):
    # zarr writes no chunk that holds only the fill value: joint_pos is all zeros here.
    path = _store(tmp_path)
    assert not os.path.exists(os.path.join(path, "data", "joint_pos", "c"))
    assert data.read_store(path)["arrays"]["data/joint_pos"]["frame_shape"] == [18]


@pytest.mark.parametrize("name", ["data/joint_pos", "meta/instruction"])
def test_every_array_must_cover_the_committed_rows(tmp_path, name):
    path = _store(tmp_path)
    array = zarr.open_group(path, mode="r+")[name]
    array.resize((array.shape[0] - 1,) + array.shape[1:])
    need = 4 * T_EP if name.startswith("data") else 4
    with pytest.raises(errors.StoreError, match=rf"{name} has {need - 1} \w+, .* {need}"):
        data.read_store(path)


@pytest.mark.parametrize(
    "name, damage",
    [(".zgroup", "truncated"), (".zgroup", "zarr_format 4"), (".zattrs", "truncated")],
)
def test_unreadable_root_metadata_names_the_store(tmp_path, name, damage):
    path = _store(tmp_path)
    meta = os.path.join(path, name)
    if damage == "zarr_format 4":
        with open(meta) as f:
            text = f.read().replace('"zarr_format": 2', '"zarr_format": 4')
        with open(meta, "w") as f:
            f.write(text)
    else:
        truncate(meta)
    for read in (data.inspect_store, data.read_store):
        with pytest.raises(errors.StoreError, match=rf"{path}: not a readable zarr store"):
            read(path)


def test_a_format_3_store_reads_like_its_format_2_copy(tmp_path):
    """Stores are written in zarr format 2; those of format 3 (zarr.json) read the same."""
    paths = {}
    for fmt in (2, 3):
        paths[fmt] = str(tmp_path / f"v{fmt}.zarr")
        data.write_synthetic_store(paths[fmt], num_episodes=3, episode_len=T_EP, zarr_format=fmt)
    assert os.path.isfile(os.path.join(paths[2], ".zgroup"))
    assert os.path.isfile(os.path.join(paths[3], "zarr.json"))
    stores = {fmt: data.read_store(path) for fmt, path in paths.items()}
    assert data.store_identity(stores[2]) == data.store_identity(stores[3])
    for group in ("data", "meta"):
        assert sorted(stores[2][group]) == sorted(stores[3][group])
        for key, values in stores[2][group].items():
            other = stores[3][group][key]
            assert values.dtype == other.dtype, key
            np.testing.assert_array_equal(values, other, err_msg=key)


def test_store_identity_tells_an_extended_store_apart(tmp_path):
    a = data.store_identity(data.read_store(_store(tmp_path, "a.zarr")))
    b = data.store_identity(data.read_store(_store(tmp_path, "b.zarr")))
    assert a == b  # the same content at another path
    path = str(tmp_path / "c.zarr")
    data.write_synthetic_store(path, num_episodes=6, episode_len=T_EP, num_points=N_PTS)
    c = data.store_identity(data.read_store(path))
    assert (c["num_episodes"], a["num_episodes"]) == (6, 4)
    assert c["episode_ends_sha256"] != a["episode_ends_sha256"]


# --------------------------------------------------------------- run directories
def test_resume_refuses_a_store_that_changed(run_copy, store):
    before = train.read_metrics(run_copy)
    aside = store + ".orig"
    os.rename(store, aside)
    try:  # the same store extended by one episode, as generate_demos --episodes 6 would
        data.write_synthetic_store(store, num_episodes=6, episode_len=T_EP, num_points=N_PTS,
                                   seed=1)  # fmt: skip
        with pytest.raises(errors.RunDirError) as error:
            train_run(run_copy, store)
    finally:
        shutil.rmtree(store)
        os.rename(aside, store)
    message = str(error.value)
    assert "changed: num_episodes 5 -> 6, num_frames 80 -> 96, episode_ends, attrs" in message
    assert "new --workdir" in message and "regenerate the store" in message
    assert train.read_metrics(run_copy) == before  # nothing trained


def test_resume_records_the_store_of_a_run_directory_without_one(run_copy, store, reference):
    os.remove(os.path.join(run_copy, train.STORE_RECORD))
    summary = train_run(run_copy, store)
    assert summary["start_step"] == 4 and summary["step"] == STEPS
    with open(os.path.join(run_copy, train.STORE_RECORD)) as f:
        record = json.load(f)
    assert record["num_episodes"] == 5 and record["path"] == os.path.abspath(store)
    assert_finished_like(run_copy, reference)


def test_a_full_disk_leaves_a_half_line_that_the_rerun_drops(run_copy, store, reference,
                                                             monkeypatch):  # fmt: skip
    def disk_full(path, record):
        with open(path, "a") as f:
            f.write(json.dumps(record, sort_keys=True)[:25])
        raise OSError(errno.ENOSPC, "No space left on device", path)

    monkeypatch.setattr(train, "_append_jsonl", disk_full)
    with pytest.raises(OSError, match="No space left"):
        train_run(run_copy, store)
    monkeypatch.undo()
    with open(os.path.join(run_copy, "metrics.jsonl")) as f:
        assert not f.read().endswith("\n")  # the half line
    assert saved_steps(run_copy) == [2, 4]
    with pytest.warns(UserWarning, match=r"metrics.jsonl: dropping its last line"):
        summary = train_run(run_copy, store)
    assert summary["start_step"] == 4
    assert_finished_like(run_copy, reference)


def test_a_cut_last_log_line_is_dropped_on_resume(run_copy, store, reference):
    path = os.path.join(run_copy, "metrics.jsonl")
    with open(path) as f:
        text = f.read()
    with open(path, "w") as f:
        f.write(text[: len(text) - 30])
    with pytest.warns(UserWarning, match="dropping its last line"):
        records = train.read_metrics(run_copy)
    assert len(records) == len(text.splitlines()) - 1
    with pytest.warns(UserWarning, match="dropping its last line"):
        summary = train_run(run_copy, store)
    assert summary["start_step"] == 4
    assert_finished_like(run_copy, reference)


def test_a_damaged_log_line_before_the_last_is_named(run_copy):
    path = os.path.join(run_copy, "metrics.jsonl")
    with open(path) as f:
        lines = f.readlines()
    lines[1] = lines[1][:10] + "\n"
    with open(path, "w") as f:
        f.writelines(lines)
    with pytest.raises(errors.RunDirError, match=r"metrics.jsonl: line 2 is not a JSON record"):
        train.read_metrics(run_copy)


def test_a_truncated_config_json_is_named(run_copy, store):
    truncate(os.path.join(run_copy, "config.json"))
    with pytest.raises(errors.RunDirError, match=r"run/config.json: the run's config is not "
                                                 r"valid JSON"):  # fmt: skip
        train_run(run_copy, store)


def test_a_truncated_policy_spec_is_named(run_copy):
    truncate(os.path.join(run_copy, "model_config.json"))
    with pytest.raises(errors.RunDirError, match=r"model_config.json: the policy's model config"):
        policy_lib.load_policy(run_copy)


def test_run_directory_json_is_written_atomically(run_copy, monkeypatch):
    """A write that fails half-way (a full disk) leaves the previous file whole."""
    path = os.path.join(run_copy, "model_config.json")
    with open(path) as f:
        before = f.read()

    def dump_half(value, f, **kwargs):
        f.write(json.dumps(value, **kwargs)[:40])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(errors.json, "dump", dump_half)
    cfg, nrm = policy_lib.load_policy_spec(run_copy)
    with pytest.raises(OSError, match="No space left"):
        policy_lib.save_policy_spec(run_copy, cfg, nrm)
    with open(path) as f:
        assert f.read() == before
    assert not [n for n in os.listdir(run_copy) if ".tmp" in n]


# ------------------------------------------------------------------ checkpoints
@pytest.mark.parametrize("how", ["data file", "progress"])
def test_resume_falls_back_to_the_newest_checkpoint_that_restores(run_copy, store, reference,
                                                                  how):  # fmt: skip
    damage_checkpoint(run_copy, 4, how)
    with pytest.warns(UserWarning, match=r"checkpoint step 4 does not restore .*using step 2"):
        summary = train_run(run_copy, store)
    assert summary["start_step"] == 2 and summary["step"] == STEPS
    assert os.path.isdir(os.path.join(run_copy, checkpoint.UNREADABLE_DIR, "4"))
    assert_finished_like(run_copy, reference)


@pytest.mark.parametrize("how", ["data file", "manifest"])
def test_load_policy_falls_back_to_the_newest_checkpoint_that_restores(run_copy, how):
    _, step2 = policy_lib.load_policy(run_copy, which=2)
    damage_checkpoint(run_copy, 4, how)
    with pytest.warns(UserWarning, match=r"checkpoint step 4 does not restore .*using step 2"):
        _, params = policy_lib.load_policy(run_copy, which="latest")
    for key, value in flat_params(step2).items():
        np.testing.assert_array_equal(flat_params(params)[key], value, err_msg=key)
    with pytest.raises(errors.RunDirError, match="step 4 does not restore"):
        policy_lib.load_policy(run_copy, which=4)  # an explicit step is not swapped


def test_best_success_skips_a_step_whose_progress_does_not_read(run_copy):
    damage_checkpoint(run_copy, 2, "progress")  # step 2 rated 1.0, step 4 0.0
    manager = checkpoint.make_manager(run_copy, read_only=True)
    try:
        with pytest.warns(UserWarning, match="progress of checkpoint step 2 does not read"):
            assert checkpoint.resolve_step(manager, "best_success") == 4
    finally:
        manager.close()


def test_a_run_directory_without_checkpoints_is_named(tmp_path):
    with pytest.raises(errors.MissingRunError, match="no checkpoints"):
        checkpoint.restore_params(str(tmp_path), {}, which="latest")


# --------------------------------------------------------------------- configs
def test_zero_points_is_refused_as_the_size_it_is():
    cfg = tiny_config("x.zarr")
    cfg.model.num_points = 0
    with pytest.raises(errors.ConfigError, match=r"config.model.num_points=0 must be >= 1"):
        train.validate_config(cfg)


def test_unbatched_points_get_the_batched_shape_they_need():
    cfg = tiny_config("x.zarr").model
    obs = zeros_batch(cfg, 1, with_targets=False)
    obs["points"] = obs["points"][0]
    with pytest.raises(ValueError, match=r"points: expected \(B, 32, 3\), batch first, got "
                                         r"\(32, 3\).*points\[None\]"):  # fmt: skip
        policy_lib.check_batch(cfg, obs, with_targets=False)


def test_error_types_are_value_errors_and_keep_their_old_bases():
    assert issubclass(errors.MissingStoreError, FileNotFoundError)
    assert issubclass(errors.MissingRunError, FileNotFoundError)
    assert issubclass(errors.DivergedError, FloatingPointError)
    for kind in (errors.ConfigError, errors.StoreError, errors.RunDirError, errors.DivergedError):
        assert issubclass(kind, errors.UserError) and issubclass(kind, ValueError)


# ------------------------------------------------------------ non-finite inputs
@pytest.fixture(scope="module")
def sampler():
    cfg = tiny_config("x.zarr").model
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    obs = policy_lib.example_batch(cfg, 2, jax.random.PRNGKey(1), with_targets=False)
    params = jax.jit(pol.init)(jax.random.PRNGKey(0), obs)
    sample = jax.jit(pol.sample)
    return pol, params, obs, sample


@pytest.mark.parametrize("name, value", [("points", np.nan), ("proprio", np.inf),
                                         ("query_points", np.nan)])  # fmt: skip
def test_non_finite_inputs_are_named_eagerly_and_flagged_under_jit(sampler, name, value):
    pol, params, obs, sample = sampler
    bad = dict(obs)
    bad[name] = jnp.asarray(obs[name]).at[1, 0, 0].set(value)
    with pytest.raises(ValueError, match=rf"non-finite values \(NaN or inf\) in \['{name}'\] "
                                         r"\(batch rows \[1\]\)"):  # fmt: skip
        pol.sample(params, bad, jax.random.PRNGKey(2))
    out = sample(params, bad, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(out["inputs_finite"], [True, False])
    good = sample(params, obs, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(good["inputs_finite"], [True, True])
    assert np.all(np.isfinite(good["actions"]))
