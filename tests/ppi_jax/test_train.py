"""ppi_jax.train / checkpoint: loss goes down, 2-device data parallel equals 1 device,
a run killed with SIGKILL resumes to the uninterrupted result, bad configs fail fast,
load_policy round-trips.

Training runs happen in subprocesses (this file is also their entry point, see
``worker``) so the device count can be forced and a process can really be
killed. They share a persistent compilation cache (the runs are tiny, so
compile time is what costs) and use the ``continuous`` variant, the cheapest to
compile; the full variant goes end to end in tests/experiments/test_train_smoke.py.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppi_jax import checkpoint, data, presets, train
from ppi_jax import policy as policy_lib

NUM_STEPS = 12
CHECKPOINT_EVERY = 4
KILL_AT = 6  # the killed run dies after logging step 6; its last checkpoint is step 4


def tiny_config(store: str):
    """The tiny preset (a model small enough to compile fast) with a short training run."""
    c = train.default_config()
    c.model = presets.model_config("tiny", "continuous")
    c.data.path = store
    c.train.update(
        batch_size=4, num_steps=NUM_STEPS, learning_rate=3e-3, warmup_steps=2, log_every=2,
        checkpoint_every=CHECKPOINT_EVERY, val_batches=2, progress=False,
    )  # fmt: skip
    return c


def zeros_batch(cfg, batch_size: int, with_targets: bool) -> dict[str, np.ndarray]:
    """Zeros of the shapes the policy expects (host arrays: nothing to compile)."""
    shapes = policy_lib.expected_shapes(cfg, batch_size, with_targets)
    return {k: np.zeros(shape, np.float32) for k, shape in shapes.items()}


def flat_params(tree) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


# ------------------------------------------------------------------ the subprocess
def worker(store: str, workdir: str, out: str, kill_at: int, validate: bool) -> None:
    """Trains the tiny config; optionally SIGKILLs itself after logging ``kill_at``.

    ``validate=False`` skips the validation loss (it does not change training;
    the run then compiles one program less).
    """

    def callback(step, record):
        if step == kill_at and record["split"] == "train":
            # Make sure the previous checkpoint has committed, then die hard.
            committed = os.path.join(checkpoint.checkpoint_dir(workdir), str(step - 2))
            deadline = time.time() + 30
            while not os.path.exists(committed) and time.time() < deadline:
                time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGKILL)

    config = tiny_config(store)
    if not validate:
        config.train.val_batches = 0
    summary = train.train_and_evaluate(config, workdir, callback=callback)
    _, raw = policy_lib.load_policy(workdir, which="latest", ema=False)
    _, ema = policy_lib.load_policy(workdir, which="latest", ema=True)
    arrays = {f"raw{k}": v for k, v in flat_params(raw).items()}
    arrays.update({f"ema{k}": v for k, v in flat_params(ema).items()})
    np.savez(out + ".npz", **arrays)
    with open(out + ".json", "w") as f:
        json.dump(summary, f)


def _spawn(tmp, name: str, store: str, devices: int = 1, kill_at: int = 0, validate=True):
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        JAX_COMPILATION_CACHE_DIR=str(tmp / "jax_cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    args = [sys.executable, __file__, store, str(tmp / name), str(tmp / name), str(kill_at),
            str(int(validate))]  # fmt: skip
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _finish(proc, timeout: float = 300) -> tuple[int, str]:
    """The run's exit code and log; a run past ``timeout`` is killed, not left running."""
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"training run still running after {timeout} s:\n"
                    f"{out.decode(errors='replace')[-4000:]}")  # fmt: skip
    return proc.returncode, out.decode(errors="replace")


def _load(tmp, name: str):
    with open(tmp / f"{name}.json") as f:
        summary = json.load(f)
    with np.load(tmp / f"{name}.npz") as z:
        params = {k: z[k] for k in z.files}
    return summary, params, train.read_metrics(str(tmp / name))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """reference (1 device), data-parallel (2 devices), killed + resumed (1 device)."""
    tmp = tmp_path_factory.mktemp("runs")
    store = str(tmp / "store.zarr")
    data.write_synthetic_store(store, num_episodes=5, episode_len=16, num_points=48, seed=1)
    reference = _spawn(tmp, "reference", store)
    parallel = _spawn(tmp, "parallel", store, devices=2, validate=False)
    try:
        for name, proc in (("reference", reference), ("parallel", parallel)):
            code, log = _finish(proc)
            assert code == 0, f"{name} run failed:\n{log[-4000:]}"
    finally:
        for proc in (reference, parallel):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    killed = _spawn(tmp, "resumed", store, kill_at=KILL_AT)
    code, log = _finish(killed)
    assert code == -signal.SIGKILL, f"the run was not killed (rc {code}):\n{log[-4000:]}"
    assert not os.path.exists(tmp / "resumed.json")
    code, log = _finish(_spawn(tmp, "resumed", store))
    assert code == 0, f"resumed run failed:\n{log[-4000:]}"
    return tmp


def _train_losses(metrics) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in metrics if r["split"] == "train"}


def test_training_reduces_the_loss(runs):
    _, _, metrics = _load(runs, "reference")
    losses = _train_losses(metrics)
    assert sorted(losses) == list(range(2, NUM_STEPS + 1, 2))
    first, last = losses[2], np.mean([losses[NUM_STEPS - 2], losses[NUM_STEPS]])
    assert last < 0.8 * first, losses
    for r in metrics:
        if r["split"] == "train":
            assert np.isfinite(r["grad_norm"]) and r["grad_norm"] > 0
            assert r["lr"] > 0 and r["param_norm"] > 0 and r["update_norm"] > 0
            assert 0 <= r["data_wait_fraction"] <= 1
            # The continuous-only variant trains its action terms and no interface stage.
            assert "action_pos" in r and "pointflow" not in r and "keypose_pos" not in r
    vals = [r["step"] for r in metrics if r["split"] == "val"]
    assert vals == [4, 8, 12]


def test_two_devices_match_one_device(runs):
    """Same batches, same math: equal up to float reduction order.

    The first log interval (steps 1-2) agrees to float precision; after that
    Adam amplifies the reordering noise of near-zero gradients, so the final
    parameters are compared by their global relative difference.
    """
    ref_summary, ref, ref_metrics = _load(runs, "reference")
    par_summary, par, par_metrics = _load(runs, "parallel")
    assert ref_summary["num_devices"] == 1 and par_summary["num_devices"] == 2
    first_ref, first_par = ref_metrics[0], par_metrics[0]
    assert first_ref["step"] == first_par["step"] == 2
    for name in ("loss", "grad_norm", "update_norm", "action_pos", "action_rot"):
        np.testing.assert_allclose(first_par[name], first_ref[name], rtol=2e-5, err_msg=name)
    a, b = _train_losses(ref_metrics), _train_losses(par_metrics)
    assert sorted(a) == sorted(b)
    np.testing.assert_allclose([b[s] for s in sorted(a)], [a[s] for s in sorted(a)], rtol=1e-3)
    assert ref.keys() == par.keys()
    diff = np.sqrt(sum(np.sum((par[k] - ref[k]) ** 2) for k in ref))
    norm = np.sqrt(sum(np.sum(ref[k] ** 2) for k in ref))
    assert diff / norm < 2e-3, diff / norm


def test_killed_run_resumes_to_the_uninterrupted_result(runs):
    ref_summary, ref, ref_metrics = _load(runs, "reference")
    res_summary, res, res_metrics = _load(runs, "resumed")
    assert res_summary["start_step"] == KILL_AT - 2  # resumed from the last checkpoint
    assert res_summary["step"] == ref_summary["step"] == NUM_STEPS
    for k in ref:
        np.testing.assert_allclose(res[k], ref[k], rtol=1e-6, atol=1e-7, err_msg=k)
    # The log has one record per step: the lines the killed run wrote after its
    # checkpoint were dropped, and the losses continue exactly.
    assert [(r["step"], r["split"]) for r in res_metrics] == [
        (r["step"], r["split"]) for r in ref_metrics
    ]
    a, b = _train_losses(ref_metrics), _train_losses(res_metrics)
    np.testing.assert_allclose([b[s] for s in sorted(a)], [a[s] for s in sorted(a)], rtol=1e-6)


def test_checkpoints_keep_latest_and_best(runs):
    _, _, metrics = _load(runs, "reference")
    val = {r["step"]: r["val_loss"] for r in metrics if r["split"] == "val"}
    best = min(val, key=val.get)
    directory = checkpoint.checkpoint_dir(str(runs / "reference"))
    kept = sorted(int(d) for d in os.listdir(directory) if d.isdigit())
    assert kept == sorted({best, NUM_STEPS})
    manager = checkpoint.make_manager(str(runs / "reference"), read_only=True)
    assert checkpoint.resolve_step(manager, "best") == best
    assert checkpoint.resolve_step(manager, "latest") == NUM_STEPS
    with pytest.raises(ValueError, match="no checkpoint at step 3"):
        checkpoint.resolve_step(manager, 3)
    manager.close()
    for name in ("config.json", "model_config.json", "normalizer.json"):
        assert os.path.exists(runs / "reference" / name)


def test_val_loss_tool_reproduces_the_logged_validation_loss(runs, tmp_path):
    from experiments import val_loss

    _, _, metrics = _load(runs, "reference")
    logged = [r for r in metrics if r["split"] == "val"][-1]
    workdirs = [str(runs / "reference"), str(runs / "resumed")]
    result = val_loss.val_losses(workdirs, split_seed=0, noise_seeds=[0, 1], which="latest")
    ref, resumed = result["runs"]
    assert ref["step"] == logged["step"] == NUM_STEPS
    assert ref["losses"][0]["val_loss"] == pytest.approx(logged["val_loss"], rel=1e-5)
    # Another noise key is another estimate of the same weights.
    assert ref["losses"][1]["val_loss"] != pytest.approx(logged["val_loss"], rel=1e-5)
    # The resumed run ends at the reference's weights: one estimator, one loss.
    for seed in (0, 1):
        assert resumed["losses"][seed]["val_loss"] == pytest.approx(
            ref["losses"][seed]["val_loss"], rel=1e-5
        )
    other = tmp_path / "other"
    shutil.copytree(runs / "reference", other)
    config = json.loads((other / "config.json").read_text())
    config["data"]["val_fraction"] = 0.5
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="val_fraction"):
        val_loss.val_losses([workdirs[0], str(other)])


def test_changed_config_does_not_resume_silently(runs):
    cfg = tiny_config(str(runs / "store.zarr"))
    cfg.train.learning_rate = 1e-2
    with pytest.raises(ValueError, match=r"different config \(changed: \['train.learning_rate'\]"):
        train.write_config(str(runs / "reference"), cfg)


# --------------------------------------------------------------- in-process checks
def test_ema_decay_is_the_diffusers_rule():
    steps = np.array([0, 1, 10, 1000, 10**8])
    got = np.asarray(train.ema_decay(steps, 0.75, 0.9999))
    expected = np.minimum(0.9999, 1 - (1.0 + steps) ** -0.75)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    assert got[0] == 0.0 and got[-1] == np.float32(0.9999)


def test_learning_rate_warms_up_then_decays_to_the_floor():
    t = train.default_config().train
    t.update(learning_rate=1e-4, warmup_steps=10, num_steps=110, end_lr_fraction=0.1)
    lr = train.learning_rate_schedule(t)
    np.testing.assert_allclose(lr(0), 0.0)
    np.testing.assert_allclose(lr(5), 0.5e-4, rtol=1e-5)
    np.testing.assert_allclose(lr(10), 1e-4, rtol=1e-5)
    # Half-way through the cosine: floor + (peak - floor) / 2.
    np.testing.assert_allclose(lr(60), 1e-5 + 0.5 * 9e-5, rtol=1e-4)
    np.testing.assert_allclose(lr(110), 1e-5, rtol=1e-4)


def test_ema_step_formula_in_the_train_step():
    """One step of make_train_step on a quadratic: AdamW update and EMA by hand."""
    t = train.default_config().train
    t.update(learning_rate=0.1, warmup_steps=0, num_steps=10, weight_decay=0.0)
    tx = train.make_optimizer(t)

    def loss_fn(params, batch, key):
        del key
        loss = jnp.sum((params["w"] - batch["target"]) ** 2)
        return loss, {"loss": loss}

    step = jax.jit(train.make_train_step(loss_fn, tx, t, jax.random.PRNGKey(0)))
    params = {"w": jnp.array([1.0, -2.0])}
    state = train.TrainState(jnp.int32(0), params, params, tx.init(params))
    batch = {"target": jnp.zeros(2)}
    state, m1 = step(state, batch)
    # Adam's first step moves each weight by lr * sign(grad) (bias-corrected).
    np.testing.assert_allclose(state.params["w"], [0.9, -1.9], rtol=1e-5)
    np.testing.assert_allclose(state.ema_params["w"], state.params["w"])  # decay 0
    np.testing.assert_allclose(m1["grad_norm"], np.linalg.norm([2.0, -4.0]), rtol=1e-6)
    np.testing.assert_allclose(m1["update_norm"], 0.1 * np.sqrt(2), rtol=1e-4)
    ema_before = np.asarray(state.ema_params["w"])
    state, m2 = step(state, batch)
    d = 1 - 2.0**-0.75  # the second update: k = 1
    expected = d * ema_before + (1 - d) * np.asarray(state.params["w"])
    np.testing.assert_allclose(state.ema_params["w"], expected, rtol=1e-6)
    assert int(state.step) == 2 and float(m2["ema_decay"]) == pytest.approx(d)


def test_proprio_noise_reaches_the_loss_only_through_the_positions():
    """The train step's loss sees proprio xyz moved by ~N(0, std^2), everything else as given;
    std 0 feeds the batch unchanged (same loss key too: runs without noise are as before)."""
    seen = {}

    def loss_fn(params, batch, key):
        seen["proprio"], seen["key"] = batch["proprio"], key
        loss = jnp.sum(params["w"] ** 2) + 0.0 * jnp.sum(batch["proprio"])
        return loss, {"loss": loss}

    params = {"w": jnp.ones(2)}
    batch = {"proprio": jnp.tile(jnp.arange(8.0), (512, 2, 1))}
    out = {}
    for std in (0.0, 0.02):
        t = train.default_config().train
        t.update(warmup_steps=0, num_steps=10, proprio_noise=std)
        tx = train.make_optimizer(t)
        state = train.TrainState(jnp.int32(0), params, params, tx.init(params))
        step = train.make_train_step(loss_fn, tx, t, jax.random.PRNGKey(0))
        jax.block_until_ready(step(state, batch))  # unjitted: `seen` holds concrete arrays
        out[std] = (np.asarray(seen["proprio"]), np.asarray(jax.random.key_data(seen["key"])))
    np.testing.assert_array_equal(out[0.0][0], batch["proprio"])
    np.testing.assert_array_equal(out[0.0][1], out[0.02][1])  # same loss key
    delta = out[0.02][0] - np.asarray(batch["proprio"])
    assert np.all(delta[..., 3:] == 0)  # quaternion and openness exact
    assert abs(delta[..., :3].std() - 0.02) < 0.002 and abs(delta[..., :3].mean()) < 0.002


def test_perturb_proprio_refuses_a_negative_std():
    from ppi_jax import augment

    with pytest.raises(ValueError, match=">= 0"):
        augment.perturb_proprio({"proprio": jnp.zeros((1, 2, 8))}, jax.random.PRNGKey(0), -0.1)


def _scene_batch(b=64, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)  # noqa: E731
    return {"points": f(b, 10, 3), "features": f(b, 10, 3), "query_points": f(b, 4, 3),
            "proprio": f(b, 2, 8), "keyposes": f(b, 2, 3, 8), "actions": f(b, 2, 5, 8),
            "pointflow": f(b, 3, 4, 3), "lang": f(b, 2)}  # fmt: skip


def test_translate_scene_moves_every_position_of_a_sample_by_one_horizontal_offset():
    from ppi_jax import augment

    batch = _scene_batch()
    moved = augment.translate_scene(batch, jax.random.PRNGKey(1), 0.05)
    offset = np.asarray(moved["points"] - batch["points"])[:, 0]  # (B, 3) of the first point
    assert np.all(offset[:, 2] == 0) and np.all(np.abs(offset[:, :2]) <= 0.05)
    assert offset[:, :2].std() > 0.02  # uniform in +-5 cm: std 2.9 cm, one per sample
    for name in ("points", "query_points", "pointflow", "proprio", "keyposes", "actions"):
        delta = np.asarray(moved[name] - batch[name])
        expected = offset.reshape((64,) + (1,) * (delta.ndim - 2) + (3,))
        np.testing.assert_allclose(delta[..., :3], np.broadcast_to(expected, delta[..., :3].shape),
                                   atol=1e-6, err_msg=name)  # fmt: skip
        assert np.all(delta[..., 3:] == 0), name  # quaternions, openness
    # the geometry within a sample is unchanged: the target relative to the scene
    rel = lambda b: np.asarray(b["keyposes"][:, :, 0, :3] - b["points"][:, :1])  # noqa: E731
    np.testing.assert_allclose(rel(moved), rel(batch), atol=1e-6)
    np.testing.assert_array_equal(moved["features"], batch["features"])
    assert augment.translate_scene(batch, jax.random.PRNGKey(1), 0.0) is batch
    with pytest.raises(ValueError, match=">= 0"):
        augment.translate_scene(batch, jax.random.PRNGKey(1), -0.01)


def test_the_train_step_translates_with_its_own_key_and_keeps_the_loss_key():
    seen = {}

    def loss_fn(params, batch, key):
        seen["batch"], seen["key"] = batch, key
        loss = jnp.sum(params["w"] ** 2) + 0.0 * jnp.sum(batch["points"])
        return loss, {"loss": loss}

    params, batch, out = {"w": jnp.ones(2)}, _scene_batch(), {}
    for shift in (0.0, 0.05):
        t = train.default_config().train
        t.update(warmup_steps=0, num_steps=10, translate_max=shift, proprio_noise=0.02)
        tx = train.make_optimizer(t)
        state = train.TrainState(jnp.int32(0), params, params, tx.init(params))
        step = train.make_train_step(loss_fn, tx, t, jax.random.PRNGKey(0))
        jax.block_until_ready(step(state, batch))
        out[shift] = {k: np.asarray(v) for k, v in seen["batch"].items()}
        out[shift]["key"] = np.asarray(jax.random.key_data(seen["key"]))
    np.testing.assert_array_equal(out[0.0]["key"], out[0.05]["key"])
    np.testing.assert_array_equal(out[0.0]["points"], batch["points"])
    moved = out[0.05]["points"] - out[0.0]["points"]
    assert np.abs(moved).max() > 0.01 and np.abs(moved).max() <= 0.05 + 1e-6
    # the proprio noise draws what it drew without the translation, then moves with it
    np.testing.assert_allclose(out[0.05]["proprio"][:, :, :3] - out[0.0]["proprio"][:, :, :3],
                               moved[:, :2, :], atol=1e-6)  # fmt: skip


def _config_with(store="x.zarr", **edits):
    c = tiny_config(store)
    for dotted, value in edits.items():
        section, key = dotted.split("__")
        c[section][key] = value
    return c


@pytest.mark.parametrize(
    "edits, message",
    [
        ({"train__batch_size": 0}, r"train.batch_size=0 must be >= 1"),
        ({"train__learning_rate": -1.0}, r"train.learning_rate=-1.0 must be > 0"),
        ({"train__b2": 1.0}, r"train.b2=1.0 must be < 1"),
        ({"train__proprio_noise": -0.01}, r"train.proprio_noise=-0.01 must be >= 0"),
        ({"train__translate_max": -0.01}, r"train.translate_max=-0.01 must be >= 0"),
        ({"train__object_shift_max": -0.01}, r"train.object_shift_max=-0.01 must be >= 0"),
        ({"train__warmup_steps": 50}, r"warmup_steps=50 must be < num_steps=12"),
        ({"train__checkpoint_every": 0}, r"train.checkpoint_every=0 must be >= 1"),
        ({"data__val_fraction": 1.0}, r"data.val_fraction=1.0 must be <= 0.99"),
        ({"data__normalizer": "minmax"}, r"data.normalizer='minmax'"),
        ({"data__path": ""}, r"data.path must name a demonstration store"),
        ({"model__variant": "nope"}, r"variant='nope'"),
        ({"model__width": 25}, r"width=25"),
    ],
)
def test_bad_values_fail_with_the_key_named(edits, message):
    cfg = _config_with(**edits)
    with pytest.raises(ValueError, match=message):
        train.validate_config(cfg)


def test_unknown_keys_fail():
    for section in ("train", "data", "model"):
        cfg = tiny_config("x.zarr")
        cfg[section].unlock()
        cfg[section].learning_rat = 1.0
        expected = rf"unknown config key\(s\) \['{section}.learning_rat'\]"
        with pytest.raises(ValueError, match=expected):
            train.validate_config(cfg)


def test_batch_must_split_over_devices():
    cfg = tiny_config("x.zarr")
    cfg.train.batch_size = 5
    with pytest.raises(ValueError, match="divisible by the 2 local devices"):
        train.validate_config(cfg, num_devices=2)


def test_the_trainer_splits_the_store_by_split_seed(tmp_path, monkeypatch):
    seen = []

    def load_dataset(path, model_cfg, data_cfg, seed, with_follow=False):
        seen.append((seed, with_follow))
        raise KeyboardInterrupt  # stop before any training

    monkeypatch.setattr(data, "load_dataset", load_dataset)
    cfg = tiny_config(str(tmp_path / "store.zarr"))
    cfg.seed = 2
    for chosen in (-1, 5):
        cfg.data.split_seed = chosen
        with pytest.raises(KeyboardInterrupt):
            train.train_and_evaluate(cfg, str(tmp_path / "run"))
    # The object shift's inputs are loaded only for a run that shifts the objects.
    cfg.train.object_shift_max = 0.03
    with pytest.raises(KeyboardInterrupt):
        train.train_and_evaluate(cfg, str(tmp_path / "run"))
    assert seen == [(2, False), (5, False), (5, True)]


def test_validation_noise_follows_the_split_seed():
    cfg = tiny_config("x.zarr")
    normalizer = policy_lib.default_normalizer(cfg.model)
    mesh = train.make_mesh()

    def val_key(seed, split_seed):
        cfg.seed, cfg.data.split_seed = seed, split_seed
        return np.asarray(
            jax.random.key_data(train.compiled_functions(cfg, normalizer, mesh).val_key)
        )

    # By default the run's seed: the key the trainer has always drawn from it.
    np.testing.assert_array_equal(
        val_key(3, -1), np.asarray(jax.random.split(jax.random.PRNGKey(3), 3)[2])
    )
    # One split seed: one validation noise for every training seed.
    np.testing.assert_array_equal(val_key(0, 5), val_key(1, 5))
    assert not np.array_equal(val_key(0, -1), val_key(1, -1))


def test_bad_config_fails_before_any_work(tmp_path):
    cfg = tiny_config(str(tmp_path / "missing.zarr"))
    cfg.train.ema_power = 0.0
    workdir = tmp_path / "run"
    with pytest.raises(ValueError, match="ema_power"):
        train.train_and_evaluate(cfg, str(workdir))
    assert not workdir.exists()
    cfg.train.ema_power = 0.75
    with pytest.raises(FileNotFoundError, match="missing.zarr"):
        train.train_and_evaluate(cfg, str(workdir))
    assert not workdir.exists()


def test_wrong_shaped_batch_fails_at_the_model_boundary():
    cfg = tiny_config("x.zarr").model
    pol = policy_lib.make_policy(cfg, policy_lib.default_normalizer(cfg))
    batch = zeros_batch(cfg, 2, with_targets=True)
    batch["points"] = jnp.zeros((2, 31, 3))
    batch["pointflow"] = jnp.zeros((2, 4, 7, 3))
    with pytest.raises(ValueError) as err:
        jax.eval_shape(pol.loss, {}, batch, jax.random.PRNGKey(0))
    msg = str(err.value)
    assert "points: expected (2, 32, 3), got (2, 31, 3)" in msg
    assert "pointflow: expected (2, 4, 8, 3), got (2, 4, 7, 3)" in msg
    assert "features" not in msg  # only the wrong entries are listed


def test_load_policy_round_trip(tmp_path):
    """Params saved with checkpoint.save come back from load_policy(workdir) alone."""
    cfg = tiny_config("x.zarr").model
    nrm = data.normalize.from_bounds([0, -1, 0.5], [1, 1, 1.5], [0, 0, 0], [1, 1, 1])
    pol = policy_lib.make_policy(cfg, nrm)
    obs = zeros_batch(cfg, 1, with_targets=False)
    # Random arrays of the parameter shapes (no model compile needed).
    abstract = jax.eval_shape(pol.init, jax.random.PRNGKey(3), obs)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: jnp.asarray(rng.normal(size=s.shape), s.dtype), abstract)
    ema = jax.tree.map(lambda x: x + 1.0, params)
    workdir = str(tmp_path / "run")
    policy_lib.save_policy_spec(workdir, cfg, nrm)
    manager = checkpoint.make_manager(workdir, async_save=False)
    opt_state = {"count": jnp.int32(7)}
    checkpoint.save(manager, 5, params, opt_state, ema, {"val_loss": 2.0})
    checkpoint.save(manager, 9, ema, opt_state, params, {"val_loss": 3.0})
    manager.close()

    loaded, best = policy_lib.load_policy(workdir)  # best = step 5, EMA weights
    for key in ("width", "num_points", "num_query", "horizon", "variant"):
        assert loaded.config[key] == cfg[key], key
    assert loaded.config.sa_levels[0]["num_centroids"] == 8
    np.testing.assert_allclose(loaded.normalizer.pos_scale, nrm.pos_scale)
    for k, v in flat_params(ema).items():
        np.testing.assert_array_equal(flat_params(best)[k], v, err_msg=k)
    _, raw_latest = policy_lib.load_policy(workdir, which="latest", ema=False)
    for k, v in flat_params(ema).items():
        np.testing.assert_array_equal(flat_params(raw_latest)[k], v, err_msg=k)
    with pytest.raises(FileNotFoundError, match="model_config.json"):
        policy_lib.load_policy(str(tmp_path / "elsewhere"))


def test_checkpoints_keep_the_best_by_success_too(tmp_path):
    """Latest, lowest val_loss and highest success_rate survive; best_success loads."""
    cfg = tiny_config("x.zarr").model
    nrm = data.normalize.from_bounds([0, -1, 0.5], [1, 1, 1.5], [0, 0, 0], [1, 1, 1])
    pol = policy_lib.make_policy(cfg, nrm)
    abstract = jax.eval_shape(pol.init, jax.random.PRNGKey(3), zeros_batch(cfg, 1, False))
    workdir = str(tmp_path / "run")
    policy_lib.save_policy_spec(workdir, cfg, nrm)
    manager = checkpoint.make_manager(workdir, async_save=False)
    progress = {4: (3.0, 0.5), 8: (2.5, 0.9), 12: (2.0, 0.3), 16: (4.0, None)}
    for step, (val, rate) in progress.items():
        params = jax.tree.map(lambda s, v=step: jnp.full(s.shape, v, s.dtype), abstract)
        opt_state = {"count": jnp.int32(step)}
        checkpoint.save(
            manager, step, params, opt_state, params, {"val_loss": val, "success_rate": rate}
        )
    manager.close()
    kept = sorted(int(d) for d in os.listdir(checkpoint.checkpoint_dir(workdir)) if d.isdigit())
    assert kept == [8, 12, 16]
    manager = checkpoint.make_manager(workdir, read_only=True)
    assert checkpoint.resolve_step(manager, "best_success") == 8
    assert checkpoint.resolve_step(manager, "best") == 12
    manager.close()
    _, params = policy_lib.load_policy(workdir, which="best_success")
    assert all(np.all(np.asarray(x) == 8) for x in jax.tree.leaves(params))


def test_trainer_evaluates_success_and_ranks_by_it(tmp_path):
    store = str(tmp_path / "store.zarr")
    data.write_synthetic_store(store, num_episodes=4, episode_len=12, num_points=48, seed=2)
    config = tiny_config(store)
    config.train.update(num_steps=8, eval_every=4, val_batches=1)
    rates = {4: 0.75, 8: 0.25}
    seen = []

    def evaluate(policy, params, step):
        assert isinstance(policy, policy_lib.Policy)
        seen.append((step, jax.tree.structure(params)))
        return {"success_rate": rates[step], "episodes": 3}

    summary = train.train_and_evaluate(config, str(tmp_path / "run"), evaluate=evaluate)
    assert [step for step, _ in seen] == [4, 8]
    assert summary["success_rate"] == 0.25 and summary["best_success_step"] == 4
    evals = [r for r in train.read_metrics(str(tmp_path / "run")) if r["split"] == "eval"]
    assert [(r["step"], r["success_rate"], r["episodes"]) for r in evals] == [
        (4, 0.75, 3),
        (8, 0.25, 3),
    ]
    bad = tiny_config(store)
    bad.train.eval_every = 6  # not a multiple of checkpoint_every = 4
    with pytest.raises(ValueError, match="eval_every=6 must be a multiple"):
        train.validate_config(bad)


if __name__ == "__main__":
    worker(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5] == "1")
