"""Many processes on one study, as many machines would run it: real ``steve-audio sweep``
processes started together on the embedded store and on a journal file share the budget, train
no trial twice, and each trial equals its single run bitwise (one device a process); a process
killed with SIGKILL mid-trial loses nothing, since another takes its trial over."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest

from experiments.main import main
from jaxclip.crash_hook import CRASH_ENV
from jaxclip.train.rundir import read_metrics
from tests.test_search import search_spec
from tests.test_sweep import params_of, write_spec

ROOT = Path(__file__).resolve().parents[1]
SHARED = search_spec(trials=6, batch=1, seed=5, checkpoint_every=1)
BATCH_LINE = re.compile(r"^search batch \d+: (t\d{3})$", re.MULTILINE)


def start(spec: Path, out: Path, *options: str, env_extra=None) -> subprocess.Popen:
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", **(env_extra or {})}
    code = "import sys; from experiments.main import main; sys.exit(main(sys.argv[1:]))"
    command = [sys.executable, "-c", code, "sweep", str(spec), "--out", str(out),
               "--cpu-devices", "1", *options]  # fmt: skip
    return subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def finish(process: subprocess.Popen) -> tuple[int, str]:
    _, err = process.communicate(timeout=600)
    return process.returncode, err


def study_of(out: Path, storage: str | None):
    url = storage or f"sqlite:///{out / 'study.db'}"
    if url.endswith(".log"):
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        url = JournalStorage(JournalFileBackend(url))
    return optuna.load_study(study_name=out.name, storage=url)


def assert_each_trial_is_its_single_run(data_dir, out: Path, study) -> None:
    by_number = {trial.number: trial for trial in study.get_trials()}
    for row in json.loads((out / "results.json").read_text()):
        trial = by_number[int(row["trial"][1:])]  # The first try, whose folder it is.
        single = data_dir / f"{out.name}-alone-{trial.number}"
        assert main(["train-clip", "--train", str(data_dir / "train.npz"), "--val",
                     str(data_dir / "val.npz"), "--out", str(single), "--epochs", "3",
                     "--batch-size", "64", "--hidden-dim", "16", "--num-layers", "2",
                     "--checkpoint-every", "1", "--seed", "5", "--lr", repr(trial.params["lr"]),
                     "--weight-decay", repr(trial.params["weight_decay"])]) == 0  # fmt: skip
        got = params_of(out / "trials" / f"t{trial.number:03d}")
        for key, value in params_of(single).items():
            np.testing.assert_array_equal(got[key], value, err_msg=f"t{trial.number:03d} {key}")


@pytest.mark.parametrize("store", ["embedded", "journal"])
def test_three_processes_share_one_study_and_train_each_trial_once(data_dir, store):
    spec = write_spec(data_dir, SHARED, name=f"shared-{store}.toml")
    out = data_dir / f"shared-{store}"
    storage = str(data_dir / f"shared-{store}.log") if store == "journal" else None
    options = ("--storage", storage) if storage else ()
    processes = [start(spec, out, *options) for _ in range(3)]
    results = [finish(process) for process in processes]
    assert [code for code, _ in results] == [0, 0, 0], [err[-2000:] for _, err in results]
    trained = [BATCH_LINE.findall(err) for _, err in results]
    every = [name for names in trained for name in names]
    assert sorted(every) == [f"t{i:03d}" for i in range(6)]  # The budget, none twice.
    study = study_of(out, storage)
    counted = [t for t in study.get_trials() if not t.user_attrs.get("beyond_budget")]
    assert sorted(t.number for t in counted) == list(range(6))
    assert {t.state for t in counted} == {optuna.trial.TrialState.COMPLETE}
    rows = json.loads((out / "results.json").read_text())
    assert sorted(row["trial"] for row in rows) == sorted(every)
    assert_each_trial_is_its_single_run(data_dir, out, study)


@pytest.mark.parametrize("store", ["embedded", "journal"])
def test_a_killed_process_loses_no_trial_and_its_trial_is_taken_over(data_dir, store):
    text = SHARED.replace("trials = 6", "trials = 3")
    spec = write_spec(data_dir, text, name=f"killed-{store}.toml")
    out = data_dir / f"killed-{store}"
    storage = str(data_dir / f"killed-{store}.log") if store == "journal" else None
    options = ("--takeover-after", "2", *(("--storage", storage) if storage else ()))
    doomed = start(spec, out, *options, env_extra={CRASH_ENV: "checkpoint-renamed:2"})
    code, err = finish(doomed)
    assert code == -9, err[-2000:]
    (lost,) = BATCH_LINE.findall(err)  # Killed in its first trial, after epoch 2's checkpoint.
    assert [r["epoch"] for r in read_metrics(out / "trials" / lost)] == [1, 2]
    survivor = start(spec, out, *options)
    code, err = finish(survivor)
    assert code == 0, err[-2000:]
    assert lost in BATCH_LINE.findall(err)
    # Trained on from its checkpoint: its epochs once each, and its single run's result.
    assert [r["epoch"] for r in read_metrics(out / "trials" / lost)] == [1, 2, 3]
    rows = json.loads((out / "results.json").read_text())
    # On a database the dead trial's copy takes a number of its own, so the first tries'
    # numbers skip it; on a journal the trial itself is taken over.
    names = sorted(row["trial"] for row in rows)
    assert len(names) == 3 and lost in names
    if store == "journal":
        assert names == ["t000", "t001", "t002"]
    assert {row["status"] for row in rows} == {"done"}
    assert_each_trial_is_its_single_run(data_dir, out, study_of(out, storage))
