"""Where a search lives: an Optuna study, shared by every process that runs the same sweep.

``--storage`` names the store: none, an embedded SQLite file inside ``SWEEP/``; a path ending
in ``.log``, Optuna's journal file (no server; for a shared filesystem); any other text, an
SQLAlchemy URL for Optuna's RDB storage (``sqlite:///``, ``postgresql://``, ``mysql://``).

A trial is trained by one process at a time, and a killed process's trials are taken over:
- on a database (the embedded store too), by Optuna's heartbeat: each held trial's process
  records one several times per ``takeover`` seconds (``--takeover-after``); one silent that
  long is failed and enqueued again with its parameters (``RetryHeartbeatStaleTrialCallback``),
  and the process that asks the copy trains on in the first trial's run directory, from its
  last checkpoint;
- on a journal file, which has no heartbeat, by the claim lock: the process that asks a trial
  holds ``SWEEP/claims/tNNN.lock`` while it trains it, and a trial still marked running whose
  claim is free (its process died; the kernel dropped the lock) and which was asked at least
  ``takeover`` seconds ago (its asker claims it at once; the margin covers clocks that differ
  between machines) is taken over the same way.

The budget counts first tries only: a trial is beyond it when ``trials`` first tries were
numbered before it, and it is told failed at once (``beyond_budget``), never trained.
"""

import contextlib
import json
import threading
import time
import warnings
from pathlib import Path

from jaxclip.errors import UserInputError, first_line
from jaxclip.runlock import lock_run_dir

EMBEDDED_STORE = "study.db"
CLAIMS = "claims"
DEFAULT_TAKEOVER_SECONDS = 60
BEATS_PER_TAKEOVER = 6  # Heartbeats a live process records within one takeover period.
CREATE_ATTEMPTS = 3
BEYOND_BUDGET = "beyond_budget"
IDENTITY = "steve_audio_sweep"  # The study's user attribute: the sweep it belongs to.


def open_storage(option: str | None, out: Path, takeover: int = DEFAULT_TAKEOVER_SECONDS):
    """The Optuna storage ``--storage`` names (see the module's notes), or one line."""
    import optuna
    import sqlalchemy
    from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            if option and option.endswith(".log"):
                if not Path(option).parent.is_dir():
                    raise UserInputError(f"--storage {option}: its folder does not exist")
                return JournalStorage(JournalFileBackend(option))
            url = option or f"sqlite:///{Path(out).resolve() / EMBEDDED_STORE}"
            engine = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {}
            for attempt in range(CREATE_ATTEMPTS):
                try:
                    return RDBStorage(
                        url,
                        engine_kwargs=engine,
                        heartbeat_interval=max(1, takeover // BEATS_PER_TAKEOVER),
                        grace_period=takeover,
                        heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(
                            max_retry=None
                        ),
                    )
                except (sqlalchemy.exc.OperationalError, sqlalchemy.exc.IntegrityError):
                    # Processes that start together race to create a new store's tables;
                    # the loser finds them made a moment later. Any other cause persists.
                    if attempt == CREATE_ATTEMPTS - 1:
                        raise
                    time.sleep(1.0)
        except UserInputError:
            raise
        except Exception as error:  # The drivers' own errors: one line, whatever they are.
            raise UserInputError(
                f"--storage {option}: cannot be opened "
                f"({type(error).__name__}: {first_line(error)})"
            ) from None


def open_study(storage, name: str, identity: dict, sampler, pruner):
    """The study ``name`` on ``storage``, created where it is not; one that holds another
    sweep (another spec or data) is refused in one line."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(
        storage=storage,
        study_name=name,
        sampler=sampler,
        pruner=pruner,
        direction="minimize",
        load_if_exists=True,
    )
    mine = json.dumps(identity, sort_keys=True)
    if IDENTITY not in study.user_attrs:
        study.set_user_attr(IDENTITY, mine)
    # Read back from the storage: of two processes creating the study at once, the last
    # write stands, and the other process sees it here.
    if study.user_attrs[IDENTITY] != mine:
        raise UserInputError(
            f"--study {name}: this storage's study of that name holds another sweep (its spec "
            "or data differ); name another --study"
        )
    return study


def load_existing_study(storage, name: str):
    """The study ``name`` on ``storage``, which must exist (a reader creates nothing)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        return optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        raise UserInputError(f"--study {name}: no study of that name in this storage") from None


def frozen_of(trial):
    """An asked trial as its storage holds it (a taken-over one is already one)."""
    if hasattr(trial, "system_attrs"):
        return trial
    return trial.study._storage.get_trial(trial._trial_id)


def root_number(trial) -> int:
    """The number of the first try of a trial (a copy enqueued after a failure names it)."""
    import optuna
    from optuna.storages import RetryHeartbeatStaleTrialCallback

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        history = RetryHeartbeatStaleTrialCallback.retry_history(frozen_of(trial))
    return history[0] if history else trial.number


def is_first_try(trial) -> bool:
    return root_number(trial) == trial.number


def first_tries(study) -> list:
    """Every first try inside the budget's count, by number."""
    return sorted(
        (t for t in study.get_trials(deepcopy=False) if is_first_try(t)), key=lambda t: t.number
    )


def held_elsewhere(study, claims: "Claims") -> int:
    """Trials of the budget still running in other processes (or not yet taken over)."""
    from optuna.trial import TrialState

    running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING))
    return sum(1 for t in running if not is_beyond_budget(t) and t.number not in claims.held)


def is_beyond_budget(trial) -> bool:
    return bool(trial.user_attrs.get(BEYOND_BUDGET))


class Claims:
    """This process's claim locks on the trials it trains (``SWEEP/claims/``)."""

    def __init__(self, out: Path):
        self.folder = Path(out) / CLAIMS
        self.folder.mkdir(exist_ok=True)
        self.held = {}

    def take(self, number: int) -> bool:
        """Claims trial ``number`` (its first try's); False where a live process holds it."""
        try:
            lock = lock_run_dir(self.folder, lock_file=f"t{number:03d}.lock")
        except UserInputError:
            return False
        self.held[number] = lock
        return True

    def release(self, number: int) -> None:
        lock = self.held.pop(number, None)
        if lock:
            lock.release()


class Heartbeat:
    """Records the heartbeat of every trial this process holds, in a thread, on a storage
    that keeps them (a database); a no-op on a journal file."""

    def __init__(self, storage):
        from optuna.storages._heartbeat import is_heartbeat_enabled

        self.storage, self.trial_ids = storage, set()
        self.enabled = is_heartbeat_enabled(storage)
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        if self.enabled:
            self._thread = threading.Thread(target=self._beat, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread:
            self._thread.join()

    def _beat(self):
        while not self._stop.wait(self.storage.get_heartbeat_interval()):
            for trial_id in list(self.trial_ids):
                # A database's passing error (a lock, a dropped connection) must not end the beats.
                with contextlib.suppress(Exception):
                    self.storage.record_heartbeat(trial_id)

    def hold(self, trial) -> None:
        if self.enabled:
            self.storage.record_heartbeat(trial._trial_id)
            self.trial_ids.add(trial._trial_id)

    def drop(self, trial) -> None:
        self.trial_ids.discard(trial._trial_id)


def fail_stale_trials(study) -> None:
    """On a database, fails the trials whose process stopped beating (their copies wait)."""
    import optuna
    from optuna.storages._heartbeat import is_heartbeat_enabled

    if is_heartbeat_enabled(study._storage):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(study)


def orphans(study, claims: Claims, now, takeover: int) -> list:
    """On a journal file: trials still marked running whose claim no live process holds,
    asked ``takeover`` seconds ago or more; each is claimed here."""
    from optuna.storages._heartbeat import is_heartbeat_enabled
    from optuna.trial import TrialState

    if is_heartbeat_enabled(study._storage):
        return []
    taken = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        started = trial.datetime_start
        if is_beyond_budget(trial) or trial.number in claims.held:
            continue
        if started and (now() - started).total_seconds() >= takeover:
            if claims.take(root_number(trial)):
                taken.append(trial)
    return taken
