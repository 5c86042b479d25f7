"""One epoch of a kind of run: its key, its permutation, its plan of batches (the full ones and
the padded, masked partial one), and the scan of the kind's step over them.

``epoch_body(kind, hyper)`` is the unjitted epoch of traced hyperparameters, what a sweep's
group writes out once per trial and what a single run jits (``jaxclip.train.runners``). A
host-streamed epoch (``jaxclip.train.host_epoch``) walks the same ``EpochPlan`` on the host.
"""

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxclip.errors import UserInputError, field
from jaxclip.train.config import RECIPE_RULES
from jaxclip.train.kind import RunKind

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


def partial_batch_rows(num_rows: int, batch_size: int, min_rows: int) -> int:
    """Rows of the trailing partial batch that a masked step trains (0 when there is none)."""
    remainder = num_rows % batch_size
    return remainder if remainder >= min_rows else 0


def samples_per_epoch(num_rows: int, train_config, min_partial_rows: int) -> int:
    """Rows trained per epoch: full batches, plus the partial one if the recipe trains it."""
    full = (num_rows // train_config.batch_size) * train_config.batch_size
    if not train_config.rules().train_partial_batch:
        return full
    return full + partial_batch_rows(num_rows, train_config.batch_size, min_partial_rows)


@dataclasses.dataclass(frozen=True)
class EpochPlan:
    """Which rows each step of an epoch trains, given the epoch's permutation ``order``: the
    full batches in order, then (where ``partial_rows``) the partial batch, zero-padded to the
    batch size by repeating ``order[0]``, which its mask keeps out of every statistic. The
    same plan serves an epoch on the device (``order`` traced) and one streamed from the host
    (``order`` a numpy copy): ``xp`` is the array module of ``order``."""

    num_rows: int
    batch_size: int
    partial_rows: int  # 0: the recipe drops the partial batch, or there is none.

    @classmethod
    def of(cls, num_rows: int, batch_size: int, trains_partial: bool, min_partial_rows: int):
        rows = partial_batch_rows(num_rows, batch_size, min_partial_rows) if trains_partial else 0
        return cls(num_rows, batch_size, rows)

    @property
    def num_batches(self) -> int:
        return self.num_rows // self.batch_size

    def full_batches(self, order):
        """(num_batches, batch_size) row indices of the full batches."""
        return order[: self.num_batches * self.batch_size].reshape(
            self.num_batches, self.batch_size
        )

    def partial_batch(self, order, xp=jnp):
        """(batch_size,) row indices of the padded partial batch."""
        tail = order[self.num_batches * self.batch_size :]
        padding = xp.full(self.batch_size - self.partial_rows, order[0])
        return xp.concatenate([tail, padding])

    def partial_key(self, step_key: jax.Array) -> jax.Array:
        """The partial batch's key: the step after the last full one."""
        return jax.random.fold_in(step_key, self.num_batches)

    def partial_mask(self) -> jax.Array:
        """The partial batch's real rows; built inside the program, where XLA folds it alike
        on either path."""
        return jnp.arange(self.batch_size) < self.partial_rows


def with_matmul_precision(step_fn, precision: str):
    """``step_fn`` traced under ``jax.default_matmul_precision(precision)``, so every float32
    matmul of the step carries that precision explicitly, whatever the backend's default."""

    def step(*args, **kwargs):
        with jax.default_matmul_precision(precision):
            return step_fn(*args, **kwargs)

    return step


def require_min_rows(
    data: dict,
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


def recipe_steps(kind: RunKind, hyper: dict, batch_sharding=None):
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


def epoch_plan(kind: RunKind, num_rows: int) -> EpochPlan:
    train_config = kind.train_config
    trains_partial = train_config.rules().train_partial_batch
    return EpochPlan.of(num_rows, train_config.batch_size, trains_partial, kind.min_partial_rows)


def epoch_body(kind: RunKind, hyper: dict, *, batch_sharding=None):
    """``run_epoch(state, data) -> (state, metrics)``, unjitted: the epoch of ``kind`` whose
    hyperparameters are the (traced) scalars ``hyper``.

    ``state`` holds ``key`` (the run's PRNG key) and ``epoch`` (finished epochs, int32);
    ``data`` is a dict of (N, ...) device arrays. Each epoch draws a fresh permutation on the
    device and scans the step over its full batches, so the step compiles once for them; the
    partial batch follows where the plan trains it. ``metrics`` holds each step's metrics
    stacked: (steps, ...). ``batch_sharding`` (``jaxclip.parallel.devices``) splits each
    gathered batch over a mesh.
    """
    step_fn, partial_step_fn = recipe_steps(kind, hyper, batch_sharding)

    def gather(data, indices):
        batch = jax.tree.map(lambda column: column[indices], data)
        if batch_sharding is None:
            return batch
        return jax.lax.with_sharding_constraint(batch, batch_sharding)

    def run_epoch(state: dict, data: dict) -> tuple[dict, dict]:
        plan = epoch_plan(kind, jax.tree.leaves(data)[0].shape[0])
        order, step_key = epoch_order(state, plan.num_rows)

        def body(carry, step_inputs):
            indices, step = step_inputs
            return step_fn(carry, gather(data, indices), jax.random.fold_in(step_key, step))

        steps = (plan.full_batches(order), jnp.arange(plan.num_batches))
        state, metrics = jax.lax.scan(body, state, steps)
        if plan.partial_rows:
            batch = gather(data, plan.partial_batch(order))
            key = plan.partial_key(step_key)
            state, last = partial_step_fn(state, batch, plan.partial_mask(), key)
            metrics = jax.tree.map(
                lambda stacked, one: jnp.concatenate([stacked, one[None]]), metrics, last
            )
        return {**state, "epoch": state["epoch"] + 1}, metrics

    return run_epoch
