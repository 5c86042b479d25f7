"""The prior's train step, validation loss and run directories, on jaxclip's training pieces."""

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxclip import __version__
from jaxclip.data.pairs import column_mean, fingerprint
from jaxclip.errors import field
from jaxclip.memory import check_fits, step_estimate
from jaxclip.nn.optim import apply_updates, make_optimizer
from jaxclip.train.chunked import mean_over_batches
from jaxclip.train.config import TrainConfig, config_to_dict, train_config_from_dict
from jaxclip.train.epoch import samples_per_epoch
from jaxclip.train.placement import plan_placement
from jaxclip.train.recipe import recipe_epoch_body, recipe_epoch_fn
from jaxclip.train.rundir import configs_of, load_finished_run, load_run_checkpoint
from jaxclip.train.trainer import FitSpec, run_identity, train_run
from prior.config import PriorConfig, PriorObjective
from prior.loss import cvae_loss
from prior.model import init_cvae

KIND = "prior"
VALIDATION_KEY_SEED = 12345  # One fixed key, so validation losses compare across epochs.


def init_prior_train_state(config: PriorConfig, train_config: TrainConfig) -> dict:
    init_key, run_key = jax.random.split(jax.random.PRNGKey(train_config.seed))
    params = init_cvae(init_key, config)
    return {
        "params": params,
        "opt_state": make_optimizer(train_config.optim).init(params),
        "key": run_key,
        "epoch": jnp.zeros((), jnp.int32),
    }


# Row groups of the prior's step on one CPU device (prior.loss.cvae_loss): two slices of the
# batch side by side keep both cores of a 2-core host busy, where one narrow chain of products
# leaves them partly idle (BENCHMARKS.md, ``bench prior``, has the step times).
CPU_ROW_GROUPS = 2


def row_groups_for(batch_sharding=None) -> int:
    """How many row slices the step runs side by side: ``CPU_ROW_GROUPS`` on a single CPU
    device, else one (an accelerator runs one kernel at a time; a sharded batch is already
    split over devices)."""
    mesh = getattr(batch_sharding, "mesh", None)
    single = mesh is None or mesh.size == 1
    return CPU_ROW_GROUPS if single and jax.default_backend() == "cpu" else 1


def prior_train_step(
    state, batch, key, *, config, objective, optimizer, mask=None, precision="float32", groups=1
):
    """One AdamW step on ``beta * KL + MSE`` with a reparameterised z drawn from ``key``.

    ``mask`` (B,) marks the real rows of a padded partial batch (``--recipe original``);
    ``precision`` is what the matmuls read (``TrainConfig.precision``); ``groups``: the row
    slices the networks run on side by side (``cvae_loss``).
    """
    grads, metrics = jax.grad(
        lambda params: cvae_loss(params, batch, key, config, objective, mask, precision, groups),
        has_aux=True,
    )(state["params"])
    updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
    params = apply_updates(state["params"], updates)
    return {**state, "params": params, "opt_state": opt_state}, metrics


# The settings a single run and a sweep's group program take as traced scalars.
PRIOR_TRACED = ("lr", "weight_decay", "beta")


def prior_hyper(objective: PriorObjective, train_config: TrainConfig) -> dict:
    """The ``PRIOR_TRACED`` values of a run's configs."""
    optim = train_config.optim
    return {"lr": optim.learning_rate, "weight_decay": optim.weight_decay, "beta": objective.beta}


def prior_step_with(config, objective, train_config: TrainConfig, batch_sharding=None):
    """``make_step(hyper)``: the prior's train step with the ``PRIOR_TRACED`` settings read
    from the traced scalars ``hyper``."""
    groups = row_groups_for(batch_sharding)

    def make_step(hyper):
        optim = dataclasses.replace(
            train_config.optim, learning_rate=hyper["lr"], weight_decay=hyper["weight_decay"]
        )
        return functools.partial(
            prior_train_step,
            config=config,
            objective=dataclasses.replace(objective, beta=hyper["beta"]),
            optimizer=make_optimizer(optim),
            precision=train_config.precision,
            groups=groups,
        )

    return make_step


def prior_epoch_body(config, objective, train_config: TrainConfig, batch_sharding=None):
    """``make_body(hyper)``: the unjitted prior epoch from traced hyperparameters, what a
    sweep's group writes out per trial."""
    return recipe_epoch_body(
        prior_step_with(config, objective, train_config, batch_sharding),
        train_config,
        batch_sharding=batch_sharding,
    )


def make_prior_epoch_fn(
    config, objective, train_config: TrainConfig, *, batch_sharding=None, host_chunk_steps=None
):
    """The epoch; under ``--recipe original`` a masked step trains the partial batch, as the
    original's DataLoader (drop_last=False) does. Its hyperparameters are traced inputs
    (``jaxclip.train.recipe.recipe_epoch_fn``), so on device-resident data it equals the same sweep
    trial bitwise; ``host_chunk_steps`` streams a host-resident dataset."""
    return recipe_epoch_fn(
        prior_step_with(config, objective, train_config, batch_sharding),
        prior_hyper(objective, train_config),
        train_config,
        batch_sharding=batch_sharding,
        host_chunk_steps=host_chunk_steps,
    )


@functools.partial(jax.jit, static_argnames=("config", "objective"))
def _batch_metrics(params, batch, key, config, objective):
    return cvae_loss(params, batch, key, config, objective)[1]


def validation_loss(
    params, data: dict, config, objective, batch_size: int, epoch: int | None = None
) -> float:
    """The training objective on held-out pairs, averaged over batches (all rows)."""
    return validation_metrics(params, data, config, objective, batch_size, epoch)["loss"]


def validation_metrics(
    params, data: dict, config, objective, batch_size: int, epoch: int | None = None
) -> dict[str, float]:
    """The objective and its terms (``cvae_loss``'s metrics) on held-out pairs, each averaged
    over batches (all rows).

    ``epoch=None``: one fixed key for every batch, so validation losses compare across epochs.
    With an epoch, each batch of each epoch draws its own z, as train_audio_prior.py's
    validation does (``--recipe original``).
    """
    key = jax.random.PRNGKey(VALIDATION_KEY_SEED)
    arrays = {"audio": data["audio"], "video": data["video"]}
    if epoch is None:
        return mean_over_batches(
            lambda batch, _: _batch_metrics(params, batch, key, config, objective),
            arrays,
            batch_size,
        )
    epoch_key = jax.random.fold_in(key, epoch)
    return mean_over_batches(
        lambda batch, index: _batch_metrics(
            params, batch, jax.random.fold_in(epoch_key, index), config, objective
        ),
        arrays,
        batch_size,
    )


def prior_step_estimate(config: PriorConfig, batch_size: int) -> dict[str, int]:
    """``jaxclip.memory.step_estimate`` of the encoder and decoder MLPs."""
    hidden, condition = config.hidden_dim, config.condition_dim
    matrices = [
        (config.input_dim + condition, hidden),
        (hidden, hidden),
        (hidden, 2 * config.latent_dim),
        (config.latent_dim + condition, hidden),
        (hidden, hidden),
        (hidden, config.input_dim),
    ]
    layer_norms = 2 * 2 * 2 * hidden  # Two per MLP, each a scale and a shift.
    return step_estimate(matrices, layer_norms, batch_size)


def run_record(config, objective, train_config, train_data, data_fingerprint=None) -> dict:
    """The run's record; ``data_fingerprint``: ``fingerprint(train_data)`` when known."""
    return {
        "kind": KIND,
        "version": __version__,
        "config": {
            "model": config_to_dict(config),
            "objective": config_to_dict(objective),
            "train": config_to_dict(train_config),
        },
        "data_fingerprint": data_fingerprint or fingerprint(train_data),
        "num_train": int(train_data["audio"].shape[0]),
        # The "always predict the training mean" baseline of eval-prior needs it.
        "train_video_mean": column_mean(train_data["video"]).tolist(),
        "finished": False,
    }


def prior_fit_spec(
    run_dir,
    record: dict,
    config,
    objective,
    train_config,
    train_data,
    val_data,
    *,
    epochs,
    checkpoint_every,
    on_epoch_end=None,
) -> FitSpec:
    """What the host loop needs for a prior run whose ``run_record`` is ``record`` (a sweep's
    trials use the same)."""
    batch_size = train_config.batch_size
    fresh_z = train_config.rules().prior_fresh_validation_z
    evaluate = None
    if val_data is not None:

        def evaluate(s):
            epoch = int(s["epoch"]) if fresh_z else None
            metrics = validation_metrics(
                s["params"], val_data, config, objective, batch_size, epoch
            )
            return {f"val_{key}": value for key, value in metrics.items()}

    return FitSpec(
        run_dir=Path(run_dir),
        epochs=epochs,
        checkpoint_every=checkpoint_every,
        samples_per_epoch=samples_per_epoch(train_data["audio"].shape[0], train_config),
        learning_rate=train_config.optim.learning_rate,
        evaluate=evaluate,
        select_best="val_loss" if val_data is not None else "train_loss",
        on_epoch_end=on_epoch_end,
        identity=run_identity(record),
        progress_label="train-prior",
    )


def train_prior_run(
    run_dir,
    config: PriorConfig,
    objective: PriorObjective,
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
    """Trains (or resumes) a prior run. With validation data, ``best`` keeps the epoch of the
    lowest validation loss; without it, ``best`` is the lowest training loss. ``devices``:
    data parallel over that many local devices (default: all of them); ``data_on`` and
    ``device_data_budget``: see ``jaxclip.train.host_epoch``."""
    placement = plan_placement(
        train_config, train_data, devices=devices, data_on=data_on, budget=device_data_budget
    )
    check_fits(
        prior_step_estimate(config, train_config.batch_size),
        placement.mesh.devices.flatten(),
        advice=f"lower {field('hidden_dim')}, {field('latent_dim')} or {field('batch_size')}",
    )
    record = run_record(config, objective, train_config, train_data, data_fingerprint)
    spec = prior_fit_spec(
        run_dir,
        record,
        config,
        objective,
        train_config,
        train_data,
        val_data,
        epochs=epochs,
        checkpoint_every=checkpoint_every,
        on_epoch_end=on_epoch_end,
    )
    spec.tensorboard_dir = tensorboard_dir
    return train_run(
        spec,
        record,
        lambda: init_prior_train_state(config, train_config),
        make_prior_epoch_fn(config, objective, train_config, **placement.epoch_options),
        train_data,
        resume=resume,
        notes=placement.notes,
        mesh=placement.mesh,
        host_data=placement.host_data,
    )


def load_prior_run(run_dir, which: str = "best"):
    """(config, objective, params, record) of a finished prior run's ``best`` (or ``last``)."""
    record = load_finished_run(run_dir, KIND)
    with configs_of(run_dir):
        config = PriorConfig(**record["config"]["model"])
        objective = PriorObjective(**record["config"]["objective"])
        train_config = train_config_from_dict(record["config"]["train"])
    template = jax.eval_shape(lambda: init_prior_train_state(config, train_config))
    state = load_run_checkpoint(run_dir, record, template, which)
    return config, objective, state["params"], record
