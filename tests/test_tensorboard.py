"""``--tensorboard DIR``: the event files read back with the values of metrics.jsonl.

The reader below is written from the formats' own specifications, not from our writer: the
TFRecord framing (little-endian u64 length, its masked CRC-32C, the bytes, their masked
CRC-32C), tensorboardX's ``Event`` protobuf, and TensorBoard's rule that a ``SessionLog.START``
at step S hides every event already read at step S or later.
"""

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxclip.crash_hook import CRASH_ENV
from jaxclip.train.rundir import read_metrics
from tests.conftest import SMALL_NET, SMALL_PRIOR, assert_clean_failure

event_pb2 = pytest.importorskip("tensorboardX.proto.event_pb2")
ROOT = Path(__file__).resolve().parents[1]


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def masked_crc(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_records(path: Path):
    raw, offset = path.read_bytes(), 0
    while offset < len(raw):
        header = raw[offset : offset + 8]
        (length,) = struct.unpack("<Q", header)
        (header_crc,) = struct.unpack("<I", raw[offset + 8 : offset + 12])
        assert header_crc == masked_crc(header), path
        data = raw[offset + 12 : offset + 12 + length]
        (data_crc,) = struct.unpack("<I", raw[offset + 12 + length : offset + 16 + length])
        assert data_crc == masked_crc(data), path
        offset += 16 + length
        yield data


def read_scalars(log_dir: Path) -> dict[int, dict[str, list[float]]]:
    """{step: {tag: [values]}}: every point TensorBoard shows, over the directory's event files
    in the order they were written."""
    shown: dict[int, dict[str, list[float]]] = {}
    files = sorted(log_dir.glob("events.out.tfevents.*"), key=lambda p: p.name.split(".")[3])
    assert files, f"no event file in {log_dir}"
    for path in files:
        for data in read_records(path):
            event = event_pb2.Event.FromString(data)
            if event.HasField("session_log") and event.session_log.status == 1:  # START
                shown = {step: tags for step, tags in shown.items() if step < event.step}
            for value in event.summary.value:
                shown.setdefault(event.step, {}).setdefault(value.tag, []).append(
                    value.simple_value
                )
    return shown


def assert_scalars_match_metrics(log_dir: Path, run_dir: Path) -> None:
    records = read_metrics(run_dir)
    shown = read_scalars(log_dir)
    assert sorted(shown) == [record["epoch"] for record in records]
    for record in records:
        expected = {k: v for k, v in record.items() if k != "epoch"}
        assert sorted(shown[record["epoch"]]) == sorted(expected), record["epoch"]
        for tag, value in expected.items():
            # One point per epoch and tag, stored as float32.
            np.testing.assert_allclose(shown[record["epoch"]][tag], [value], rtol=1e-6, err_msg=tag)


def clip_args(synthetic_files, out, *extra):
    return [
        "train-clip", "--train", synthetic_files["train"], "--val", synthetic_files["val"],
        "--out", out, "--batch-size", "128", *SMALL_NET, *extra,
    ]  # fmt: skip


def test_train_clip_scalars_are_its_metrics(cli, synthetic_files, tmp_path):
    out, board = tmp_path / "run", tmp_path / "tb"
    result = cli(*clip_args(synthetic_files, out, "--epochs", "3", "--tensorboard", board))
    assert result.code == 0, result.err
    assert "val_a2v_r1" in read_scalars(board)[3]
    assert_scalars_match_metrics(board, out)


def test_train_prior_scalars_are_its_metrics(cli, pipeline, tmp_path):
    out, board = tmp_path / "prior", tmp_path / "tb"
    result = cli(
        "train-prior", "--train", pipeline["train"], "--val", pipeline["val"], "--out", out,
        "--epochs", "2", *SMALL_PRIOR, "--tensorboard", board,
    )  # fmt: skip
    assert result.code == 0, result.err
    assert "val_loss" in read_scalars(board)[2]
    assert_scalars_match_metrics(board, out)


SWEEP_SPEC = """
kind = "clip"
train = "{train}"
epochs = 2
batch_size = 128
hidden_dim = 32
num_layers = 3
[grid]
lr = [1e-3, 3e-3]
"""


def test_each_sweep_trial_gets_its_own_scalars(cli, synthetic_files, tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(SWEEP_SPEC.format(train=synthetic_files["train"]))
    out, board = tmp_path / "sweep", tmp_path / "tb"
    result = cli("sweep", spec, "--out", out, "--tensorboard", board)
    assert result.code == 0, result.err
    trials = sorted(path.name for path in (out / "trials").iterdir())
    assert len(trials) == 2 and sorted(p.name for p in board.iterdir()) == trials
    for name in trials:
        assert_scalars_match_metrics(board / name, out / "trials" / name)


def test_a_resumed_run_shows_each_epoch_once(cli, synthetic_files, tmp_path):
    """Killed after epoch 3's metrics line but before its checkpoint (every 2 epochs): the
    resume trains epoch 3 again, and TensorBoard must show the second epoch 3 only."""
    out, board = tmp_path / "run", tmp_path / "tb"
    args = clip_args(synthetic_files, out, "--epochs", "4", "--checkpoint-every", "2")
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", CRASH_ENV: "metrics-appended:3"}
    killed = subprocess.run(
        [sys.executable, "-m", "experiments.main", *map(str, args), "--tensorboard", str(board)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert killed.returncode == -9, killed.stderr
    assert sorted(read_scalars(board)) == [1, 2, 3]  # Epoch 3 got (some of) its scalars.
    result = cli(*args, "--resume", "--tensorboard", board)
    assert result.code == 0, result.err
    assert_scalars_match_metrics(board, out)


def test_tensorboard_without_tensorboardx_is_one_line(cli, synthetic_files, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # Its import now raises ImportError.
    out = tmp_path / "run"
    result = cli(*clip_args(synthetic_files, out, "--epochs", "1", "--tensorboard", tmp_path))
    assert_clean_failure(result, "--tensorboard needs tensorboardX", "steve-audio[tensorboard]")
    assert not out.exists()


def test_a_tensorboard_path_that_is_a_file_is_refused(cli, synthetic_files, tmp_path):
    (tmp_path / "taken").write_text("")
    out = tmp_path / "run"
    result = cli(*clip_args(synthetic_files, out, "--tensorboard", tmp_path / "taken"))
    assert_clean_failure(result, "exists and is not a directory")
    assert not out.exists()
