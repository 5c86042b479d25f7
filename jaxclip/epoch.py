"""One training epoch as one jitted ``lax.scan`` over a device-resident dataset."""

from collections.abc import Callable

import jax
import jax.numpy as jnp

StepFn = Callable[[dict, dict, jax.Array], tuple[dict, dict]]


def epoch_key(state: dict) -> jax.Array:
    """The epoch's key, derived on the device from the run key and the epoch counter."""
    return jax.random.fold_in(state["key"], state["epoch"])


def make_epoch_fn(step_fn: StepFn, batch_size: int):
    """Builds ``run_epoch(state, data) -> (state, metrics)``, jitted with the state donated.

    ``state`` must hold ``key`` (the run's PRNG key) and ``epoch`` (finished epochs, int32);
    ``data`` is a dict of (N, ...) device arrays. Each epoch draws a fresh permutation on the
    device and drops the last partial batch, so every step sees exactly ``batch_size`` rows
    and the step compiles once. ``metrics`` holds each step's metrics stacked: (steps, ...).
    """

    def run_epoch(state: dict, data: dict) -> tuple[dict, dict]:
        num_rows = jax.tree.leaves(data)[0].shape[0]
        num_batches = num_rows // batch_size
        permutation_key, step_key = jax.random.split(epoch_key(state))
        order = jax.random.permutation(permutation_key, num_rows)
        batches = order[: num_batches * batch_size].reshape(num_batches, batch_size)

        def body(carry, step_inputs):
            indices, step = step_inputs
            batch = jax.tree.map(lambda column: column[indices], data)
            return step_fn(carry, batch, jax.random.fold_in(step_key, step))

        state, metrics = jax.lax.scan(body, state, (batches, jnp.arange(num_batches)))
        return {**state, "epoch": state["epoch"] + 1}, metrics

    return jax.jit(run_epoch, donate_argnums=0)
