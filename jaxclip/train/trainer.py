"""The host side of training: epochs, metrics, checkpoints, progress. No math lives here.

The device does whole epochs (see ``jaxclip.train.epoch``); this loop only reads back per-epoch
means, writes ``metrics.jsonl`` and checkpoints, and draws the progress bar on stderr.
"""

import contextlib
import dataclasses
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.crash_hook import crash_point
from jaxclip.errors import TrainingDivergedError, UserInputError, field, option
from jaxclip.parallel.distributed import (
    host_copy,
    is_main_process,
    is_multi_process,
    main_process_word,
)
from jaxclip.progress import progress
from jaxclip.runlock import lock_run_dir
from jaxclip.train.checkpoint import load_checkpoint, save_checkpoint
from jaxclip.train.rundir import (
    DIVERGED,
    LOSS_WORDS,
    append_metrics,
    check_checkpoint_identity,
    check_new_run_dir,
    checkpoint_path,
    mark_diverged,
    prepare_resume,
    read_metrics,
    remove_stale_staging,
    remove_stale_temporaries,
    staging_dir,
    write_metrics,
    write_run_record,
)
from jaxclip.train.scalars import scalar_logs


@dataclasses.dataclass
class FitSpec:
    """What the host loop needs to know about one kind of training run."""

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
    # Called after each epoch's bookkeeping; tests use it to simulate an interruption.
    on_epoch_end: Callable[[int], None] | None = None
    progress_label: str = "train"
    # Stored in every checkpoint beside the epoch: the run's config and data fingerprint.
    identity: dict = dataclasses.field(default_factory=dict)
    # Where each epoch's metrics also go as TensorBoard scalars (jaxclip.train.scalars).
    tensorboard_dir: Path | None = None
    # The open ScalarLog while the run trains (set by scalar_logs), else None.
    scalars: object = dataclasses.field(default=None, repr=False, compare=False)


def run_identity(record: dict) -> dict:
    """What a checkpoint records about its run, so a lone file still says what made it."""
    return {
        "kind": record["kind"],
        "config": record["config"],
        "data_fingerprint": record["data_fingerprint"],
    }


def epoch_means(metrics: dict) -> dict:
    host = host_copy(metrics)
    return {key: float(np.mean(value)) for key, value in host.items()}


def resume_state(run_dir, template, record: dict, epochs: int) -> tuple[dict, list[dict], dict]:
    """Loads ``last`` and the metrics up to its epoch; returns (state, records, best).

    Read-only: the checkpoint must belong to this run, and ``epochs`` may not be fewer than
    it has, before anything is changed.
    """
    path = checkpoint_path(run_dir)
    state, meta = load_checkpoint(path, template)
    check_checkpoint_identity(meta, record, path)
    if epochs < meta["epoch"]:
        raise UserInputError(
            f"{run_dir}: {field('epochs')} {epochs} is fewer than the {meta['epoch']} epochs its "
            "checkpoint has; a resumed run can only grow"
        )
    records = [r for r in read_metrics(run_dir) if r["epoch"] <= meta["epoch"]]
    return jax.device_put(state), records, meta.get("best", {})


@contextlib.contextmanager
def open_run(run_dir, record: dict, init_state: Callable[[], dict], *, resume: bool, epochs: int):
    """Starts a new run or resumes one; yields (state, records, best) under the run's lock.

    Everything is validated before the first write, so a refused invocation writes nothing. A
    new run is built in a hidden sibling (run record, epoch-0 checkpoint, empty metrics) and
    renamed into place, so a failure there leaves no half-made run directory. The lock is
    held until the block ends: a second writer of the same directory is refused.
    """
    run_dir = Path(run_dir)
    template = jax.eval_shape(init_state)
    if not is_main_process():  # Process 0 alone writes; the others only read what they need.
        if resume:
            yield resume_state(run_dir, template, prepare_resume(run_dir, record), epochs)
        else:
            yield init_state(), [], {}
        return
    if resume:
        lock = lock_run_dir(run_dir) if run_dir.is_dir() else None
        try:
            stored = prepare_resume(run_dir, record)
            state, records, best = resume_state(run_dir, template, stored, epochs)
            remove_stale_temporaries(run_dir)
            write_metrics(run_dir, records)  # Drops lines past the checkpoint's epoch.
            # A resumed run trains on from its last checkpoint: an old divergence is history.
            kept = {key: value for key, value in stored.items() if key != DIVERGED}
            write_run_record(run_dir, {**kept, "epochs": epochs, "finished": False})
            yield state, records, best
        finally:
            if lock:
                lock.release()
        return
    check_new_run_dir(run_dir)
    state = init_state()
    lock = _create_run_dir(run_dir, record, state, epochs)
    try:
        yield state, [], {}
    finally:
        lock.release()


def _create_run_dir(run_dir: Path, record: dict, state: dict, epochs: int):
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(run_dir)
    staging = staging_dir(run_dir, os.getpid())
    staging.mkdir()
    lock = lock_run_dir(staging, shown_as=run_dir)
    try:
        write_run_record(staging, {**record, "epochs": epochs, "finished": False})
        save_checkpoint(
            checkpoint_path(staging), state, {**run_identity(record), "epoch": 0, "best": {}}
        )
        write_metrics(staging, [])
        try:
            os.rename(staging, run_dir)  # The lock's open file moves with the directory.
        except OSError:
            if run_dir.exists():
                raise UserInputError(
                    f"{run_dir}: another process created this run meanwhile; "
                    f"pass {option('resume')} to continue it or choose a new {option('out')}"
                ) from None
            raise
    except OSError as error:
        lock.release()
        shutil.rmtree(staging, ignore_errors=True)
        # Name the run's own path, not the hidden staging directory the user never made.
        where = str(error.filename or run_dir).replace(str(staging), str(run_dir))
        raise OSError(error.errno, error.strerror or str(error), where) from None
    except BaseException:
        lock.release()
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return lock


def finish_run(run_dir, record: dict, epochs: int) -> None:
    write_run_record(run_dir, {**record, "epochs": epochs, "finished": True})


def epoch_record(spec: FitSpec, epoch: int, train: dict, state: dict, seconds: float) -> dict:
    """One line of ``metrics.jsonl``: training means, validation, extras, timing."""
    return {
        "epoch": epoch,
        **{f"train_{key}": value for key, value in train.items()},
        **(spec.evaluate(state) if spec.evaluate else {}),
        **spec.describe(state),
        "lr": spec.learning_rate,
        "samples_per_s": spec.samples_per_epoch / seconds,
        "epoch_seconds": seconds,
    }


class DivergedEpoch(Exception):
    """An epoch whose training or validation loss was not finite (``book_epoch``)."""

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

    def offer(self, spec: FitSpec, epoch: int, record: dict, state: dict) -> None:
        if spec.select_best and record[spec.select_best] < self.meta.get("value", math.inf):
            self.meta = {
                "value": record[spec.select_best],
                "epoch": epoch,
                "metric": spec.select_best,
            }
            self.pending = jax.tree.map(jnp.copy, state)

    def write(self, spec: FitSpec) -> None:
        """Writes a held best state to ``best.npz`` (nothing when there is none)."""
        if self.pending is not None:
            meta = {**spec.identity, "epoch": self.meta["epoch"]}
            save_checkpoint(checkpoint_path(spec.run_dir, "best"), self.pending, meta)
            self.pending = None


def record_epoch(spec: FitSpec, epoch: int, record: dict, state: dict, best: BestEpoch) -> None:
    """Writes one finished epoch: its metrics line, then ``best`` and ``last`` when due.

    The line goes in before the checkpoint that covers it; a resume truncates the file to the
    checkpoint's epoch, so a crash anywhere leaves the two agreeing. ``best`` goes in before
    the ``last`` that names it.
    """
    append_metrics(spec.run_dir, record)
    if spec.scalars is not None:
        spec.scalars.write(record)
    crash_point("metrics-appended", epoch)
    best.offer(spec, epoch, record, state)
    if is_checkpoint_epoch(spec, epoch):
        best.write(spec)
        meta = {**spec.identity, "epoch": epoch, "best": best.meta}
        save_checkpoint(checkpoint_path(spec.run_dir), state, meta)
        crash_point("checkpoint-renamed", epoch)


def book_epoch(
    spec: FitSpec, epoch: int, train: dict, state: dict, seconds: float, best: BestEpoch
) -> dict:
    """A trained epoch's bookkeeping, for a single run and for each trial of a group alike:
    its metrics line and its checkpoints (``record_epoch``), and that line returned.

    A non-finite training loss, or a non-finite validation loss, writes nothing of the epoch,
    only the best epoch held since the last checkpoint (so the last good checkpoint and its
    best stay) and the divergence in ``run.json``; then raises ``DivergedEpoch``."""
    record = None
    if math.isfinite(train["loss"]):
        record = epoch_record(spec, epoch, train, state, seconds)
    bad = ("train_loss", train["loss"]) if record is None else _diverging_validation(record)
    if bad:
        best.write(spec)
        mark_diverged(spec.run_dir, epoch, *bad)
        raise DivergedEpoch(epoch, *bad)
    record_epoch(spec, epoch, record, state, best)
    return record


def _diverging_validation(record: dict) -> tuple[str, float] | None:
    for metric in DIVERGING_VALIDATION:
        if metric in record and not math.isfinite(record[metric]):
            return metric, record[metric]
    return None


def is_checkpoint_epoch(spec: FitSpec, epoch: int) -> bool:
    return epoch % spec.checkpoint_every == 0 or epoch == spec.epochs


def fit(spec: FitSpec, run_epoch, state: dict, data: dict, records: list[dict], best: dict):
    """Trains from ``state['epoch']`` to ``spec.epochs``; returns the final state.

    The state is checkpointed as ``last`` every ``checkpoint_every`` epochs and at the end.
    A non-finite training loss raises TrainingDivergedError before anything is written for
    that epoch, so the last good checkpoint stays in place (and the best epoch since it is
    written to ``best``). ``best`` is the ``best`` meta of the checkpoint resumed from.
    """
    best = BestEpoch(best)
    main, several = is_main_process(), is_multi_process()
    start = int(host_copy(state["epoch"]))
    started = time.perf_counter()
    # A host-streamed epoch (jaxclip.train.host_epoch) compiles itself; a jitted one is lowered.
    if hasattr(run_epoch, "compile_for"):
        compiled = run_epoch.compile_for(state, data)
    else:
        compiled = run_epoch.lower(state, data).compile()
    if main:
        seconds = time.perf_counter() - started
        print(f"{spec.progress_label}: compiled the epoch in {seconds:.1f} s", file=sys.stderr)
    saved_epoch = start
    bar = progress(
        total=spec.epochs,
        initial=start,
        desc=spec.progress_label,
        unit="epoch",
        file=sys.stderr,
        dynamic_ncols=True,
        disable=not main,
    )
    with scalar_logs([(spec, start + 1)] if main else []):
        try:
            for epoch in range(start + 1, spec.epochs + 1):
                started = time.perf_counter()
                # Any hidden host<->device copy inside the epoch would be a bug: make it raise.
                with jax.transfer_guard("disallow"):
                    state, metrics = compiled(state, data)
                train = epoch_means(metrics)  # Reading the means back waits for the epoch.
                seconds = time.perf_counter() - started
                record, diverged = None, None
                if main:
                    # With several processes the bookkeeping reads process 0's own replica, so
                    # validation and checkpoints involve no other process.
                    local = host_copy(state) if several else state
                    try:
                        record = book_epoch(spec, epoch, train, local, seconds, best)
                    except DivergedEpoch as stop:
                        diverged = str(stop)
                elif not math.isfinite(train["loss"]):
                    diverged = f"epoch {epoch}: {LOSS_WORDS['train_loss']} is {train['loss']}"
                if several and spec.evaluate is not None:
                    # Only process 0 validates: the others learn from it whether to stop.
                    diverged = main_process_word(diverged, f"epoch {epoch}: validation diverged")
                if diverged:
                    raise TrainingDivergedError(
                        f"{diverged}; stopped, the last good checkpoint "
                        f"{checkpoint_path(spec.run_dir)} (epoch {saved_epoch}) is kept"
                    )
                if is_checkpoint_epoch(spec, epoch):
                    saved_epoch = epoch
                if record is not None:
                    records.append(record)
                    bar.set_postfix(_postfix(record, spec.select_best), refresh=False)
                    bar.update(1)
                if spec.on_epoch_end:
                    spec.on_epoch_end(epoch)
        finally:
            bar.close()
    return state


def _postfix(record: dict, select_best: str | None) -> dict:
    shown = {"loss": f"{record['train_loss']:.4f}", "samples/s": f"{record['samples_per_s']:.0f}"}
    for key in (select_best, "val_a2v_r1"):
        if key and key in record:
            shown[key] = f"{record[key]:.4f}"
    return shown
