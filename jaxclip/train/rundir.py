"""Run directories: ``run.json`` (kind, configs, data fingerprint, status), ``metrics.jsonl``
and ``checkpoints/{last,best}.npz``.

Crash consistency: each epoch's metrics line is appended *before* the checkpoint that covers
it is written, and a resume truncates the metrics to the checkpoint's epoch. So after any
crash the two agree, and a resumed run's metrics equal an uninterrupted run's.
"""

import contextlib
import json
import math
import shutil
import sys
from pathlib import Path

from jaxclip.errors import UserInputError, option
from jaxclip.fileio import (
    check_out_dir,
    first_difference,
    read_json,
    write_json_atomic,
    write_text_atomic,
)
from jaxclip.runlock import is_unlocked, raise_if_locked
from jaxclip.train.checkpoint import load_checkpoint, read_checkpoint

RUN_FILE = "run.json"
METRICS_FILE = "metrics.jsonl"
NO_VALIDATION = "none"  # A run's val_fingerprint when it has no validation data.
STAGING_MARK = ".new-"  # A new run is built in ``.RUN.new-PID`` and renamed into place.
DIVERGED = "diverged"  # run.json's record of the epoch whose loss was not finite.
# How a divergence names the loss that was not finite.
LOSS_WORDS = {"train_loss": "training loss", "val_loss": "validation loss"}


def checkpoint_path(run_dir, which: str = "last") -> Path:
    return Path(run_dir) / "checkpoints" / f"{which}.npz"


def staging_dir(run_dir, pid: int) -> Path:
    run_dir = Path(run_dir)
    return run_dir.parent / f".{run_dir.name}{STAGING_MARK}{pid}"


def check_new_run_dir(run_dir) -> None:
    """A new run needs a missing or empty directory; an empty one is removed (the run is built
    beside it and renamed into place)."""
    run_dir = check_out_dir(run_dir)
    if run_dir.is_dir():
        raise_if_locked(run_dir)
        if any(run_dir.iterdir()):
            raise UserInputError(
                f"{run_dir}: already exists and is not empty; pass {option('resume')} to continue "
                f"it or choose a new {option('out')}"
            )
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
    """The run record of a finished run of ``kind``; a clear error for anything else."""
    run_dir = Path(run_dir)
    record = read_run_record(run_dir)
    if record["kind"] != kind:
        raise UserInputError(f"{run_dir}: is a {record['kind']!r} run, expected a {kind!r} run")
    divergence = divergence_of(record)
    if divergence:
        raise UserInputError(diverged_message(run_dir, divergence))
    if not record.get("finished"):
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
