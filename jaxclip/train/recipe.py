"""A run's recipe made into its epoch: the steps at the run's matmul precision, the partial
batch where the recipe trains it, and the hyperparameters passed in as traced inputs."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.errors import UserInputError, field
from jaxclip.train.config import RECIPE_RULES
from jaxclip.train.epoch import epoch_body, with_matmul_precision


def require_min_rows(
    data: dict[str, np.ndarray],
    batch_size: int,
    source: str,
    recipe: str = "default",
    min_partial_rows: int = 1,
) -> None:
    """The default recipe trains full batches only: it needs one. The original trains the
    partial batch too (its DataLoader's ``drop_last=False``), so a set smaller than one batch
    trains as one batch of all its rows, given ``min_partial_rows``."""
    n = data["audio"].shape[0]
    if RECIPE_RULES[recipe].train_partial_batch:
        if n < min_partial_rows:
            raise UserInputError(
                f"{source}: {n} samples; training needs at least {min_partial_rows}"
            )
        return
    if n < batch_size:
        raise UserInputError(
            f"{source}: {n} samples is fewer than one batch of {batch_size}; lower "
            f"{field('batch_size')} or add data (or {field('recipe')} original, which trains a "
            "partial batch)"
        )


def recipe_steps(step_fn, train_config):
    """``(step, partial_step)`` of a run's recipe: the step at the run's matmul precision, and
    the masked step that trains the partial batch where the recipe keeps it (else None)."""
    step_fn = with_matmul_precision(step_fn, train_config.matmul_precision)
    if not train_config.rules().train_partial_batch:
        return step_fn, None

    def partial_step(state, batch, mask, key):
        return step_fn(state, batch, key, mask=mask)

    return step_fn, partial_step


def recipe_epoch_body(make_step, train_config, *, min_partial_rows: int = 1, batch_sharding=None):
    """``make_body(hyper)``: the unjitted epoch of the recipe whose step is ``make_step(hyper)``,
    its hyperparameters the traced scalars ``hyper``. What a sweep's group writes out per
    trial, and what a single run jits (``recipe_epoch_fn``)."""

    def make_body(hyper):
        step_fn, partial_step = recipe_steps(make_step(hyper), train_config)
        return epoch_body(
            step_fn,
            train_config.batch_size,
            partial_step_fn=partial_step,
            min_partial_rows=min_partial_rows,
            batch_sharding=batch_sharding,
        )

    return make_body


def recipe_epoch_fn(
    make_step,
    hyper: dict,
    train_config,
    *,
    min_partial_rows: int = 1,
    batch_sharding=None,
    host_chunk_steps: int | None = None,
):
    """A run's epoch: the recipe's steps ``make_step(hyper)``, with the run's hyperparameter
    values ``hyper`` passed to the program as inputs, never baked into it
    (``TracedHyperEpoch``). ``host_chunk_steps`` streams a host-resident dataset in chunks of
    that many steps (``jaxclip.train.host_epoch.HostEpoch``), with the same traced inputs."""
    placed = place_hyper(hyper, batch_sharding)
    if host_chunk_steps:
        from jaxclip.train.host_epoch import HostEpoch

        return HostEpoch(
            lambda traced: recipe_steps(make_step(traced), train_config),
            placed,
            train_config.batch_size,
            host_chunk_steps,
            min_partial_rows=min_partial_rows,
            batch_sharding=batch_sharding,
        )
    body = recipe_epoch_body(
        make_step, train_config, min_partial_rows=min_partial_rows, batch_sharding=batch_sharding
    )
    return TracedHyperEpoch(body, placed)


def place_hyper(values: dict, batch_sharding=None) -> dict:
    """Hyperparameter values as the program's inputs: strongly typed scalars, as a sweep's
    trial-stacked arrays give each trial (a weakly typed Python float would promote
    differently), replicated over the batch's mesh when there is one."""
    from jaxclip.parallel.distributed import place_replicated

    arrays = {name: np.asarray(jnp.array(np.asarray(value))) for name, value in values.items()}
    if batch_sharding is None:
        return jax.device_put(arrays)
    replicated = jax.sharding.NamedSharding(batch_sharding.mesh, jax.sharding.PartitionSpec())
    return place_replicated(arrays, replicated)


class TracedHyperEpoch:
    """A jitted epoch whose hyperparameters are inputs of the program, not constants in it.

    ``make_body(hyper)`` builds the unjitted epoch from traced scalars, as each trial of a
    sweep's group program does (``jaxclip.train.trials``). With a run's own values passed as
    arguments (``place_hyper``), XLA computes with them exactly as it computes each trial, so
    a single run equals the same trial of a sweep bitwise; constants baked into the trace
    would be folded and rounded otherwise. ``compile_for`` is the trainer's entry (as for
    ``jaxclip.train.host_epoch.HostEpoch``); ``lower`` gives the program's text.
    """

    def __init__(self, make_body, hyper: dict):
        self.hyper = hyper
        self._jitted = jax.jit(
            lambda state, data, hyper: make_body(hyper)(state, data), donate_argnums=0
        )

    def __call__(self, state, data):
        return self._jitted(state, data, self.hyper)

    def lower(self, state, data):
        return self._jitted.lower(state, data, self.hyper)

    def compile_for(self, state, data):
        compiled = self.lower(state, data).compile()
        return lambda state, data: compiled(state, data, self.hyper)
