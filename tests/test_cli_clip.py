import json
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests.conftest import SMALL_NET, assert_clean_failure

EVAL_KEYS = {
    f"{d}_{m}" for d in ("a2v", "v2a") for m in ("r1", "r5", "r10", "median_rank", "mean_rank")
} | {"top1_1200_a2v", "top1_1200_v2a", "loss_1200", "loss", "n"}


def train_args(train, out, *extra):
    return [
        "train-clip",
        "--train",
        train,
        "--out",
        out,
        "--epochs",
        "2",
        "--batch-size",
        "64",
        *SMALL_NET,
        *extra,
    ]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, synthetic_files):
    from experiments.main import main

    out = tmp_path_factory.mktemp("runs") / "clip"
    args = train_args(synthetic_files["train"], out, "--val", synthetic_files["val"])
    assert main([str(a) for a in args]) == 0
    return out


def test_end_to_end_train_eval_embed(cli, finished_run, synthetic_files, tmp_path):
    records = [
        json.loads(line) for line in (finished_run / "metrics.jsonl").read_text().splitlines()
    ]
    assert [r["epoch"] for r in records] == [1, 2]
    for key in ("train_loss", "val_loss", "val_a2v_r1", "logit_scale", "lr", "samples_per_s"):
        assert key in records[-1]

    result = cli("eval-clip", "--run", finished_run, "--data", synthetic_files["val"])
    assert result.code == 0, result.err
    metrics = json.loads(result.out)
    assert EVAL_KEYS <= metrics.keys()
    assert metrics["n"] == 256 and 1 <= metrics["a2v_median_rank"] <= 256

    out = tmp_path / "emb.npz"
    result = cli("embed", "--run", finished_run, "--data", synthetic_files["val"], "--out", out)
    assert result.code == 0, result.err
    with np.load(out) as embedded:
        assert embedded["audio"].shape == (256, 512) and embedded["video"].shape == (256, 512)


def test_console_script_runs_as_a_program(tmp_path):
    out = tmp_path / "d.npz"
    subprocess.run(
        [sys.executable, "-m", "experiments.main", "synth", "--n", "50", "--out", out],
        check=True,
        capture_output=True,
    )
    with np.load(out) as data:
        assert data["audio"].shape == (50, 527) and data["task"].shape == (50,)


def test_synth_held_out_split_shares_world_not_episodes():
    from jaxclip.data.synth import synthesize

    first, second = synthesize(200, seed=1), synthesize(200, seed=2)
    assert not np.allclose(first["audio"][:5], second["audio"][:5])
    assert set(first["task"]) <= set(range(12))


@pytest.mark.parametrize(
    "arrays, fragments",
    [
        ({"audio": np.zeros((100, 527), np.float32)}, ["missing key", "video"]),
        (
            {"audio": np.zeros((100, 500), np.float32), "video": np.zeros((100, 512), np.float32)},
            ["audio has shape (100, 500)", "(N, 527)"],
        ),
        (
            {"audio": np.zeros((100, 527), np.float32), "video": np.zeros((90, 512), np.float32)},
            ["100 rows", "90"],
        ),
        (
            {"audio": np.zeros((10, 527), np.float32), "video": np.zeros((10, 512), np.float32)},
            ["fewer than one batch"],
        ),
        (
            {"audio": np.zeros((100, 527), np.int64), "video": np.zeros((100, 512), np.float32)},
            ["audio has dtype int64", "floats"],
        ),
    ],
)
def test_bad_dataset_is_refused(cli, write_npz, tmp_path, arrays, fragments):
    path = write_npz("bad.npz", **arrays)
    result = cli(*train_args(path, tmp_path / "run"))
    assert_clean_failure(result, *fragments)
    assert not (tmp_path / "run").exists()


def test_missing_file(cli, tmp_path):
    assert_clean_failure(cli(*train_args(tmp_path / "nope.npz", tmp_path / "run")), "not found")


def test_nonfinite_rows_are_counted_and_can_be_dropped(cli, write_npz, tmp_path):
    rng = np.random.default_rng(0)
    audio = rng.normal(size=(140, 527)).astype(np.float32)
    video = rng.normal(size=(140, 512)).astype(np.float32)
    audio[3, 7], video[9, 0] = np.nan, np.inf
    path = write_npz("nan.npz", audio=audio, video=video)
    assert_clean_failure(
        cli(*train_args(path, tmp_path / "run")), "2 of 140 rows", "--drop-nonfinite"
    )
    assert not (tmp_path / "run").exists()
    result = cli(*train_args(path, tmp_path / "run", "--drop-nonfinite"))
    assert result.code == 0, result.err
    assert "dropped 2 of 140" in result.err


def test_truncated_file(cli, synthetic_files, tmp_path):
    path = tmp_path / "cut.npz"
    path.write_bytes(synthetic_files["train"].read_bytes()[:5000])
    assert_clean_failure(cli(*train_args(path, tmp_path / "run")), "corrupt or truncated")


class NotATensor:
    """Any non-tensor class: weights_only=True must refuse to unpickle it."""


def test_object_arrays_and_pickles_are_refused(cli, tmp_path):
    objects = tmp_path / "objects.npz"
    with open(objects, "wb") as handle:
        np.savez(handle, audio=np.array([{"a": 1}] * 3, dtype=object), video=np.zeros((3, 512)))
    assert_clean_failure(cli(*train_args(objects, tmp_path / "run")), "pickled")

    raw_pickle = tmp_path / "raw.npz"
    raw_pickle.write_bytes(pickle.dumps({"audio": [1, 2]}))
    assert_clean_failure(cli(*train_args(raw_pickle, tmp_path / "run")), "pickled")

    unsafe = tmp_path / "unsafe.pt"
    torch.save({"audio": NotATensor(), "video": torch.zeros(3, 512)}, unsafe)
    result = cli(*train_args(unsafe, tmp_path / "run"))
    assert_clean_failure(
        result,
        f"{unsafe}: not a safe torch tensor file: it holds a pickled Python object "
        "(tests.test_cli_clip.NotATensor), which is never run from a file",
    )
    assert "\x1b" not in result.err and "weights_only" not in result.err  # torch's advice.
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x80\x02garbage" * 8)
    assert_clean_failure(cli(*train_args(garbage, tmp_path / "run")), "not a safe torch tensor")
    assert not (tmp_path / "run").exists()


def test_torch_tensor_files_are_accepted(cli, tmp_path, synthetic_files):
    with np.load(synthetic_files["train"]) as data:
        tensors = {
            "audio": torch.from_numpy(data["audio"]),
            "video": torch.from_numpy(data["video"]),
        }
    path = tmp_path / "pairs.pt"
    torch.save(tensors, path)
    result = cli(*train_args(path, tmp_path / "run", "--epochs", "1"))
    assert result.code == 0, result.err


def test_resume_with_other_config_or_data_is_refused(cli, finished_run, synthetic_files, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(finished_run, run)
    before = (run / "checkpoints" / "last.npz").read_bytes()
    result = cli(*train_args(synthetic_files["train"], run, "--resume", "--lr", "5e-4"))
    assert_clean_failure(result, "config differs", "learning_rate")
    result = cli(*train_args(synthetic_files["val"], run, "--resume"))
    assert_clean_failure(result, "data fingerprint")
    assert (run / "checkpoints" / "last.npz").read_bytes() == before


def test_existing_run_needs_resume(cli, finished_run, synthetic_files, tmp_path):
    assert_clean_failure(cli(*train_args(synthetic_files["train"], finished_run)), "--resume")
    a_file = tmp_path / "taken"
    a_file.write_text("keep me")
    assert_clean_failure(cli(*train_args(synthetic_files["train"], a_file)), "not a directory")
    assert a_file.read_text() == "keep me"


def test_eval_of_unfinished_or_missing_run(cli, tmp_path, synthetic_files):
    assert_clean_failure(
        cli("eval-clip", "--run", tmp_path, "--data", synthetic_files["val"]), "not a run directory"
    )


def test_original_recipe_trains_every_row_and_records_itself(cli, synthetic_files, tmp_path):
    # 512 training rows at batch 96: 5 full batches and a partial one of 32 rows.
    out = tmp_path / "original"
    args = train_args(synthetic_files["train"], out, "--val", synthetic_files["val"])
    args[args.index("--batch-size") + 1] = "96"
    result = cli(*args, "--recipe", "original")
    assert result.code == 0, result.err
    record = json.loads((out / "run.json").read_text())
    assert record["config"]["train"]["recipe"] == "original"
    metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert {"val_loss_1200", "val_top1_1200_a2v", "val_top1_1200_v2a", "val_a2v_r1"} <= set(
        metrics[-1]
    )
    seconds = metrics[-1]["epoch_seconds"]
    assert metrics[-1]["samples_per_s"] * seconds == pytest.approx(512, rel=1e-6)


def episodes_file(path, rows_per_episode) -> None:
    """Pairs whose episode column has ``rows_per_episode[e]`` rows for episode e."""
    episode = np.repeat(np.arange(len(rows_per_episode)), rows_per_episode)
    rng = np.random.default_rng(0)
    np.savez(
        path,
        audio=rng.normal(size=(episode.size, 527)).astype(np.float32),
        video=rng.normal(size=(episode.size, 512)).astype(np.float32),
        episode=episode,
    )


def test_split_refuses_shares_whole_episodes_cannot_make(cli, tmp_path):
    """3 episodes of 13 rows, 10% / 10% asked: each side gets one episode, so train would hold
    13 of 39 rows (33%, asked 80%); nothing is written."""
    episodes_file(tmp_path / "three.npz", [13, 13, 13])
    out = tmp_path / "splits"
    argv = ["split", "--data", tmp_path / "three.npz", "--out-dir", out]
    result = cli(*argv, "--val", "0.1", "--test", "0.1")
    assert_clean_failure(result, "train would get 33% of the rows, not 80% within --tolerance 0.1")
    assert not out.exists()
    result = cli(*argv, "--val", "0.1", "--test", "0.1", "--tolerance", "0.5")
    assert result.code == 0, result.err
    assert "train 13 rows (33%, asked 80%), val 13 rows (33%, asked 10%)" in result.err


def test_split_prints_the_sizes_it_chose(cli, tmp_path):
    """10 episodes of 4 rows, 20% / 10%: 7 / 2 / 1 episodes, 28 / 8 / 4 rows."""
    episodes_file(tmp_path / "ten.npz", [4] * 10)
    out = tmp_path / "splits"
    result = cli(
        "split", "--data", tmp_path / "ten.npz", "--val", "0.2", "--test", "0.1", "--out-dir", out
    )
    assert result.code == 0, result.err
    assert "train 28 rows (70%, asked 70%), val 8 rows (20%, asked 20%)" in result.err
    assert "test 4 rows (10%, asked 10%)" in result.err
    assert "train.npz (28 rows, 7 episodes), val.npz (8 rows, 2 episodes)" in result.err
    assert np.load(out / "val.npz")["audio"].shape == (8, 527)


def test_a_side_asked_for_but_empty_is_refused():
    from jaxclip.data.split import check_shares
    from jaxclip.errors import UserInputError

    with pytest.raises(UserInputError, match="val would be empty"):
        check_shares({"train": 9, "val": 0, "test": 1}, {"train": 0.8, "val": 0.1, "test": 0.1}, 1)


def test_resume_with_another_validation_set_is_refused(
    cli, finished_run, synthetic_files, tmp_path
):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(finished_run, run)
    before = {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    train = synthetic_files["train"]
    result = cli(*train_args(train, run, "--resume", "--epochs", "3", "--val", train))
    assert_clean_failure(result, "--resume validation data differs from the run's", "--val")
    assert "its curve and best epoch would mix two sets" in result.err
    result = cli(*train_args(train, run, "--resume", "--epochs", "3"))
    assert_clean_failure(result, "then, no validation set now")
    assert {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    result = cli(
        *train_args(train, run, "--resume", "--epochs", "3", "--val", synthetic_files["val"])
    )
    assert result.code == 0, result.err
