"""Two local processes on JAX's multi-controller runtime (gloo collectives on CPU) train
what one process trains; only process 0 writes; bad flags and an absent coordinator fail
cleanly."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxclip.train.checkpoint import META_KEY
from jaxclip.train.rundir import checkpoint_path
from tests.conftest import SMALL_NET, assert_clean_failure
from tests.test_devices import RUNNER

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def launch(args, env_extra=None):
    """A ``steve-audio`` process (``args`` are its command line), or any Python one when
    ``args`` starts with ``-c``."""
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", **(env_extra or {})}
    program = [] if args[0] == "-c" else ["-m", "experiments.main"]
    return subprocess.Popen(
        [sys.executable, *program, *[str(a) for a in args]],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # Its own group, so a stuck child can be killed with its own.
    )


def run_processes(per_process_args, timeout=120, env_extra=None):
    """Starts one process per argument list and waits for all; kills every one of them (by
    its own pid and group) if any fails or the time runs out."""
    children = [launch(args, env_extra) for args in per_process_args]
    try:
        deadline = time.monotonic() + timeout
        outputs = []
        for child in children:
            out, err = child.communicate(timeout=max(deadline - time.monotonic(), 1))
            outputs.append((child.returncode, err))
        return outputs
    finally:
        for child in children:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()


def clip(train, out, epochs, *extra):
    return [
        "train-clip", "--train", train, "--out", out, "--epochs", epochs, "--batch-size", "64",
        *SMALL_NET, "--checkpoint-every", "1", *extra,
    ]  # fmt: skip


def distributed(port, count, index):
    return [
        "--coordinator", f"127.0.0.1:{port}", "--num-processes", count, "--process-id", index,
        "--coordinator-timeout", "60",
    ]  # fmt: skip


def arrays_of(run_dir) -> dict:
    with np.load(checkpoint_path(run_dir)) as checkpoint:
        return {
            k: checkpoint[k]
            for k in checkpoint.files
            if k != META_KEY and not k.startswith("['opt_state']")
        }


def assert_close(ours, theirs, rtol=1e-5):
    assert ours.keys() == theirs.keys()
    for key in ours:
        scale = max(float(np.linalg.norm(theirs[key].astype(np.float64))), 1e-12)
        error = float(np.linalg.norm(ours[key].astype(np.float64) - theirs[key]))
        assert error <= rtol * scale, (key, error / scale)


@pytest.fixture(scope="module")
def runs(synthetic_files, tmp_path_factory):
    root = tmp_path_factory.mktemp("multiprocess")
    train = synthetic_files["train"]  # 512 rows at 64: 8 batches an epoch.
    port = free_port()
    two = run_processes([clip(train, root / "two", 2, *distributed(port, 2, i)) for i in (0, 1)])
    for code, err in two:
        assert code == 0, err
    port = free_port()  # 1 epoch on two processes, resumed below on one.
    first = run_processes(
        [clip(train, root / "moved", 1, *distributed(port, 2, i)) for i in (0, 1)]
    )
    assert all(code == 0 for code, _ in first), first
    # The references, in one process with two CPU devices: one device, both devices (the
    # same SPMD program the two processes run), and the resume to 2 epochs.
    invocations = [
        clip(train, root / "one", 2, "--data-on", "host", "--devices", "1"),
        clip(train, root / "one_two_devices", 2, "--data-on", "host", "--devices", "2"),
        clip(train, root / "moved", 2, "--resume", "--devices", "1"),
    ]
    runner = run_processes(
        [["-c", RUNNER, json.dumps([[str(a) for a in args] for args in invocations])]],
        env_extra={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"},
    )
    assert runner[0][0] == 0, runner[0][1]
    return root, two


def test_two_processes_train_what_one_process_trains(runs):
    root, _ = runs
    assert_close(arrays_of(root / "two"), arrays_of(root / "one"))


def test_two_processes_run_the_program_of_two_local_devices_bitwise(runs):
    # Two processes, each with one device, compute exactly what one process computes over
    # two devices: the same global batches, the same all-reduces, the same rounding. What
    # separates either from one device is the order of the batch sums alone.
    root, _ = runs
    ours, theirs = arrays_of(root / "two"), arrays_of(root / "one_two_devices")
    assert ours.keys() == theirs.keys()
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)


def test_only_process_zero_writes_and_shows_progress(runs):
    root, outputs = runs
    lines = (root / "two" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2  # One line per epoch: process 1 wrote nothing.
    (_, main_err), (_, other_err) = outputs
    assert "train-clip" in main_err and "epoch" in main_err
    assert "epoch/s" not in other_err and "compiled the epoch" not in other_err
    note = "stays on the host and is streamed"  # A run's notes, shown by process 0 alone.
    assert note in main_err and note not in other_err


def test_resume_works_with_another_process_count(runs):
    root, _ = runs
    assert_close(arrays_of(root / "moved"), arrays_of(root / "one"))


def test_bad_distributed_flags_are_refused(cli, synthetic_files, tmp_path):
    base = clip(synthetic_files["train"], tmp_path / "run", 1)
    result = cli(*base, "--num-processes", "2")
    assert_clean_failure(result, "--num-processes", "--coordinator")
    result = cli(
        *base, "--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"
    )
    assert_clean_failure(result, "--process-id 2 is out of range", "0 .. 1")
    result = cli(*base, "--coordinator", "nowhere", "--num-processes", "2", "--process-id", "0")
    assert_clean_failure(result, "HOST:PORT")
    for port in ("99999", "0"):
        result = cli(
            *base, "--coordinator", f"localhost:{port}", "--num-processes", "2",
            "--process-id", "0",
        )  # fmt: skip
        assert_clean_failure(result, f"port {port} is not in 1-65535")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "count, index, expected",
    [
        (2, 1, "the coordinator 127.0.0.1:"),  # A peer whose coordinator never starts.
        (3, 0, "process(es) 1, 2 of 3 did not join"),  # A coordinator whose peers never come.
    ],
)
def test_a_missing_process_is_given_up_on_after_the_timeout(
    synthetic_files, tmp_path, count, index, expected
):
    args = [
        *clip(synthetic_files["train"], tmp_path / "run", 1),
        *distributed(free_port(), count, index)[:-1], "3",
    ]  # fmt: skip
    started = time.monotonic()
    [(code, err)] = run_processes([args], timeout=60)
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "could not start the multi-process runtime" in lines[0] and expected in lines[0]
    assert "within 3 s" in lines[0]
    assert time.monotonic() - started < 45
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "zero, one, expected",
    [
        ({"count": 2}, {"count": 3}, "process 1 has --num-processes 3, process 0 has 2"),
        ({"count": 3}, {"count": 2}, "process 1 has --num-processes 2, process 0 has 3"),
        ({}, {"flags": ["--batch-size", "32"]}, "process 1 has --batch-size 32, process 0 has 64"),
        ({}, {"data": "val"}, "process 1 has data fingerprint"),
    ],
)
def test_processes_that_disagree_all_exit_with_one_line_naming_the_difference(
    synthetic_files, tmp_path, zero, one, expected
):
    port = free_port()

    def process(index, setting):
        data = synthetic_files[setting.get("data", "train")]
        return [
            *clip(data, tmp_path / "run", 1, *setting.get("flags", [])),
            *distributed(port, setting.get("count", 2), index),
        ]

    outputs = run_processes([process(0, zero), process(1, one)], timeout=90)
    for code, err in outputs:
        lines = [line for line in err.splitlines() if line.startswith("error:")]
        assert code == 2 and "Traceback" not in err, err
        assert len(lines) == 1 and "the processes of this run disagree" in lines[0], err
        assert expected in lines[0], lines[0]
    assert not (tmp_path / "run").exists()


def test_a_validation_loss_only_process_zero_sees_stops_every_process(tmp_path):
    """Process 0 alone validates: the others learn from it that the run diverged, and exit as
    it does instead of waiting for it in the next epoch's collectives."""
    from jaxclip.fileio import save_arrays
    from tests.conftest import SMALL_PRIOR
    from tests.test_divergence import prior_rows

    save_arrays(tmp_path / "train.npz", prior_rows(0))
    save_arrays(tmp_path / "val.npz", prior_rows(1, scale=1e30))
    port = free_port()
    command = [
        "train-prior", "--train", tmp_path / "train.npz", "--val", tmp_path / "val.npz",
        "--out", tmp_path / "run", "--epochs", "3", *SMALL_PRIOR,
    ]  # fmt: skip
    outputs = run_processes([[*command, *distributed(port, 2, i)] for i in (0, 1)], timeout=150)
    (zero_code, zero_err), (one_code, one_err) = outputs
    assert zero_code == one_code == 1, outputs
    assert "error: epoch 1: validation loss is inf; stopped" in zero_err, zero_err
    assert "error: epoch 1: validation diverged; stopped" in one_err, one_err
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["diverged"] == {"epoch": 1, "metric": "val_loss", "value": "inf"}
