"""Run directories written before the package layout moved still resume, evaluate and export.

The oracle is what the commit that wrote them printed (fixtures/runs_before_layout_move/
expected.json): its eval-clip and eval-prior metrics, its eval-clip after resuming to 3 epochs,
and the SHA-256 of every tensor its export wrote.
"""

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from safetensors.numpy import load_file

FIXTURE = Path(__file__).parent / "fixtures" / "runs_before_layout_move"
CLIP_SHAPE = ["--batch-size", "32", "--hidden-dim", "8", "--num-layers", "2"]


@pytest.fixture
def old_runs(tmp_path) -> Path:
    copy = tmp_path / "runs"
    shutil.copytree(FIXTURE, copy)
    return copy


@pytest.fixture(scope="module")
def expected() -> dict:
    return json.loads((FIXTURE / "expected.json").read_text())


def assert_printed(metrics: dict, printed: dict) -> None:
    """The metrics the commit printed: counts and ranks exactly, means to float32 rounding
    (numpy's summation order may differ between its releases)."""
    assert sorted(metrics) == sorted(printed)
    for key, value in printed.items():
        if isinstance(value, float):
            assert metrics[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
        else:  # Counts, the mode's name, a null task accuracy.
            assert metrics[key] == value, key


def eval_json(result) -> dict:
    assert result.code == 0, result.err
    return json.loads(result.out)


def test_an_old_clip_run_evaluates_and_resumes_to_what_its_commit_printed(cli, old_runs, expected):
    run, data = old_runs / "clip_run", old_runs / "train.npz"
    assert_printed(eval_json(cli("eval-clip", "--run", run, "--data", data)), expected["eval_clip"])

    resumed = cli(
        "train-clip", "--train", data, "--out", run, "--epochs", "3", *CLIP_SHAPE,
        "--checkpoint-every", "1", "--resume",
    )  # fmt: skip
    assert resumed.code == 0, resumed.err
    after = eval_json(cli("eval-clip", "--run", run, "--data", data))
    assert_printed(after, expected["eval_clip_after_resume_to_3_epochs"])


def test_an_old_prior_run_evaluates_on_prior_data_from_an_old_clip_run(cli, old_runs, expected):
    prior_data = old_runs / "prior_train.npz"
    made = cli(
        "prior-data", "--clip", old_runs / "clip_run", "--data", old_runs / "train.npz",
        "--out", prior_data,
    )  # fmt: skip
    assert made.code == 0, made.err
    metrics = eval_json(cli("eval-prior", "--run", old_runs / "prior_run", "--data", prior_data))
    assert_printed(metrics, expected["eval_prior"])


def test_old_runs_export_the_same_tensors(cli, old_runs, expected, tmp_path):
    out = tmp_path / "export"
    result = cli(
        "export", "--clip", old_runs / "clip_run", "--prior", old_runs / "prior_run", "--out", out
    )
    assert result.code == 0, result.err
    for name in ("avclip", "audio_prior"):
        tensors = load_file(out / f"{name}.safetensors")
        digests = {
            key: hashlib.sha256(value.tobytes()).hexdigest() for key, value in tensors.items()
        }
        assert digests == expected[f"export_{name}_sha256"], name
