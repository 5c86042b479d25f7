"""Run directories: ``run.json`` (kind, configs, data fingerprint, status), ``metrics.jsonl``
and ``checkpoints/{last,best}.npz``.
"""

import json
from pathlib import Path

from jaxclip.errors import UserInputError
from jaxclip.fileio import read_json, write_json_atomic, write_text_atomic

RUN_FILE = "run.json"
METRICS_FILE = "metrics.jsonl"


def checkpoint_path(run_dir, which: str = "last") -> Path:
    return Path(run_dir) / "checkpoints" / f"{which}.npz"


def prepare_run_dir(run_dir, record: dict, *, resume: bool) -> dict | None:
    """Validates ``run_dir`` for a new or resumed run; returns the stored record on resume.

    A new run needs a missing or empty directory. A resumed run needs a run of the same kind
    whose ``config`` and ``data_fingerprint`` equal this invocation's.
    """
    run_dir = Path(run_dir)
    run_file = run_dir / RUN_FILE
    if run_dir.exists() and not run_dir.is_dir():
        raise UserInputError(f"{run_dir}: exists and is not a directory")
    if not resume:
        if run_dir.exists() and any(run_dir.iterdir()):
            raise UserInputError(
                f"{run_dir}: already exists and is not empty; pass --resume to continue it "
                "or choose a new --out"
            )
        return None
    if not run_file.is_file() or not checkpoint_path(run_dir).is_file():
        raise UserInputError(f"{run_dir}: --resume needs a run directory with a checkpoint")
    stored = read_json(run_file)
    if stored.get("kind") != record["kind"]:
        raise UserInputError(f"{run_dir}: is a {stored.get('kind')!r} run, not {record['kind']!r}")
    if stored.get("config") != record["config"]:
        diff = _first_difference(stored.get("config"), record["config"])
        raise UserInputError(f"{run_dir}: --resume config differs from the checkpoint's ({diff})")
    if stored.get("data_fingerprint") != record["data_fingerprint"]:
        raise UserInputError(
            f"{run_dir}: --resume training data differs from the checkpoint's "
            "(data fingerprint mismatch)"
        )
    return stored


def _first_difference(stored, current, prefix="") -> str:
    if isinstance(stored, dict) and isinstance(current, dict):
        for key in sorted(set(stored) | set(current)):
            if stored.get(key) != current.get(key):
                return _first_difference(stored.get(key), current.get(key), f"{prefix}{key}.")
    return f"{prefix.rstrip('.')}: checkpoint {stored!r}, now {current!r}"


def write_run_record(run_dir, record: dict) -> None:
    write_json_atomic(Path(run_dir) / RUN_FILE, record)


def load_finished_run(run_dir, kind: str) -> dict:
    """The run record of a finished run of ``kind``; a clear error for anything else."""
    run_dir = Path(run_dir)
    run_file = run_dir / RUN_FILE
    if not run_file.is_file():
        raise UserInputError(f"{run_dir}: not a run directory (no {RUN_FILE})")
    record = read_json(run_file)
    if record.get("kind") != kind:
        raise UserInputError(f"{run_dir}: is a {record.get('kind')!r} run, expected a {kind!r} run")
    if not record.get("finished"):
        raise UserInputError(f"{run_dir}: the run has not finished; resume it with --resume first")
    if not checkpoint_path(run_dir).is_file():
        raise UserInputError(f"{run_dir}: the run's checkpoint is missing")
    return record


def read_metrics(run_dir) -> list[dict]:
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def write_metrics(run_dir, records: list[dict]) -> None:
    """Rewrites the whole file atomically, so it always agrees with the last checkpoint."""
    text = "".join(json.dumps(record, sort_keys=True) + "\n" for record in records)
    write_text_atomic(Path(run_dir) / METRICS_FILE, text)
