"""One training epoch as one jitted ``lax.scan`` over a device-resident dataset."""

from collections.abc import Callable

import jax
import jax.numpy as jnp

StepFn = Callable[[dict, dict, jax.Array], tuple[dict, dict]]
# ``(state, batch, mask, key) -> (state, metrics)``: a step on a zero-padded batch whose real
# rows ``mask`` (B,) marks.
MaskedStepFn = Callable[[dict, dict, jax.Array, jax.Array], tuple[dict, dict]]


def epoch_key(state: dict) -> jax.Array:
    """The epoch's key, derived on the device from the run key and the epoch counter."""
    return jax.random.fold_in(state["key"], state["epoch"])


def epoch_order(state: dict, num_rows: int) -> tuple[jax.Array, jax.Array]:
    """``(order, step_key)``: the epoch's permutation of the rows, and its per-step key."""
    permutation_key, step_key = jax.random.split(epoch_key(state))
    return jax.random.permutation(permutation_key, num_rows), step_key


def partial_batch_rows(num_rows: int, batch_size: int, min_rows: int = 1) -> int:
    """Rows of the trailing partial batch that a masked step trains (0 when there is none)."""
    remainder = num_rows % batch_size
    return remainder if remainder >= min_rows else 0


def samples_per_epoch(num_rows: int, train_config, min_partial_rows: int = 1) -> int:
    """Rows trained per epoch: full batches, plus the partial one if the recipe trains it."""
    full = (num_rows // train_config.batch_size) * train_config.batch_size
    if not train_config.rules().train_partial_batch:
        return full
    return full + partial_batch_rows(num_rows, train_config.batch_size, min_partial_rows)


def make_epoch_fn(
    step_fn: StepFn,
    batch_size: int,
    *,
    partial_step_fn: MaskedStepFn | None = None,
    min_partial_rows: int = 1,
    batch_sharding=None,
):
    """``epoch_body`` jitted with the state donated: what a single run compiles."""
    body = epoch_body(
        step_fn,
        batch_size,
        partial_step_fn=partial_step_fn,
        min_partial_rows=min_partial_rows,
        batch_sharding=batch_sharding,
    )
    return jax.jit(body, donate_argnums=0)


def epoch_body(
    step_fn: StepFn,
    batch_size: int,
    *,
    partial_step_fn: MaskedStepFn | None = None,
    min_partial_rows: int = 1,
    batch_sharding=None,
):
    """Builds ``run_epoch(state, data) -> (state, metrics)``, unjitted, so a sweep can group it.

    ``state`` must hold ``key`` (the run's PRNG key) and ``epoch`` (finished epochs, int32);
    ``data`` is a dict of (N, ...) device arrays. Each epoch draws a fresh permutation on the
    device and scans ``step_fn`` over its full batches, so the step compiles once for them.
    The trailing partial batch is dropped, unless ``partial_step_fn`` is given: then it is
    zero-padded to ``batch_size`` and trained last, with a mask of its real rows (when it has
    at least ``min_partial_rows``). ``metrics`` holds each step's metrics stacked: (steps, ...).
    ``batch_sharding`` (see ``jaxclip.parallel.devices``) splits each gathered batch over a mesh.
    """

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


def with_matmul_precision(step_fn, precision: str):
    """``step_fn`` traced under ``jax.default_matmul_precision(precision)``, so every float32
    matmul of the step carries that precision explicitly, whatever the backend's default."""

    def step(*args, **kwargs):
        with jax.default_matmul_precision(precision):
            return step_fn(*args, **kwargs)

    return step
