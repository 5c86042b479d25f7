"""A run or a trial whose training or validation loss stops being finite: where it stopped is
recorded, nothing after it is written, a sweep's resume leaves it alone, and the commands that
load it say what happened. The validation set is made to overflow by hand: a prior's MSE of
targets near 1e30 is inf in float32, while its training stays finite."""

import json
import warnings

import numpy as np
import pytest

from jaxclip.fileio import save_arrays
from jaxclip.train.checkpoint import read_checkpoint
from jaxclip.train.rundir import checkpoint_path, read_metrics
from tests.conftest import SMALL_PRIOR

ROWS, DIM = 128, 512


def prior_rows(seed: int, scale: float = 1.0) -> dict:
    rng = np.random.default_rng(seed)
    audio = rng.standard_normal((ROWS, DIM)).astype(np.float32)
    video = (rng.standard_normal((ROWS, DIM)) * scale).astype(np.float32)
    return {"audio": audio, "video": video}


@pytest.fixture
def prior_data(tmp_path):
    paths = {"train": tmp_path / "train.npz", "val": tmp_path / "val.npz"}
    save_arrays(paths["train"], prior_rows(0))
    save_arrays(paths["val"], prior_rows(1, scale=1e30))  # Finite rows, an infinite MSE.
    return paths


def test_a_validation_loss_that_is_not_finite_stops_a_run_and_says_so(cli, prior_data, tmp_path):
    run = tmp_path / "run"
    result = cli(
        "train-prior", "--train", prior_data["train"], "--val", prior_data["val"], "--out", run,
        "--epochs", "3", "--checkpoint-every", "1", *SMALL_PRIOR,
    )  # fmt: skip
    assert result.code == 1
    assert (
        f"error: epoch 1: validation loss is inf; stopped, the last good checkpoint "
        f"{checkpoint_path(run)} (epoch 0) is kept"
    ) in result.err
    record = json.loads((run / "run.json").read_text())
    assert record["diverged"] == {"epoch": 1, "metric": "val_loss", "value": "inf"}
    assert not record["finished"] and read_metrics(run) == []
    assert read_checkpoint(checkpoint_path(run))[1]["epoch"] == 0
    assert not checkpoint_path(run, "best").exists()  # No epoch was good enough to keep.

    for command in ("eval-prior", "predict-goal"):
        extra = ["--out", tmp_path / "g.npz"] if command == "predict-goal" else []
        result = cli(command, "--run", run, "--data", prior_data["train"], *extra)
        assert result.code == 2
        assert result.err == (
            f"error: {run}: the run diverged at epoch 1 (its validation loss was inf), so it "
            f"has no final state; its last finite checkpoint is {checkpoint_path(run)} "
            "(epoch 0)\n"
        )


def test_resuming_a_diverged_run_trains_from_its_last_good_checkpoint(cli, prior_data, tmp_path):
    run = tmp_path / "run"
    common = ["--train", prior_data["train"], "--out", run, "--epochs", "2", *SMALL_PRIOR]
    assert cli("train-prior", *common, "--val", prior_data["val"]).code == 1
    # The same validation set diverges again at once; the record names the new epoch only.
    result = cli("train-prior", *common, "--val", prior_data["val"], "--resume")
    assert result.code == 1 and "epoch 1: validation loss is inf" in result.err
    assert json.loads((run / "run.json").read_text())["diverged"]["epoch"] == 1


# A prior sweep of two small trials that validate on the overflowing set, every epoch kept.
SWEEP_BASE = {
    "kind": "prior", "train": "train.npz", "val": "val.npz", "epochs": 2, "hidden_dim": 32,
    "latent_dim": 8, "batch_size": 64, "checkpoint_every": 1,
}  # fmt: skip


def test_a_sweep_resume_leaves_a_diverged_trial_alone(cli, prior_data, tmp_path):
    spec = tmp_path / "spec.toml"
    base = [f"{key} = {json.dumps(value)}" for key, value in SWEEP_BASE.items()]
    spec.write_text("\n".join([*base, "[grid]", "lr = [1e-4, 2e-4]", ""]))
    out = tmp_path / "sweep"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # sweep.png of trials without a curve warns of nothing.
        result = cli("sweep", spec, "--out", out)
    assert result.code == 0, result.err
    for name in ("t000", "t001"):
        assert f"warning: {name}: validation loss is inf at epoch 1" in result.err
        record = json.loads((out / "trials" / name / "run.json").read_text())
        assert record["diverged"] == {"epoch": 1, "metric": "val_loss", "value": "inf"}
    rows = json.loads((out / "results.json").read_text())
    assert [(row["status"], row["epochs_done"]) for row in rows] == [("diverged", 0)] * 2

    result = cli("sweep", spec, "--out", out, "--resume")
    assert result.code == 0, result.err
    assert "compiled one epoch" not in result.err  # Nothing is trained again.
    assert "warning:" not in result.err

    result = cli("eval-prior", "--run", out / "trials" / "t001", "--data", prior_data["train"])
    assert result.code == 2 and "the run diverged at epoch 1" in result.err
