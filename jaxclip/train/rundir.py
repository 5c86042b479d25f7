"""Run directories: ``run.json`` (kind, configs, data fingerprint, status), ``metrics.jsonl``
and ``checkpoints/{last,best}.npz``; ``RunDir``, one run's directory while it trains.

Crash consistency: each epoch's metrics line is appended *before* the checkpoint that covers
it is written, and a resume truncates the metrics to the checkpoint's epoch. So after any
crash the two agree, and a resumed run's metrics equal an uninterrupted run's.
"""

import contextlib
import dataclasses
import json
import math
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxclip.crash_hook import crash_point
from jaxclip.errors import UserInputError, field, option
from jaxclip.fileio import (
    STAGING_MARK,
    atomic_dir,
    check_out_dir,
    first_difference,
    nothing,
    read_json,
    write_json_atomic,
    write_text_atomic,
)
from jaxclip.parallel.distributed import is_main_process
from jaxclip.runlock import is_unlocked, lock_run_dir, raise_if_locked
from jaxclip.train.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint

RUN_FILE = "run.json"
METRICS_FILE = "metrics.jsonl"
NO_VALIDATION = "none"  # A run's val_fingerprint when it has no validation data.
DIVERGED = "diverged"  # run.json's record of the epoch whose loss was not finite.
STOPPED = "stopped"  # run.json's record of an early stop: its epoch and why (a sweep's pruner).
# How a divergence names the loss that was not finite.
LOSS_WORDS = {"train_loss": "training loss", "val_loss": "validation loss"}


def checkpoint_path(run_dir, which: str = "last") -> Path:
    return Path(run_dir) / "checkpoints" / f"{which}.npz"


def check_new_run_dir(run_dir) -> None:
    """A new run needs a missing or empty directory; an empty one is removed (the run is built
    beside it and renamed into place)."""
    advice = f"pass {option('resume')} to continue it or choose a new {option('out')}"
    run_dir = check_out_dir(run_dir, advice)
    if run_dir.is_dir():
        raise_if_locked(run_dir)
        check_out_dir(run_dir, advice, may_hold=nothing)
        run_dir.rmdir()


def remove_stale_staging(run_dir) -> None:
    """Removes what killed processes left of building this run; call before building one."""
    run_dir = Path(run_dir)
    if not run_dir.parent.is_dir():
        return
    for leftover in run_dir.parent.glob(f".{run_dir.name}{STAGING_MARK}*"):
        if leftover.is_dir() and is_unlocked(leftover):
            shutil.rmtree(leftover, ignore_errors=True)


def remove_stale_temporaries(run_dir) -> None:
    """Deletes half-written ``.NAME.*.tmp`` files a killed writer left; only under the lock."""
    run_dir = Path(run_dir)
    for folder in (run_dir, run_dir / "checkpoints"):
        if folder.is_dir():
            for leftover in folder.glob(".*.tmp"):
                leftover.unlink(missing_ok=True)


def read_run_record(run_dir) -> dict:
    """``run.json`` as a dict holding ``kind`` and a ``config`` dict; a clear error otherwise."""
    run_file = Path(run_dir) / RUN_FILE
    if not run_file.is_file():
        raise UserInputError(f"{run_dir}: not a run directory (no {RUN_FILE})")
    record = read_json(run_file)
    if not isinstance(record, dict):
        raise UserInputError(
            f"{run_file}: expected a JSON object, found {type(record).__name__}; "
            "not a run record of this tool"
        )
    for key, kind in (("kind", str), ("config", dict), ("data_fingerprint", str)):
        if not isinstance(record.get(key), kind):
            raise UserInputError(f"{run_file}: no valid {key!r}; not a run record of this tool")
    return record


def prepare_resume(run_dir, record: dict) -> dict:
    """Validates ``run_dir`` for resuming; returns its stored record.

    The run must be of the same kind, and its ``config``, ``data_fingerprint`` and (where it
    records one) ``val_fingerprint`` must equal this invocation's.
    """
    run_dir = check_out_dir(run_dir)
    if not (run_dir / RUN_FILE).is_file() or not checkpoint_path(run_dir).is_file():
        raise UserInputError(
            f"{run_dir}: {option('resume')} needs a run directory with a checkpoint"
        )
    stored = read_run_record(run_dir)
    if stored["kind"] != record["kind"]:
        raise UserInputError(f"{run_dir}: is a {stored['kind']!r} run, not {record['kind']!r}")
    if stored["config"] != record["config"]:
        where, then, now = first_difference(stored["config"], record["config"])
        raise UserInputError(
            f"{run_dir}: {option('resume')} config differs from the checkpoint's ({where}: "
            f"checkpoint {then!r}, now {now!r})"
        )
    if stored["data_fingerprint"] != record["data_fingerprint"]:
        raise UserInputError(
            f"{run_dir}: {option('resume')} training data differs from the checkpoint's "
            "(data fingerprint mismatch)"
        )
    # Runs written before validation was fingerprinted have no val_fingerprint: not checked.
    stored_val, val = stored.get("val_fingerprint"), record.get("val_fingerprint")
    if stored_val is not None and val is not None and stored_val != val:
        raise UserInputError(
            f"{run_dir}: {option('resume')} validation data differs from the run's "
            f"({_validation_name(stored_val)} then, {_validation_name(val)} now); its curve "
            f"and best epoch would mix two sets: resume with the same {option('val')}"
        )
    return stored


def _validation_name(fingerprint: str) -> str:
    return (
        "no validation set" if fingerprint == NO_VALIDATION else f"fingerprint {fingerprint[:12]}"
    )


def check_checkpoint_identity(meta: dict, record: dict, path) -> None:
    """A checkpoint must record the run it sits in: same kind, config and data fingerprint."""
    for key in ("kind", "config", "data_fingerprint"):
        if meta.get(key) != record.get(key):
            raise UserInputError(
                f"{path}: this checkpoint belongs to another run ({key} differs from "
                f"{RUN_FILE}'s); it was copied or mixed in from elsewhere"
            )


def write_run_record(run_dir, record: dict) -> None:
    write_json_atomic(Path(run_dir) / RUN_FILE, record)


def mark_diverged(run_dir, epoch: int, metric: str, value: float) -> None:
    """Records in ``run.json`` that ``epoch``'s ``metric`` was ``value`` (not finite), so a
    sweep's resume leaves the trial alone and a command that loads the run says why it
    cannot. The value is kept as text: strict JSON has no NaN."""
    record = read_json(Path(run_dir) / RUN_FILE)
    divergence = {"epoch": epoch, "metric": metric, "value": str(value)}
    write_run_record(run_dir, {**record, DIVERGED: divergence})


def stop_of(record: dict) -> dict | None:
    """A run record's early stop (``RunDir.stop``), or None for a run that was not stopped."""
    stop = record.get(STOPPED)
    return stop if isinstance(stop, dict) else None


def divergence_of(record: dict) -> dict | None:
    """A run record's divergence (``mark_diverged``), or None for a run that did not."""
    divergence = record.get(DIVERGED)
    return divergence if isinstance(divergence, dict) else None


def diverged_message(run_dir, divergence: dict) -> str:
    """What a run that diverged is: where it stopped, and its last finite checkpoint."""
    run_dir, last = Path(run_dir), checkpoint_path(run_dir)
    metric = divergence.get("metric")
    what = LOSS_WORDS.get(metric, metric)
    kept = f"; its last finite checkpoint is {last}"
    if last.is_file():
        kept += f" (epoch {read_checkpoint(last)[1]['epoch']})"
    return (
        f"{run_dir}: the run diverged at epoch {divergence.get('epoch')} (its {what} was "
        f"{divergence.get('value')}), so it has no final state{kept}"
    )


def load_finished_run(run_dir, kind: str) -> dict:
    """The run record of a finished run of ``kind`` (or one stopped early: its ``last`` is
    its final state, at the epoch it stopped); a clear error for anything else."""
    run_dir = Path(run_dir)
    record = read_run_record(run_dir)
    if record["kind"] != kind:
        raise UserInputError(f"{run_dir}: is a {record['kind']!r} run, expected a {kind!r} run")
    divergence = divergence_of(record)
    if divergence:
        raise UserInputError(diverged_message(run_dir, divergence))
    if not record.get("finished") and not stop_of(record):
        raise UserInputError(
            f"{run_dir}: the run has not finished; resume it with {option('resume')} first"
        )
    if not checkpoint_path(run_dir).is_file():
        raise UserInputError(f"{run_dir}: the run's checkpoint is missing")
    return record


def read_metrics(run_dir) -> list[dict]:
    """The per-epoch records. A torn last line (a crash mid-append) is dropped with a warning;
    any other bad line is an error naming it."""
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    try:
        lines = [line for line in path.read_text().splitlines() if line.strip()]
    except UnicodeDecodeError:
        raise UserInputError(f"{path}: not UTF-8 text") from None
    records = []
    for number, line in enumerate(lines, start=1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):
                print(f"warning: {path}: dropped a torn last line", file=sys.stderr)
                break
            raise UserInputError(f"{path}: line {number} is not valid JSON") from None
        if not isinstance(record, dict) or not isinstance(record.get("epoch"), int):
            raise UserInputError(f"{path}: line {number} has no integer 'epoch'")
        records.append({key: math.nan if v is None else v for key, v in record.items()})
    return records


def metrics_line(record: dict) -> str:
    """One strict JSON line: a NaN or infinite value is written as ``null`` (JSON has no NaN,
    and strict readers refuse Python's bare ``NaN``), which ``read_metrics`` reads back as
    NaN. Files written before, with bare ``NaN``, still read."""
    finite = {
        key: None if isinstance(value, float) and not math.isfinite(value) else value
        for key, value in record.items()
    }
    return json.dumps(finite, sort_keys=True, allow_nan=False) + "\n"


def write_metrics(run_dir, records: list[dict]) -> None:
    """Rewrites the whole file atomically (run start, and truncation on resume)."""
    text = "".join(metrics_line(record) for record in records)
    write_text_atomic(Path(run_dir) / METRICS_FILE, text)


def append_metrics(run_dir, record: dict) -> None:
    """Appends one epoch's line; O(1) per epoch, and flushed before its checkpoint is written."""
    path = Path(run_dir) / METRICS_FILE
    with open(path, "a") as handle:
        handle.write(metrics_line(record))


@contextlib.contextmanager
def configs_of(run_dir):
    """Turns a run record's config that does not fit this tool's dataclasses into one line."""
    try:
        yield
    except (TypeError, KeyError, ValueError, AttributeError) as error:
        raise UserInputError(
            f"{Path(run_dir) / RUN_FILE}: its config is not this tool's ({error})"
        ) from None


def load_run_checkpoint(run_dir, record: dict, template, which: str = "last"):
    """A run's checkpoint, checked to belong to the run (kind, config, data fingerprint)."""
    path = checkpoint_path(run_dir, which)
    state, meta = load_checkpoint(path, template)
    check_checkpoint_identity(meta, record, path)
    return state


def run_identity(record: dict) -> dict:
    """What a checkpoint records about its run, so a lone file still says what made it."""
    return {
        "kind": record["kind"],
        "config": record["config"],
        "data_fingerprint": record["data_fingerprint"],
    }


@dataclasses.dataclass(frozen=True)
class FitSpec:
    """What a run directory records of one kind of training run, epoch by epoch."""

    run_dir: Path
    epochs: int
    checkpoint_every: int
    samples_per_epoch: int
    learning_rate: float
    # state -> dict of validation metrics (host floats); None when there is no validation set.
    evaluate: Callable[[dict], dict] | None = None
    # state -> extra per-epoch fields such as the logit scale.
    describe: Callable[[dict], dict] = lambda state: {}
    # Metric to minimise for the ``best`` checkpoint (e.g. "val_loss"); None keeps only ``last``.
    select_best: str | None = None
    progress_label: str = "train"
    # Stored in every checkpoint beside the epoch: the run's config and data fingerprint.
    identity: dict = dataclasses.field(default_factory=dict)
    # Where each epoch's metrics also go as TensorBoard scalars (jaxclip.train.scalars).
    tensorboard_dir: Path | None = None


class DivergedEpoch(Exception):
    """An epoch whose training or validation loss was not finite (``RunDir.record_epoch``)."""

    def __init__(self, epoch: int, metric: str, value: float):
        super().__init__(f"epoch {epoch}: {LOSS_WORDS[metric]} is {value}")
        self.epoch, self.metric, self.value = epoch, metric, value


# The validation losses that diverge a run when they are not finite (the AV-CLIP's and the
# prior's ``val_loss``; the retrieval scores of a diverged model are merely low).
DIVERGING_VALIDATION = ("val_loss",)


@dataclasses.dataclass
class BestEpoch:
    """The best epoch so far: what ``last`` records of it (``meta``: value, epoch, metric),
    and its state until a checkpoint writes it.

    ``best.npz`` is written with ``last``, not at every improvement: early in a run almost
    every epoch improves, and a file per epoch is most of a short epoch's bookkeeping. A crash
    loses nothing resume needs, since a resumed run retrains and re-finds the epochs after
    ``last``. The held state is a device copy, because the next epoch donates the live one.
    """

    meta: dict = dataclasses.field(default_factory=dict)
    pending: dict | None = None

    def offer(self, metric: str | None, epoch: int, record: dict, state: dict) -> None:
        if metric and record[metric] < self.meta.get("value", math.inf):
            self.meta = {"value": record[metric], "epoch": epoch, "metric": metric}
            self.pending = jax.tree.map(jnp.copy, state)


class RunDir:
    """One run's directory while it trains: ``open`` it (new or resumed, under its lock),
    ``record_epoch`` each trained epoch (its metrics line, ``best`` and ``last`` when due),
    then ``finish``. The host loop (``jaxclip.train.trainer``) only calls these.

    ``record`` is the run's ``run.json``. With several processes, process 0 alone writes; the
    others open the run only to read their starting state.
    """

    def __init__(self, spec: FitSpec, record: dict, main: bool | None = None):
        self.spec, self.record = spec, record
        # Whether this process writes the run (process 0 does; by default, whether it is it).
        self.main = is_main_process() if main is None else main
        self.best = BestEpoch()
        self.saved_epoch = 0  # The epoch of ``last`` on disk.
        self.scalars = None  # The open ScalarLog while the run trains, if it has one.

    @property
    def path(self) -> Path:
        return self.spec.run_dir

    @contextlib.contextmanager
    def open(self, init_state: Callable[[], dict], *, resume: bool):
        """Starts a new run or resumes one; yields its state, holding the run's lock (and its
        TensorBoard log) until the block ends.

        Everything is validated before the first write, so a refused invocation writes
        nothing. A new run is built in a hidden sibling (run record, epoch-0 checkpoint, empty
        metrics) and renamed into place, so a failure there leaves no half-made run directory.
        """
        template = jax.eval_shape(init_state)
        if not self.main:
            if resume:
                yield self._resumed(template, prepare_resume(self.path, self.record))
            else:
                yield init_state()
            return
        if resume:
            lock = lock_run_dir(self.path) if self.path.is_dir() else None
            try:
                stored = prepare_resume(self.path, self.record)
                state = self._resumed(template, stored)
                remove_stale_temporaries(self.path)
                write_metrics(self.path, self._records)  # Drops lines past the checkpoint.
                # A resumed run trains on from its last checkpoint: an old divergence is history.
                kept = {k: v for k, v in stored.items() if k not in (DIVERGED, STOPPED)}
                write_run_record(self.path, {**kept, "epochs": self.spec.epochs, "finished": False})
                with self._scalars():
                    yield state
            finally:
                if lock:
                    lock.release()
            return
        check_new_run_dir(self.path)
        state = init_state()
        lock = self._create(state)
        try:
            with self._scalars():
                yield state
        finally:
            lock.release()

    def _resumed(self, template, stored: dict) -> dict:
        """Loads ``last`` and the metrics up to its epoch. Read-only: the checkpoint must belong
        to this run, and the run may not have fewer epochs than it, before anything changes."""
        path = checkpoint_path(self.path)
        state, meta = load_checkpoint(path, template)
        check_checkpoint_identity(meta, stored, path)
        if self.spec.epochs < meta["epoch"]:
            raise UserInputError(
                f"{self.path}: {field('epochs')} {self.spec.epochs} is fewer than the "
                f"{meta['epoch']} epochs its checkpoint has; a resumed run can only grow"
            )
        self._records = [r for r in read_metrics(self.path) if r["epoch"] <= meta["epoch"]]
        self.best, self.saved_epoch = BestEpoch(meta.get("best", {})), meta["epoch"]
        return jax.device_put(state)

    def _create(self, state: dict):
        """Builds the new run in a hidden sibling and renames it into place; returns its lock,
        whose open file moves with the folder."""
        remove_stale_staging(self.path)
        lock = None
        try:
            with atomic_dir(self.path) as staging:
                lock = lock_run_dir(staging, shown_as=self.path)
                write_run_record(
                    staging, {**self.record, "epochs": self.spec.epochs, "finished": False}
                )
                meta = {**run_identity(self.record), "epoch": 0, "best": {}}
                save_checkpoint(checkpoint_path(staging), state, meta)
                write_metrics(staging, [])
        except FileExistsError:
            lock.release()
            raise UserInputError(
                f"{self.path}: another process created this run meanwhile; "
                f"pass {option('resume')} to continue it or choose a new {option('out')}"
            ) from None
        except BaseException:
            if lock:
                lock.release()
            raise
        return lock

    @contextlib.contextmanager
    def _scalars(self):
        if self.spec.tensorboard_dir is None:
            yield
            return
        from jaxclip.train.scalars import ScalarLog

        self.scalars = ScalarLog(self.spec.tensorboard_dir, self.saved_epoch + 1)
        try:
            yield
        finally:
            self.scalars.close()
            self.scalars = None

    def record_epoch(self, epoch: int, train: dict, state: dict, seconds: float) -> dict:
        """A trained epoch's bookkeeping: its metrics line and its checkpoints; returns the line.

        A non-finite training loss, or a non-finite validation loss, writes nothing of the
        epoch, only the best epoch held since the last checkpoint (so the last good
        checkpoint and its best stay) and the divergence in ``run.json``; then raises
        ``DivergedEpoch``. The line goes in before the checkpoint that covers it, and a resume
        truncates the file to the checkpoint's epoch, so a crash anywhere leaves the two
        agreeing; ``best`` goes in before the ``last`` that names it.
        """
        record = None
        if math.isfinite(train["loss"]):
            record = self._epoch_line(epoch, train, state, seconds)
        bad = ("train_loss", train["loss"]) if record is None else _diverging_validation(record)
        if bad:
            self.write_best()
            mark_diverged(self.path, epoch, *bad)
            raise DivergedEpoch(epoch, *bad)
        append_metrics(self.path, record)
        if self.scalars is not None:
            self.scalars.write(record)
        crash_point("metrics-appended", epoch)
        self.best.offer(self.spec.select_best, epoch, record, state)
        if self.is_checkpoint_epoch(epoch):
            self._save_last(epoch, state)
            crash_point("checkpoint-renamed", epoch)
        return record

    def _save_last(self, epoch: int, state: dict) -> None:
        """``last`` at ``epoch``, after the best it names."""
        self.write_best()
        meta = {**self.spec.identity, "epoch": epoch, "best": self.best.meta}
        save_checkpoint(checkpoint_path(self.path), state, meta)
        self.saved_epoch = epoch

    def _epoch_line(self, epoch: int, train: dict, state: dict, seconds: float) -> dict:
        """One line of ``metrics.jsonl``: training means, validation, extras, timing."""
        spec = self.spec
        return {
            "epoch": epoch,
            **{f"train_{key}": value for key, value in train.items()},
            **(spec.evaluate(state) if spec.evaluate else {}),
            **spec.describe(state),
            "lr": spec.learning_rate,
            "samples_per_s": spec.samples_per_epoch / seconds,
            "epoch_seconds": seconds,
        }

    def write_best(self) -> None:
        """Writes a held best state to ``best.npz`` (nothing when there is none)."""
        if self.best.pending is not None:
            meta = {**self.spec.identity, "epoch": self.best.meta["epoch"]}
            save_checkpoint(checkpoint_path(self.path, "best"), self.best.pending, meta)
            self.best.pending = None

    def is_checkpoint_epoch(self, epoch: int) -> bool:
        return epoch % self.spec.checkpoint_every == 0 or epoch == self.spec.epochs

    def finish(self) -> None:
        write_run_record(self.path, {**self.record, "epochs": self.spec.epochs, "finished": True})

    def stop(self, epoch: int, state: dict, why: str) -> None:
        """Ends the run early after ``epoch`` (booked by ``record_epoch``): ``last`` (and a held
        best) written at it, so it loads and evaluates as any run's, and ``run.json`` saying
        where and why. A sweep's resume leaves it alone; a run's ``--resume`` trains it on."""
        if self.saved_epoch != epoch:
            self._save_last(epoch, state)
        record = {**self.record, "epochs": self.spec.epochs, "finished": False}
        write_run_record(self.path, {**record, STOPPED: {"epoch": epoch, "why": why}})


def _diverging_validation(record: dict) -> tuple[str, float] | None:
    for metric in DIVERGING_VALIDATION:
        if metric in record and not math.isfinite(record[metric]):
            return metric, record[metric]
    return None
