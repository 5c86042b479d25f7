"""One process's search loop on a real Optuna study in a temporary folder, with a pruner whose
verdict the test sets: the judge that reports each epoch's value and passes the verdict on, a
batch trained group by group and told from its run directories, and the wait on a trial that
another holder keeps."""

import datetime
import re
import sqlite3
import threading
import time
import types
import warnings

import optuna
import pytest
from optuna.pruners import BasePruner
from optuna.samplers import RandomSampler
from optuna.trial import TrialState

from experiments.sweep.kinds import load_kind_data
from experiments.sweep.searching import ask_batch, pruning_judge, run_search, train_batch
from experiments.sweep.spec import load_spec
from experiments.sweep.study import BEYOND_BUDGET, Claims, Heartbeat, open_storage, open_study
from jaxclip.errors import UserInputError
from jaxclip.fileio import read_json
from jaxclip.train.rundir import RUN_FILE, read_metrics
from tests.test_search import TINY

optuna.logging.set_verbosity(optuna.logging.WARNING)


class Verdict(BasePruner):
    """A pruner that prunes whatever it is asked about, or nothing."""

    def __init__(self, prunes: bool):
        self.prunes = prunes

    def prune(self, study, trial) -> bool:
        return self.prunes


def journal_study(folder, prunes: bool = False, name: str = "s"):
    storage = open_storage(str(folder / "study.log"), folder)
    return storage, open_study(storage, name, {}, RandomSampler(seed=0), Verdict(prunes))


def test_the_judge_reports_each_value_and_passes_the_pruners_verdict_on(tmp_path):
    line = {"val_loss": 0.123456, "train_loss": 2.5}
    for prunes, why in ((False, None), (True, "pruned by median after epoch 2 (val_loss 0.1235)")):
        _, study = journal_study(tmp_path, prunes, name=f"prunes {prunes}")
        judge = pruning_judge({"t000": study.ask()}, "val_loss", "median")
        assert judge("t000", 2, line) == why
        assert study.trials[0].intermediate_values == {2: 0.123456}
    _, study = journal_study(tmp_path, name="no validation set")
    pruning_judge({"t000": study.ask()}, "train_loss", "median")("t000", 3, line)
    assert study.trials[0].intermediate_values == {3: 2.5}


def write_search(folder, text: str, base: str = TINY):
    (folder / "spec.toml").write_text(base + text)
    spec = load_spec(folder / "spec.toml")
    data = load_kind_data("clip", folder / "train.npz"), load_kind_data("clip", folder / "val.npz")
    return spec, (*data, (None, None))


def options(**given):
    return types.SimpleNamespace(
        **{"max_parallel": None, "tensorboard": None, "takeover_after": 60, **given}
    )


SHAPES = "epochs = 2\ntrials = 3\nbatch = 3\n[search]\nhidden_dim = { choice = [16, 32] }\n"
SHAPES += "lr = { log_uniform = [1e-4, 1e-2] }\n"


def test_a_batch_trains_group_by_group_and_each_trial_is_told_its_runs_result(
    data_dir, tmp_path, capsys
):
    spec, data = write_search(data_dir, SHAPES, TINY.replace("hidden_dim = 16\n", ""))
    storage, study = journal_study(tmp_path)
    for hidden, lr in ((16, 1e-3), (32, 1e-3), (16, 3e-3)):
        study.enqueue_trial({"hidden_dim": hidden, "lr": lr})
    batch = ask_batch(study, spec, Claims(tmp_path), Heartbeat(storage), takeover=60)
    train_batch(study, spec, batch, data, tmp_path, options(max_parallel=1,
                tensorboard=str(tmp_path / "tb")), "batch 7")  # fmt: skip
    compiled = re.findall(
        r"(batch 7 group \d/\d): compiled one epoch of (\d) trial", capsys.readouterr().err
    )
    # Shapes 16, 16 are group 1, one trial a program (--max-parallel 1); shape 32 is group 2.
    assert compiled == [
        ("batch 7 group 1/2", "1"),
        ("batch 7 group 1/2", "1"),
        ("batch 7 group 2/2", "1"),
    ]
    for trial in study.trials:
        run_dir = tmp_path / "trials" / f"t{trial.number:03d}"
        losses = {r["epoch"]: r["val_loss"] for r in read_metrics(run_dir)}
        assert (
            read_json(run_dir / RUN_FILE)["config"]["model"]["audio"]["hidden_dim"]
            == (trial.params["hidden_dim"])
        )
        assert trial.state == TrialState.COMPLETE and trial.value == min(losses.values())
        assert trial.intermediate_values == losses and set(losses) == {1, 2}
        assert trial.user_attrs["status"] == "done"
    assert sorted(p.name for p in (tmp_path / "tb").iterdir()) == ["t000", "t001", "t002"]


def test_a_pruned_trial_stops_after_the_epoch_its_pruner_judged(data_dir, tmp_path):
    spec, data = write_search(
        data_dir, 'epochs = 3\ntrials = 1\nbatch = 1\npruner = "halving"\n[search]\n'
        "lr = { log_uniform = [1e-4, 1e-2] }\n"
    )  # fmt: skip
    storage, study = journal_study(tmp_path, prunes=True)
    batch = ask_batch(study, spec, Claims(tmp_path), Heartbeat(storage), takeover=60)
    train_batch(study, spec, batch, data, tmp_path, options(), "pruned")
    run_dir = tmp_path / "trials" / "t000"
    (record,) = read_metrics(run_dir)
    assert read_json(run_dir / RUN_FILE)["stopped"] == {
        "epoch": 1,
        "why": f"pruned by halving after epoch 1 (val_loss {record['val_loss']:.4g})",
    }
    assert study.trials[0].state == TrialState.PRUNED


def test_a_process_with_nothing_to_ask_waits_on_the_trial_another_holds(data_dir, tmp_path, capsys):
    spec, data = write_search(
        data_dir, "epochs = 1\ntrials = 3\nbatch = 1\n[search]\n"
        "lr = { log_uniform = [1e-4, 1e-2] }\n"
    )  # fmt: skip
    storage, study = journal_study(tmp_path)
    held, other = study.ask(), Claims(tmp_path)  # Another process's trial, claimed.
    assert other.take(held.number)

    def finish_it():  # Two seconds after this process has trained its own two trials.
        while sum(t.state == TrialState.COMPLETE for t in study.get_trials()) < 2:
            time.sleep(0.1)
        time.sleep(2.0)
        study.tell(held, 1.0)
        other.release(held.number)

    finisher = threading.Thread(target=finish_it)
    finisher.start()
    batches = run_search(study, storage, spec, data, tmp_path, options(takeover_after=1))
    told = study.get_trials()[0].state  # Read as run_search returns.
    finisher.join()
    printed = capsys.readouterr().err.splitlines()
    assert batches == 2 and told == TrialState.COMPLETE  # It waited for the other's trial.
    assert "search batch 1: t001" in printed and "search batch 2: t002" in printed
    waiting = "search: waiting on 1 trials that other processes hold (one whose process dies is "
    assert printed.count(waiting + "taken over)") == 1  # Said once however often it looks.
    mine = Claims(tmp_path)
    assert all(mine.take(number) for number in (0, 1, 2))  # Each claim was let go.


@pytest.mark.parametrize("takeover", [1, 60])
def test_a_waiting_process_looks_again_after_its_takeover_time_or_five_seconds(
    data_dir, tmp_path, takeover
):
    spec, data = write_search(
        data_dir, "epochs = 1\ntrials = 1\nbatch = 1\n[search]\n"
        "lr = { log_uniform = [1e-4, 1e-2] }\n"
    )  # fmt: skip
    storage, study = journal_study(tmp_path)
    held, other = study.ask(), Claims(tmp_path)
    other.take(held.number)
    threading.Timer(0.5, lambda: (study.tell(held, 1.0), other.release(held.number))).start()
    started = time.monotonic()
    assert run_search(study, storage, spec, data, tmp_path, options(takeover_after=takeover)) == 0
    # Told at 0.5 s, the trial ends the wait at the next look.
    every = min(takeover, 5)
    assert every <= time.monotonic() - started < every + 1.5


LR = "[search]\nlr = { log_uniform = [1e-4, 1e-2] }\n"


def asked(data_dir, tmp_path, text: str, base: str = TINY):
    spec, data = write_search(data_dir, text, base)
    storage, study = journal_study(tmp_path)
    batch = ask_batch(study, spec, Claims(tmp_path), Heartbeat(storage), takeover=60)
    return spec, data, study, batch


def test_orphans_beyond_a_batch_are_let_go_for_another_process_to_take(tmp_path):
    storage, study = journal_study(tmp_path)
    for _ in range(2):
        study.ask()  # Asked by a process that died holding them.
    claims = Claims(tmp_path)
    later = lambda: datetime.datetime.now() + datetime.timedelta(minutes=5)  # noqa: E731
    spec = {"search": {"trials": 2, "batch": 1}}
    (taken,) = ask_batch(study, spec, claims, Heartbeat(storage), 60, now=later)
    assert sorted(claims.held) == [taken.number]


def test_a_batch_on_a_database_asks_and_refuses_past_the_budget_without_optunas_warnings(
    tmp_path,
):
    storage = open_storage(None, tmp_path, takeover=60)  # The embedded store, with heartbeats.
    study = open_study(storage, "s", {}, RandomSampler(seed=0), None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for _ in range(2):  # Another process's two trials: the budget is spent.
            study.ask()
    study.enqueue_trial({})  # A trial waiting to be asked, as if two processes raced.
    with warnings.catch_warnings():
        # Optuna warns of an ask outside Study.optimize on a store with heartbeats, and of a
        # trial told neither a value nor a state.
        warnings.simplefilter("error", UserWarning)
        spec = {"search": {"trials": 2, "batch": 2}}
        assert ask_batch(study, spec, Claims(tmp_path), Heartbeat(storage), 60) == []
    last = study.trials[-1]
    assert last.state == TrialState.FAIL and last.user_attrs == {BEYOND_BUDGET: True}


def test_a_batch_its_training_set_cannot_fill_is_refused_before_any_trial_is_written(
    data_dir, tmp_path
):
    base = TINY.replace("batch_size = 64", "batch_size = 400")  # 300 training rows.
    spec, data, study, batch = asked(data_dir, tmp_path, "epochs = 1\ntrials = 1\n" + LR, base)
    with pytest.raises(UserInputError, match="^train.npz: ") as refused:
        train_batch(study, spec, batch, data, tmp_path, options(), "b")
    assert "400" in str(refused.value) and not (tmp_path / "trials").exists()
    # 200 rows a batch fill the training set (300) once, whatever the validation set holds.
    fits = tmp_path / "fits"
    fits.mkdir()
    base = TINY.replace("batch_size = 64", "batch_size = 200")
    spec, data, study, batch = asked(data_dir, fits, "epochs = 1\ntrials = 1\n" + LR, base)
    train_batch(study, spec, batch, data, fits, options(), "b")
    assert len(data[1]["audio"]) < 200 and study.trials[0].state == TrialState.COMPLETE


def test_a_batch_asked_again_finds_its_trials_trained_and_tells_their_results(
    data_dir, tmp_path, capsys
):
    spec, data, first, batch = asked(data_dir, tmp_path, "epochs = 1\ntrials = 2\nbatch = 2\n" + LR)
    train_batch(first, spec, batch, data, tmp_path, options(), "first")
    capsys.readouterr()
    again = open_study(open_storage(str(tmp_path / "again.log"), tmp_path), "again", {},
                       RandomSampler(seed=0), Verdict(False))  # fmt: skip
    for trial in first.trials:
        again.enqueue_trial(trial.params)
    batch = ask_batch(again, spec, Claims(tmp_path), Heartbeat(None), takeover=60)
    train_batch(again, spec, batch, data, tmp_path, options(), "again")
    assert "again group" not in capsys.readouterr().err  # Nothing left to train.
    assert [t.value for t in again.trials] == [t.value for t in first.trials]


def test_a_diverged_trial_is_told_failed_without_a_value(data_dir, tmp_path):
    text = "epochs = 2\ntrials = 1\n[search]\nlr = { log_uniform = [1e3, 1e4] }\n"
    spec, data, study, batch = asked(data_dir, tmp_path, text)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # Optuna warns of a trial told nothing.
        train_batch(study, spec, batch, data, tmp_path, options(), "diverging")
    (trial,) = study.trials
    assert trial.state == TrialState.FAIL and trial.user_attrs["status"] == "diverged"


def test_a_search_on_a_database_records_the_heartbeat_of_each_trial_it_holds(
    data_dir, tmp_path, capsys
):
    spec, data = write_search(data_dir, "epochs = 1\ntrials = 2\nbatch = 2\n" + LR)
    storage = open_storage(None, tmp_path, takeover=60)  # The embedded SQLite store.
    study = open_study(storage, "s", {}, RandomSampler(seed=0), Verdict(False))
    assert run_search(study, storage, spec, data, tmp_path, options()) == 1
    printed = capsys.readouterr().err
    assert "search batch 1: t000, t001\n" in printed  # The batch, then its one group.
    assert "search batch 1 group 1/1: compiled one epoch of 2 trials" in printed
    with sqlite3.connect(tmp_path / "study.db") as db:  # Read as the database holds it.
        beating = {row[0] for row in db.execute("SELECT trial_id FROM trial_heartbeats")}
    assert beating == {t._trial_id for t in study.trials}
