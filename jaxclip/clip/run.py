"""Creating, resuming and loading Audio-Video CLIP run directories."""

import dataclasses
from pathlib import Path

import jax

from jaxclip import __version__
from jaxclip.clip.config import (
    ClipConfig,
    clip_config_from_dict,
)
from jaxclip.clip.training import (
    MIN_PARTIAL_CLIP_ROWS,
    init_clip_train_state,
    make_clip_epoch_fn,
    validation_metrics,
)
from jaxclip.data.pairs import fingerprint
from jaxclip.errors import UserInputError, field
from jaxclip.memory import FLOAT_BYTES, check_fits, step_estimate
from jaxclip.train.config import (
    TrainConfig,
    config_to_dict,
    train_config_from_dict,
)
from jaxclip.train.epoch import samples_per_epoch
from jaxclip.train.placement import plan_placement
from jaxclip.train.rundir import configs_of, load_finished_run, load_run_checkpoint
from jaxclip.train.trainer import FitSpec, run_identity, train_run

KIND = "clip"


def run_record(
    config: ClipConfig, train_config: TrainConfig, train_data: dict, data_fingerprint=None
) -> dict:
    """The run's record; ``data_fingerprint``: ``fingerprint(train_data)`` when known."""
    return {
        "kind": KIND,
        "version": __version__,
        "config": {"model": config_to_dict(config), "train": config_to_dict(train_config)},
        "data_fingerprint": data_fingerprint or fingerprint(train_data),
        "num_train": int(train_data["audio"].shape[0]),
        "finished": False,
    }


def clip_fit_spec(
    run_dir,
    record: dict,
    config,
    train_config,
    train_data,
    val_data,
    *,
    epochs,
    checkpoint_every,
    on_epoch_end=None,
) -> FitSpec:
    """What the host loop needs for a CLIP run whose ``run_record`` is ``record`` (a sweep's
    trials use the same)."""
    batch_size = train_config.batch_size
    num_rows = train_data["audio"].shape[0]
    return FitSpec(
        run_dir=Path(run_dir),
        epochs=epochs,
        checkpoint_every=checkpoint_every,
        samples_per_epoch=samples_per_epoch(num_rows, train_config, MIN_PARTIAL_CLIP_ROWS),
        learning_rate=train_config.optim.learning_rate,
        evaluate=(
            lambda s: validation_metrics(
                s, val_data, config, batch_size, seed=(train_config.seed, int(s["epoch"]))
            )
        )
        if val_data is not None
        else None,
        describe=lambda s: {"logit_scale": float(s["params"]["logit_scale"])},
        on_epoch_end=on_epoch_end,
        identity=run_identity(record),
        progress_label="train-clip",
    )


def train_clip_run(
    run_dir,
    config: ClipConfig,
    train_config: TrainConfig,
    train_data: dict,
    val_data: dict | None,
    *,
    epochs: int,
    checkpoint_every: int,
    resume: bool,
    on_epoch_end=None,
    devices: int | None = None,
    data_on: str = "auto",
    device_data_budget: int | None = None,
    data_fingerprint: str | None = None,
    tensorboard_dir=None,
) -> dict:
    """Trains (or resumes) a run in ``run_dir``; returns the final train state.

    ``devices``: data parallel over that many local devices (default: all of them);
    ``data_on``/``device_data_budget``: see ``jaxclip.train.host_epoch``. All inputs are validated
    before anything is written, so a bad invocation leaves no half-made run directory behind.
    """
    placement = plan_placement(
        train_config, train_data, devices=devices, data_on=data_on, budget=device_data_budget
    )
    devices_used = placement.mesh.devices.flatten()
    check_clip_batch(train_config.batch_size, len(devices_used))
    check_fits(
        clip_step_estimate(config, train_config.batch_size), devices_used, advice=CLIP_ADVICE
    )
    record = run_record(config, train_config, train_data, data_fingerprint)
    spec = clip_fit_spec(
        run_dir,
        record,
        config,
        train_config,
        train_data,
        val_data,
        epochs=epochs,
        checkpoint_every=checkpoint_every,
        on_epoch_end=on_epoch_end,
    )
    spec.tensorboard_dir = tensorboard_dir
    batch_size, num_rows = train_config.batch_size, train_data["audio"].shape[0]
    one_row_tail = train_config.rules().train_partial_batch and num_rows % batch_size == 1
    notes = (
        (
            "warning: the last batch of each epoch would hold 1 row; it is skipped, as torch's "
            "BatchNorm1d cannot train on one row",
        )
        if one_row_tail
        else ()
    )
    return train_run(
        spec,
        record,
        lambda: init_clip_train_state(config, train_config),
        make_clip_epoch_fn(config, train_config, **placement.epoch_options),
        train_data,
        resume=resume,
        notes=notes + placement.notes,
        mesh=placement.mesh,
        host_data=placement.host_data,
    )


def load_clip_run(run_dir) -> tuple[ClipConfig, TrainConfig, dict, dict]:
    """(config, train_config, final train state, run record) of a finished CLIP run."""
    record = load_finished_run(run_dir, KIND)
    with configs_of(run_dir):
        config = clip_config_from_dict(record["config"]["model"])
        train_config = train_config_from_dict(record["config"]["train"])
    template = jax.eval_shape(lambda: init_clip_train_state(config, train_config))
    state = load_run_checkpoint(run_dir, record, template)
    return config, train_config, state, record


MIN_ROWS_PER_DEVICE = 2  # BatchNorm's training statistics need two rows.
LOGIT_COPIES = 4  # The loss's logits, both softmaxes and their gradient, each batch x batch.
CLIP_ADVICE = f"lower {field('hidden_dim')}, {field('num_layers')} or {field('batch_size')}"


def clip_step_estimate(config: ClipConfig, batch_size: int) -> dict[str, int]:
    """``jaxclip.memory.step_estimate`` of the two mapping nets and the loss's logits."""
    nets = (config.audio, config.video)
    matrices = [
        (widths[i], widths[i + 1])
        for widths in (net.widths() for net in nets)
        for i in range(len(widths) - 1)
    ]
    vectors = sum(2 * net.in_dim for net in nets) + 1  # BatchNorm scales and shifts; the scale.
    logits = LOGIT_COPIES * FLOAT_BYTES * batch_size * batch_size
    return step_estimate(matrices, vectors, batch_size, logits)


def check_clip_batch(batch_size: int, devices: int) -> None:
    """Refuses, before compiling, a batch that leaves a device fewer than two rows."""
    if batch_size < MIN_ROWS_PER_DEVICE * devices:
        per = f" per device ({devices} devices)" if devices > 1 else ""
        raise UserInputError(
            f"{field('batch_size')} {batch_size}: BatchNorm needs at least {MIN_ROWS_PER_DEVICE} "
            f"rows{per} to train; use {field('batch_size')} {MIN_ROWS_PER_DEVICE * devices} or "
            "more"
        )


def small_variant(config: ClipConfig, **mapping_fields) -> ClipConfig:
    """The same config with both mapping nets changed alike (e.g. hidden_dim, num_layers)."""
    return dataclasses.replace(
        config,
        audio=dataclasses.replace(config.audio, **mapping_fields),
        video=dataclasses.replace(config.video, **mapping_fields),
    )
