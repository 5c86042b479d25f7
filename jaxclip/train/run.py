"""A single run of any kind (``jaxclip.train.kind.RunKind``): its record, what the host loop
needs of it, and training, resuming and loading its run directory."""

import sys
from pathlib import Path

import jax
import numpy as np

from jaxclip import __version__
from jaxclip.data.pairs import fingerprint
from jaxclip.memory import check_fits
from jaxclip.parallel.devices import replicated
from jaxclip.parallel.distributed import host_copy, is_main_process, place_replicated
from jaxclip.train.epoch import require_min_rows, samples_per_epoch
from jaxclip.train.host_epoch import DEFAULT_DATA_ON
from jaxclip.train.kind import RunKind
from jaxclip.train.placement import plan_placement
from jaxclip.train.rundir import (
    NO_VALIDATION,
    FitSpec,
    RunDir,
    configs_of,
    load_finished_run,
    load_run_checkpoint,
    run_identity,
)
from jaxclip.train.runners import SingleRun, make_epoch
from jaxclip.train.trainer import Lane, train_lanes


def run_record(
    kind: RunKind,
    train_data: dict,
    data_fingerprint: str | None = None,
    val_fingerprint: str | None = None,
) -> dict:
    """The run's ``run.json``; ``data_fingerprint``: ``fingerprint(train_data)`` when known;
    ``val_fingerprint``: the validation data's (``NO_VALIDATION`` for none), which a resume
    must match, so that one run's validation curve and best epoch are of one set."""
    own = kind.record(train_data)
    validation = {} if val_fingerprint is None else {"val_fingerprint": val_fingerprint}
    return {
        "kind": kind.name,
        "version": __version__,
        "config": own.pop("config"),
        "data_fingerprint": data_fingerprint or fingerprint(train_data),
        **validation,
        "num_train": int(train_data["audio"].shape[0]),
        **own,
        "finished": False,
    }


def validation_fingerprint(val_data: dict | None) -> str:
    """What ``run.json`` records of a run's validation set: its fingerprint, or
    ``NO_VALIDATION``."""
    return NO_VALIDATION if val_data is None else fingerprint(val_data)


def fit_spec(
    kind: RunKind,
    run_dir,
    record: dict,
    train_data: dict,
    val_data: dict | None,
    *,
    epochs: int,
    checkpoint_every: int,
    tensorboard_dir=None,
) -> FitSpec:
    """What the run directory of a run of ``kind`` whose ``run_record`` is ``record`` records
    (a sweep's trials use the same)."""
    train_config = kind.train_config
    num_rows = train_data["audio"].shape[0]
    return FitSpec(
        run_dir=Path(run_dir),
        epochs=epochs,
        checkpoint_every=checkpoint_every,
        samples_per_epoch=samples_per_epoch(num_rows, train_config, kind.min_partial_rows),
        learning_rate=train_config.optim.learning_rate,
        evaluate=(lambda state: kind.evaluate(state, val_data)) if val_data is not None else None,
        describe=kind.describe,
        select_best=kind.select_best(val_data is not None),
        identity=run_identity(record),
        progress_label=f"train-{kind.name}",
        tensorboard_dir=None if tensorboard_dir is None else Path(tensorboard_dir),
    )


TRAINING_SET = "the training set"  # How a refusal names the data where no path is known.


def preflight(
    kind: RunKind,
    train_data: dict,
    devices,
    *,
    copies: int = 1,
    source: str = TRAINING_SET,
    advice: str | None = None,
) -> tuple[str, ...]:
    """Refuses (``UserInputError``), before anything is built or written, what cannot train:
    a training set too small for the recipe's batches (``source`` names it), what the kind
    cannot train on ``devices``, and ``copies`` steps (a sweep group's trials on one device)
    that do not fit its memory (``advice``: what to lower; default the kind's). Returns the
    kind's warnings. ``train_run`` and a sweep's group check call it alike."""
    train_config = kind.train_config
    require_min_rows(
        train_data, train_config.batch_size, source, train_config.recipe, kind.min_partial_rows
    )
    warnings = kind.check(train_data, len(devices))
    check_fits(kind.step_estimate(), devices, copies=copies, advice=advice or kind.advice)
    return warnings


def train_run(
    kind: RunKind,
    run_dir,
    train_data: dict,
    val_data: dict | None,
    *,
    epochs: int,
    checkpoint_every: int,
    resume: bool,
    on_epoch_end=None,
    devices: int | None = None,
    data_on: str = DEFAULT_DATA_ON,
    device_data_budget: int | None = None,
    data_fingerprint: str | None = None,
    tensorboard_dir=None,
) -> dict:
    """Trains (or resumes) a run of ``kind`` in ``run_dir`` to ``epochs`` and marks it
    finished, under the run's lock; returns the final train state.

    ``devices``: data parallel over that many local devices (default: all of them);
    ``data_on``/``device_data_budget``: see ``jaxclip.train.host_epoch``. Every input is
    checked before anything is written, so a refused invocation leaves no half-made run
    directory; the kind's warnings and the placement's notes are shown once the run is open.
    """
    placement = plan_placement(
        kind.train_config, train_data, devices=devices, data_on=data_on, budget=device_data_budget
    )
    warnings = preflight(kind, train_data, placement.mesh.devices.flatten())
    record = run_record(kind, train_data, data_fingerprint, validation_fingerprint(val_data))
    spec = fit_spec(
        kind,
        run_dir,
        record,
        train_data,
        val_data,
        epochs=epochs,
        checkpoint_every=checkpoint_every,
        tensorboard_dir=tensorboard_dir,
    )
    run = RunDir(spec, record)
    with run.open(kind.init_state, resume=resume) as state:
        for note in warnings + placement.notes if is_main_process() else ():
            print(note, file=sys.stderr)
        arrays = {key: train_data[key] for key in ("audio", "video")}
        where = replicated(placement.mesh)
        if not placement.host_data:  # A memory-mapped DS/ (RowShards) becomes one array here.
            arrays = jax.device_put({k: np.asarray(v) for k, v in arrays.items()}, where)
        state = place_replicated(state, where)
        runner = SingleRun(make_epoch(kind, **placement.epoch_options), state, arrays)
        lane = Lane(str(spec.run_dir), run, int(host_copy(state["epoch"])))
        train_lanes(runner, [lane], label=spec.progress_label, on_epoch_end=on_epoch_end)
    return runner.state


def load_run(run_dir, name: str, kind_of, which: str = "last") -> tuple[RunKind, dict, dict]:
    """``(kind, state, record)`` of a finished run of kind ``name``; ``kind_of(configs)``
    builds the kind from its record's ``config``, and ``which`` names the checkpoint."""
    record = load_finished_run(run_dir, name)
    with configs_of(run_dir):
        kind = kind_of(record["config"])
    template = jax.eval_shape(kind.init_state)
    return kind, load_run_checkpoint(run_dir, record, template, which), record
