"""experiments.val_loss: bad input is named before any work (the losses themselves are
checked against a trained run's log in tests/ppi_jax/test_train.py)."""

from __future__ import annotations

from experiments import val_loss


def test_a_directory_that_is_not_a_run_is_named(tmp_path, capsys):
    assert val_loss.main(["--workdir", str(tmp_path / "nope")]) == 2
    assert "no config.json: not a training run" in capsys.readouterr().err


def test_bad_counts_are_refused(tmp_path, capsys):
    assert val_loss.main(["--workdir", str(tmp_path), "--batches", "0"]) == 2
    assert val_loss.main(["--workdir", str(tmp_path), "--noise_seeds", "-1"]) == 2
    assert "--batches >= 1" in capsys.readouterr().err


def test_the_table_has_a_row_per_run_and_a_column_per_noise_key():
    losses = {0: {"val_loss": 19.5}, 1: {"val_loss": 18.5}}
    result = {"split_seed": 0, "batches": 4, "batch_size": 32, "runs": [
        {"workdir": "a", "seed": 0, "split_seed": 0, "step": 2400, "losses": losses,
         "mean_loss": 19.0},
        {"workdir": "b", "seed": 1, "split_seed": 1, "step": 2400, "losses": losses,
         "mean_loss": 19.0},
    ]}  # fmt: skip
    table = val_loss.format_table(result).splitlines()
    assert "noise of seed(s) 0, 1" in table[0]
    assert table[1].count("noise") == 2
    assert table[3] == "| a | 0 | this one | 2400 | 19.500 | 18.500 | 19.000 |"
    assert table[4].startswith("| b | 1 | 1 |")
