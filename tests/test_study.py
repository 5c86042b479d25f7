"""Where a search lives and how its trials are shared, on real Optuna storages in a temporary
folder and run directories written by hand: the storage ``--storage`` names, a study's
identity, first tries and their copies, claims, taking over a dead process's trial, the
budget, and what each trial's run directory tells the study."""

import datetime
import itertools
import json
import time
import types

import optuna
import pytest
import sqlalchemy
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.storages._heartbeat import BaseHeartbeat
from optuna.storages.journal import JournalStorage
from optuna.trial import TrialState

from experiments.sweep.searching import ask_batch, study_metric, tell, trial_settings
from experiments.sweep.study import (
    BEYOND_BUDGET,
    Claims,
    Heartbeat,
    fail_stale_trials,
    first_tries,
    held_elsewhere,
    is_beyond_budget,
    is_first_try,
    load_existing_study,
    open_storage,
    open_study,
    orphans,
    root_number,
)
from jaxclip.errors import UserInputError
from jaxclip.train.rundir import METRICS_FILE, RUN_FILE

optuna.logging.set_verbosity(optuna.logging.WARNING)
IDENTITY = {"spec": {"kind": "clip"}, "train_fingerprint": "f"}


def journal(tmp_path):
    return open_storage(str(tmp_path / "study.log"), tmp_path)


def study_on(storage, name="s", identity=IDENTITY):
    return open_study(storage, name, identity, optuna.samplers.RandomSampler(seed=0), None)


def spec_of(budget: int, batch: int, space=None) -> dict:
    return {
        "base": {"epochs": 2, "seed": 0},
        "val": "val.npz",
        "search": {
            "trials": budget,
            "batch": batch,
            "pruner": "none",
            "space": space or {"lr": {"log_uniform": [1e-4, 1e-2]}},
        },
    }


class Stopwatch:
    """A clock the test moves: ``now()`` is the start of trial ``number`` (default: the last
    trial started) plus ``offset`` seconds."""

    def __init__(self, study, offset: float, number: int | None = None):
        self.study, self.offset, self.number = study, offset, number

    def __call__(self):
        started = [t for t in self.study.get_trials() if t.datetime_start]
        if self.number is not None:
            started = [t for t in started if t.number == self.number]
        return max(t.datetime_start for t in started) + datetime.timedelta(seconds=self.offset)


def test_the_storage_option_names_the_store(tmp_path):
    assert isinstance(journal(tmp_path), JournalStorage)
    embedded = open_storage(None, tmp_path, takeover=12)
    assert isinstance(embedded, RDBStorage)
    assert embedded.url == f"sqlite:///{tmp_path.resolve() / 'study.db'}"
    assert (embedded.get_heartbeat_interval(), embedded.grace_period) == (2, 12)
    assert isinstance(
        embedded.get_heartbeat_stale_trial_callback(), RetryHeartbeatStaleTrialCallback
    )
    assert open_storage(None, tmp_path, takeover=3).get_heartbeat_interval() == 1
    url = f"sqlite:///{tmp_path / 'other.db'}"
    assert open_storage(url, tmp_path).url == url


def test_a_study_belongs_to_one_sweep(tmp_path):
    storage = journal(tmp_path)
    first = study_on(storage)
    assert json.loads(first.user_attrs["steve_audio_sweep"]) == IDENTITY
    assert study_on(storage)._study_id == first._study_id  # The same sweep joins it.
    with pytest.raises(UserInputError) as refused:
        study_on(storage, identity={**IDENTITY, "train_fingerprint": "g"})
    assert str(refused.value) == (
        "--study s: this storage's study of that name holds another sweep (its spec or data "
        "differ); name another --study"
    )
    assert study_on(storage, name="t", identity={"other": 1}).study_name == "t"


def test_a_reader_opens_only_a_study_that_exists(tmp_path):
    storage = journal(tmp_path)
    study_on(storage)
    assert load_existing_study(storage, "s").study_name == "s"
    with pytest.raises(UserInputError) as refused:
        load_existing_study(storage, "nope")
    assert str(refused.value) == "--study nope: no study of that name in this storage"


def test_a_copy_of_a_failed_trial_names_its_first_try(tmp_path):
    study = study_on(journal(tmp_path))
    first, second = study.ask(), study.ask()
    frozen = study.tell(first, state=TrialState.FAIL)
    RetryHeartbeatStaleTrialCallback()(study, frozen)  # As a stale heartbeat would.
    copy = study.ask()
    assert copy.number == 2 and root_number(copy) == 0 and not is_first_try(copy)
    assert root_number(second) == 1 and is_first_try(second)
    assert [t.number for t in first_tries(study)] == [0, 1]


def test_a_claim_is_one_processs_until_it_lets_go(tmp_path):
    mine, theirs = Claims(tmp_path), Claims(tmp_path)  # Two open files: two holders.
    assert mine.take(3) and not theirs.take(3) and 3 in mine.held
    mine.release(3)
    assert theirs.take(3) and 3 not in mine.held
    assert (tmp_path / "claims" / "t003.lock").is_file()


def test_a_running_trial_whose_claim_is_free_is_taken_over_once_its_time_is_up(tmp_path):
    study = study_on(journal(tmp_path))
    dead, alive = study.ask(), study.ask()
    holder = Claims(tmp_path)
    assert holder.take(alive.number)  # A live process's claim.
    claims = Claims(tmp_path)
    assert orphans(study, claims, Stopwatch(study, 9.0, dead.number), takeover=10) == []
    assert held_elsewhere(study, claims) == 2
    (taken,) = orphans(study, claims, Stopwatch(study, 10.0, dead.number), takeover=10)
    assert taken.number == dead.number and dead.number in claims.held
    assert held_elsewhere(study, claims) == 1
    again = Claims(tmp_path)  # Another process looking now finds it claimed.
    assert orphans(study, again, Stopwatch(study, 60.0), takeover=10) == []


def test_a_trial_beyond_the_budget_is_never_taken_over_nor_waited_for(tmp_path):
    study = study_on(journal(tmp_path))
    beyond = study.ask()
    beyond.set_user_attr(BEYOND_BUDGET, True)
    claims = Claims(tmp_path)
    assert orphans(study, claims, Stopwatch(study, 100.0), takeover=1) == []
    assert held_elsewhere(study, claims) == 0
    assert is_beyond_budget(study.get_trials()[0])


def test_a_database_leaves_takeovers_to_its_heartbeat(tmp_path):
    storage = open_storage(None, tmp_path, takeover=1)
    study = study_on(storage)
    claims = Claims(tmp_path)
    held = study.ask()
    with Heartbeat(storage) as heartbeat:
        assert heartbeat.enabled
        heartbeat.hold(held)
    assert orphans(study, claims, Stopwatch(study, 100.0), takeover=1) == []
    time.sleep(2.5)  # Past the grace period (SQLite's clock counts whole seconds), unbeaten.
    fail_stale_trials(study)
    states = {t.number: t.state for t in study.get_trials()}
    assert states == {0: TrialState.FAIL, 1: TrialState.WAITING}
    assert root_number(study.get_trials()[1]) == 0


def test_a_journal_has_no_heartbeat_to_keep(tmp_path):
    storage = journal(tmp_path)
    study = study_on(storage)
    with Heartbeat(storage) as heartbeat:
        heartbeat.hold(study.ask())
        assert not heartbeat.enabled and heartbeat.trial_ids == set()
    fail_stale_trials(study)  # Nothing to fail: a journal keeps no heartbeats.
    assert study.get_trials()[0].state == TrialState.RUNNING


def test_batches_stop_at_the_budget_and_claim_what_they_ask(tmp_path):
    storage = journal(tmp_path)
    study, claims = study_on(storage), Claims(tmp_path)
    with Heartbeat(storage) as heartbeat:
        sizes = [len(ask_batch(study, spec_of(5, 2), claims, heartbeat, 60)) for _ in range(4)]
    assert sizes == [2, 2, 1, 0]
    assert len(study.get_trials()) == 5 and sorted(claims.held) == [0, 1, 2, 3, 4]


def test_a_batch_takes_over_orphans_first(tmp_path):
    storage = journal(tmp_path)
    study = study_on(storage)
    study.ask()  # Asked by a process that died before its claim was released.
    claims = Claims(tmp_path)
    with Heartbeat(storage) as heartbeat:
        batch = ask_batch(study, spec_of(3, 2), claims, heartbeat, 1, now=Stopwatch(study, 5.0))
    assert [t.number for t in batch] == [0, 1]


def test_a_first_try_asked_past_the_budget_is_told_failed_not_trained(tmp_path):
    storage = journal(tmp_path)
    study = study_on(storage)
    for _ in range(2):  # Another process's two trials: the budget is spent.
        study.ask()
    study.enqueue_trial({})  # A trial waiting to be asked, as if two processes raced.
    claims = Claims(tmp_path)
    with Heartbeat(storage) as heartbeat:
        assert ask_batch(study, spec_of(2, 2), claims, heartbeat, 60) == []
    last = study.get_trials()[-1]
    assert last.state == TrialState.FAIL and last.user_attrs == {BEYOND_BUDGET: True}
    assert 2 not in claims.held


def test_each_distribution_draws_and_a_stored_trial_gets_its_values_back(tmp_path):
    study = study_on(journal(tmp_path))
    space = {
        "lr": {"log_uniform": [1e-4, 1e-2]},
        "weight_decay": {"uniform": [0.0, 0.1]},
        "num_layers": {"int": [2, 4]},
        "hidden_dim": {"choice": [16, 32]},
    }
    spec = spec_of(4, 1, space)
    trial = study.ask()
    settings = trial_settings(spec, trial)
    assert settings["epochs"] == 2 and settings["seed"] == 0
    assert 1e-4 <= settings["lr"] <= 1e-2 and 0.0 <= settings["weight_decay"] <= 0.1
    assert settings["num_layers"] in (2, 3, 4) and settings["hidden_dim"] in (16, 32)
    assert isinstance(settings["num_layers"], int) and isinstance(settings["lr"], float)
    assert trial.distributions["lr"].log and not trial.distributions["weight_decay"].log
    assert trial.params == {name: settings[name] for name in space}  # Stored by their names.
    taken_over = optuna.trial.Trial(study, trial._trial_id)
    assert trial_settings(spec, taken_over) == settings
    study.enqueue_trial({"lr": 1e-3, "weight_decay": 0.05, "num_layers": 3, "hidden_dim": 32})
    assert trial_settings(spec, study.ask()) == {
        "epochs": 2, "seed": 0, "lr": 1e-3, "weight_decay": 0.05, "num_layers": 3, "hidden_dim": 32,
    }  # fmt: skip


def run_dir_of(tmp_path, name: str, losses: list[float], **record) -> object:
    folder = tmp_path / name
    folder.mkdir()
    lines = [json.dumps({"epoch": e, "val_loss": v, "train_loss": 9.0}) for e, v in
             enumerate(losses, start=1)]  # fmt: skip
    (folder / METRICS_FILE).write_text("".join(line + "\n" for line in lines))
    (folder / RUN_FILE).write_text(json.dumps(record))
    return folder


def test_each_run_directory_tells_its_trial_its_result(tmp_path):
    study = study_on(journal(tmp_path))
    done, pruned, diverged = study.ask(), study.ask(), study.ask()
    done.report(0.9, 1)  # Reported by the pruner's judge during training.
    folder = run_dir_of(tmp_path, "done", [0.9, 0.7, 0.8], finished=True)
    assert tell(study, done, folder, "val_loss") == "done"
    stopped = {"stopped": {"epoch": 1, "why": "pruned"}}
    assert (
        tell(study, pruned, run_dir_of(tmp_path, "pruned", [1.5], **stopped), "val_loss")
        == "pruned"
    )
    broken = {"diverged": {"epoch": 2, "metric": "val_loss", "value": "nan"}}
    assert (
        tell(study, diverged, run_dir_of(tmp_path, "bad", [1.0], **broken), "val_loss")
        == "diverged"
    )
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL]
    assert trials[0].value == 0.7 and trials[0].intermediate_values == {1: 0.9, 2: 0.7, 3: 0.8}
    assert trials[1].intermediate_values == {1: 1.5}
    assert [t.user_attrs["status"] for t in trials] == ["done", "pruned", "diverged"]


def test_the_study_minimises_validation_loss_or_training_loss_without_a_validation_set():
    assert study_metric({"val": "val.npz"}) == "val_loss"
    assert study_metric({"val": None}) == "train_loss"


def test_an_unopenable_storage_says_why_in_one_line(tmp_path):
    with pytest.raises(UserInputError) as refused:
        open_storage("nonsense://", tmp_path)
    assert str(refused.value) == (
        "--storage nonsense://: cannot be opened (NoSuchModuleError: Can't load plugin: "
        "sqlalchemy.dialects:nonsense)"
    )
    missing = tmp_path / "no" / "study.log"
    with pytest.raises(UserInputError) as refused:
        open_storage(str(missing), tmp_path)
    assert str(refused.value) == f"--storage {missing}: its folder does not exist"


def test_the_heartbeat_is_a_whole_number_of_seconds_a_sixth_of_the_takeover(tmp_path):
    assert open_storage(None, tmp_path, takeover=9).get_heartbeat_interval() == 1


def test_a_study_keeps_its_sampler_and_pruner_and_reads_its_identity_in_any_key_order(tmp_path):
    storage = journal(tmp_path)
    sampler, pruner = optuna.samplers.RandomSampler(seed=1), optuna.pruners.NopPruner()
    study = open_study(storage, "s", {"b": 1, "a": 2}, sampler, pruner)
    assert study.sampler is sampler and study.pruner is pruner
    assert study.direction == optuna.study.StudyDirection.MINIMIZE
    assert open_study(storage, "s", {"a": 2, "b": 1}, sampler, pruner)._study_id == study._study_id


def test_finished_trials_are_neither_taken_over_nor_waited_for(tmp_path):
    study = study_on(journal(tmp_path))
    beyond, done, dead = study.ask(), study.ask(), study.ask()
    beyond.set_user_attr(BEYOND_BUDGET, True)
    study.tell(done, 1.0)
    claims = Claims(tmp_path)
    assert held_elsewhere(study, claims) == 1  # The dead one: nobody waits past the budget.
    taken = orphans(study, claims, Stopwatch(study, 100.0), takeover=1)
    assert [t.number for t in taken] == [dead.number]  # Past a beyond-budget one, not stopped.


def test_releasing_a_claim_not_held_is_nothing(tmp_path):
    Claims(tmp_path).release(7)


def test_a_live_process_keeps_its_trials_fresh(tmp_path):
    storage = open_storage(None, tmp_path, takeover=3)  # A heartbeat a second, 3 s of grace.
    study = study_on(storage)
    with Heartbeat(storage) as heartbeat:
        heartbeat.hold(study.ask())
        time.sleep(4.5)  # Stale without the thread's heartbeats; fresh with them.
        fail_stale_trials(study)
    assert study.get_trials()[0].state == TrialState.RUNNING


def test_a_dropped_trial_gets_no_more_heartbeats(tmp_path):
    storage = open_storage(None, tmp_path, takeover=3)  # A heartbeat a second, 3 s of grace.
    study = study_on(storage)
    with Heartbeat(storage) as heartbeat:
        trial = study.ask()
        heartbeat.hold(trial)
        heartbeat.drop(trial)
        assert heartbeat.trial_ids == set()
        time.sleep(4.5)  # Its one heartbeat, at hold, goes stale.
        fail_stale_trials(study)
    assert study.get_trials()[0].state == TrialState.FAIL


def test_a_store_that_cannot_be_opened_is_tried_three_times_a_second_apart(tmp_path):
    # SQLAlchemy's own connection event sees each try and the driver's arguments: SQLite
    # waits up to 60 s for another process's lock before it calls the database busy.
    tries = []

    def seen(dialect, record, cargs, cparams):
        tries.append((time.monotonic(), cparams.get("timeout")))

    missing = tmp_path / "no" / "study.db"
    sqlalchemy.event.listen(sqlalchemy.engine.Engine, "do_connect", seen)
    try:
        with pytest.raises(UserInputError) as refused:
            open_storage(f"sqlite:///{missing}", tmp_path)
    finally:
        sqlalchemy.event.remove(sqlalchemy.engine.Engine, "do_connect", seen)
    assert str(refused.value) == (
        f"--storage sqlite:///{missing}: cannot be opened (OperationalError: "
        "(sqlite3.OperationalError) unable to open database file)"
    )
    assert [timeout for _, timeout in tries] == [60, 60, 60]
    gaps = [later - earlier for (earlier, _), (later, _) in itertools.pairwise(tries)]
    assert all(1.0 <= gap < 1.8 for gap in gaps), gaps


def test_the_embedded_store_waits_a_minute_for_a_lock(tmp_path):
    storage = open_storage(None, tmp_path)
    with storage.engine.connect() as connection:
        busy = connection.exec_driver_sql("PRAGMA busy_timeout").scalar_one()
    assert busy == 60_000  # Milliseconds, as SQLite reports it.


class FlakyStore(BaseHeartbeat):
    """A database whose first heartbeat write fails, as a locked one's would."""

    def __init__(self):
        self.beats = []

    def record_heartbeat(self, trial_id):
        self.beats.append(trial_id)
        if len(self.beats) == 2:  # The thread's first beat; the first is hold's own.
            raise RuntimeError("database is locked")

    def get_heartbeat_interval(self):
        return 0.05

    def _get_stale_trial_ids(self, study_id):
        return []

    def get_heartbeat_stale_trial_callback(self):
        return None


def test_a_failed_heartbeat_write_does_not_end_the_heartbeats(tmp_path):
    store = FlakyStore()
    with Heartbeat(store) as heartbeat:
        heartbeat.hold(types.SimpleNamespace(_trial_id=7))  # What a held trial shows it.
        time.sleep(0.5)
    assert len(store.beats) >= 4 and set(store.beats) == {7}
