"""The pieces of an epoch that every way of running one shares: its key, its permutation, its
partial batch and its row count. ``jaxclip.train.recipe`` makes them into epochs."""

from collections.abc import Callable

import jax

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


def with_matmul_precision(step_fn, precision: str):
    """``step_fn`` traced under ``jax.default_matmul_precision(precision)``, so every float32
    matmul of the step carries that precision explicitly, whatever the backend's default."""

    def step(*args, **kwargs):
        with jax.default_matmul_precision(precision):
            return step_fn(*args, **kwargs)

    return step
