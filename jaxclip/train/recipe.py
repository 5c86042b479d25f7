"""A kind of run made into its epoch: the kind's step at the run's matmul precision, the partial
batch where the recipe trains it, and the hyperparameters passed in as traced inputs.

Two constructors: ``epoch_body(kind, hyper)``, the unjitted epoch of traced hyperparameters
that a sweep's group writes out once per trial, and ``make_epoch(kind)``, what a single run
compiles: the same body, jitted with the run's own values as the program's inputs (or, for a
host-resident dataset, streamed in chunks by ``jaxclip.train.host_epoch``).
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.errors import UserInputError, field
from jaxclip.train.config import RECIPE_RULES
from jaxclip.train.epoch import (
    MaskedStepFn,
    StepFn,
    epoch_order,
    partial_batch_rows,
    with_matmul_precision,
)
from jaxclip.train.kind import RunKind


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


def _recipe_steps(kind: RunKind, hyper: dict, batch_sharding=None):
    """``(step, partial_step)`` of a kind's recipe: its step at the run's matmul precision, and
    the masked step that trains the partial batch where the recipe keeps it (else None)."""
    train_config = kind.train_config
    step_fn = with_matmul_precision(
        kind.make_step(hyper, batch_sharding), train_config.matmul_precision
    )
    if not train_config.rules().train_partial_batch:
        return step_fn, None

    def partial_step(state, batch, mask, key):
        return step_fn(state, batch, key, mask=mask)

    return step_fn, partial_step


def epoch_body(kind: RunKind, hyper: dict, *, batch_sharding=None):
    """``run_epoch(state, data) -> (state, metrics)``, unjitted: the epoch of ``kind`` whose
    hyperparameters are the (traced) scalars ``hyper``. What a sweep's group writes out per
    trial, and what a single run jits (``make_epoch``).

    ``state`` holds ``key`` (the run's PRNG key) and ``epoch`` (finished epochs, int32);
    ``data`` is a dict of (N, ...) device arrays. Each epoch draws a fresh permutation on the
    device and scans the step over its full batches, so the step compiles once for them. The
    trailing partial batch is dropped, unless the recipe trains it: then it is zero-padded to
    the batch size and trained last, with a mask of its real rows (when it has at least
    ``kind.min_partial_rows``). ``metrics`` holds each step's metrics stacked: (steps, ...).
    ``batch_sharding`` (``jaxclip.parallel.devices``) splits each gathered batch over a mesh.
    """
    step_fn, partial_step_fn = _recipe_steps(kind, hyper, batch_sharding)
    return _scan_epoch(
        step_fn,
        kind.train_config.batch_size,
        partial_step_fn,
        kind.min_partial_rows,
        batch_sharding,
    )


def _scan_epoch(
    step_fn: StepFn,
    batch_size: int,
    partial_step_fn: MaskedStepFn | None,
    min_partial_rows: int,
    batch_sharding,
):
    def gather(data, indices):
        batch = jax.tree.map(lambda column: column[indices], data)
        if batch_sharding is None:
            return batch
        return jax.lax.with_sharding_constraint(batch, batch_sharding)

    def run_epoch(state: dict, data: dict) -> tuple[dict, dict]:
        num_rows = jax.tree.leaves(data)[0].shape[0]
        num_batches = num_rows // batch_size
        order, step_key = epoch_order(state, num_rows)
        batches = order[: num_batches * batch_size].reshape(num_batches, batch_size)

        def body(carry, step_inputs):
            indices, step = step_inputs
            batch = gather(data, indices)
            return step_fn(carry, batch, jax.random.fold_in(step_key, step))

        state, metrics = jax.lax.scan(body, state, (batches, jnp.arange(num_batches)))
        partial_rows = partial_batch_rows(num_rows, batch_size, min_partial_rows)
        if partial_step_fn is not None and partial_rows:
            # Padding repeats row order[0]; the mask keeps it out of every statistic.
            tail = order[num_batches * batch_size :]
            indices = jnp.concatenate([tail, jnp.full(batch_size - partial_rows, order[0])])
            batch = gather(data, indices)
            mask = jnp.arange(batch_size) < partial_rows
            state, last = partial_step_fn(
                state, batch, mask, jax.random.fold_in(step_key, num_batches)
            )
            metrics = jax.tree.map(
                lambda stacked, one: jnp.concatenate([stacked, one[None]]), metrics, last
            )
        return {**state, "epoch": state["epoch"] + 1}, metrics

    return run_epoch


def make_epoch(kind: RunKind, *, batch_sharding=None, host_chunk_steps: int | None = None):
    """A run's epoch: ``epoch_body`` jitted with the state donated, and the run's own
    hyperparameter values (``kind.hyper_of()``) passed to the program as inputs, never baked
    into it. So on device-resident data a run equals the same trial of a sweep bitwise: XLA
    computes with inputs exactly as it computes each trial, where constants would be folded
    and rounded otherwise. ``host_chunk_steps`` streams a host-resident dataset in chunks of
    that many steps (``jaxclip.train.host_epoch``), with the same traced inputs.

    The trainer compiles the result with ``compile_for(state, data)``; it is also callable as
    ``run_epoch(state, data)``, and ``lower`` gives the program's text.
    """
    hyper = _place_hyper(kind.hyper_of(), batch_sharding)
    if host_chunk_steps:
        from jaxclip.train.host_epoch import _HostEpoch

        return _HostEpoch(
            lambda traced: _recipe_steps(kind, traced, batch_sharding),
            hyper,
            kind.train_config.batch_size,
            host_chunk_steps,
            min_partial_rows=kind.min_partial_rows,
            batch_sharding=batch_sharding,
        )
    return _TracedHyperEpoch(
        lambda traced: epoch_body(kind, traced, batch_sharding=batch_sharding), hyper
    )


def _place_hyper(values: dict, batch_sharding=None) -> dict:
    """Hyperparameter values as the program's inputs: strongly typed scalars, as a sweep's
    trial-stacked arrays give each trial (a weakly typed Python float would promote
    differently), replicated over the batch's mesh when there is one."""
    from jaxclip.parallel.distributed import place_replicated

    arrays = {name: np.asarray(jnp.array(np.asarray(value))) for name, value in values.items()}
    if batch_sharding is None:
        return jax.device_put(arrays)
    replicated = jax.sharding.NamedSharding(batch_sharding.mesh, jax.sharding.PartitionSpec())
    return place_replicated(arrays, replicated)


class _TracedHyperEpoch:
    """A jitted epoch whose hyperparameters are inputs of the program, not constants in it."""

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
