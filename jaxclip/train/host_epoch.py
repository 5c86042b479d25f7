"""Epochs over a dataset that stays in host memory (or on disk, memory-mapped).

The device holds only a chunk of steps at a time: each chunk's batches are gathered on the
host by the epoch's global permutation (drawn on the device from the run's key, exactly as
the device-resident epoch draws it), sent over, and trained by one jitted ``lax.scan`` over
the chunk's steps. The next chunk is gathered while the device works on the current one (JAX
dispatches asynchronously), so at most two chunks are in flight. Steps, keys and batches are
those of ``jaxclip.train.epoch.epoch_body``; on CPU the two paths train bitwise alike.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from jaxclip.data.arrays import read_rows
from jaxclip.errors import UserInputError, option
from jaxclip.memory import format_size
from jaxclip.parallel.distributed import host_copy, is_multi_process
from jaxclip.train.epoch import epoch_order

DATA_ON = ("auto", "device", "host")
DEFAULT_DATA_ON = "auto"  # Host streaming only where the dataset exceeds the device budget.
DEFAULT_CPU_BUDGET = 2 * 1024**3  # What ``auto`` lets a CPU "device" hold: 2 GiB.
GPU_BUDGET_SHARE = 0.5  # ``auto`` on an accelerator: half its memory for the dataset.


def dataset_bytes(data: dict) -> int:
    return sum(int(data[key].nbytes) for key in ("audio", "video"))


def step_bytes(data: dict, batch_size: int) -> int:
    """Bytes of one step's batch: a row of every column, ``batch_size`` times."""
    row = sum(
        int(np.prod(data[key].shape[1:])) * data[key].dtype.itemsize for key in ("audio", "video")
    )
    return row * batch_size


def default_budget() -> int:
    device = jax.local_devices()[0]
    if device.platform == "cpu":
        return DEFAULT_CPU_BUDGET
    stats = device.memory_stats() or {}
    limit = stats.get("bytes_limit")
    return int(limit * GPU_BUDGET_SHARE) if limit else DEFAULT_CPU_BUDGET


def choose_data_on(data_on: str, data: dict, budget: int | None) -> str:
    """``device`` or ``host``: ``auto`` streams from the host when the dataset exceeds the
    budget (``--device-data-budget``, by default a share of the device's memory)."""
    if data_on != "auto":
        return data_on
    budget = default_budget() if budget is None else budget
    return "host" if dataset_bytes(data) > budget else "device"


def chunk_steps(data: dict, batch_size: int, budget: int | None, num_batches: int) -> int:
    """Steps per streamed chunk: two chunks (the one training, the one being gathered) fit
    in the budget."""
    budget = default_budget() if budget is None else budget
    one_step = step_bytes(data, batch_size)
    steps = budget // (2 * one_step)
    if steps < 1:
        raise UserInputError(
            f"{option('device_data_budget')} {format_size(budget)} is too small for one step's "
            f"batch: streaming needs two batches of {format_size(one_step)} ({batch_size} rows), "
            f"at least {format_size(2 * one_step)}"
        )
    return int(min(steps, max(num_batches, 1)))


class HostEpoch:
    """``run_epoch`` for a host-resident dataset, made by ``jaxclip.train.runners.make_epoch``.

    ``make_steps(hyper)`` gives ``(step_fn, partial_step_fn)`` of the kind's recipe, built from
    the traced hyperparameters ``hyper``, which every chunk's program takes as inputs, as the
    device-resident epoch does; ``plan_of(num_rows)`` is the kind's ``EpochPlan``; so the two
    train bitwise alike. A memory-mapped dataset's rows are read from its files
    (``fileio.read_rows``), so only the chunks count in the process's memory, never the
    pages of the map.
    """

    transfers = "allow"  # Streaming is the point: chunks go to the device.

    def __init__(self, make_steps, hyper: dict, plan_of, steps_per_chunk: int, batch_sharding=None):
        self.plan_of, self.steps_per_chunk, self.hyper = plan_of, steps_per_chunk, hyper
        self.batch_sharding = batch_sharding

        def keep_replicated(state):
            # The state leaves every chunk laid out as it came in (replicated), so every
            # chunk and epoch runs the one compiled program and rounds alike.
            if batch_sharding is None:
                return state
            replicated = jax.sharding.NamedSharding(batch_sharding.mesh, PartitionSpec())
            return jax.lax.with_sharding_constraint(state, replicated)

        def chunk(state, batches, steps, step_key, hyper):
            step_fn, _ = make_steps(hyper)

            def body(carry, inputs):
                batch, step = inputs
                return step_fn(carry, batch, jax.random.fold_in(step_key, step))

            state, metrics = jax.lax.scan(body, state, (batches, steps))
            return keep_replicated(state), metrics

        self._chunk = jax.jit(chunk, donate_argnums=0)
        self._order = jax.jit(epoch_order, static_argnums=1)

        def partial(state, batch, key, hyper, plan):
            _, partial_step_fn = make_steps(hyper)
            state, metrics = partial_step_fn(
                state, batch, plan.partial_mask(), plan.partial_key(key)
            )
            return keep_replicated(state), metrics

        self._partial = jax.jit(partial, donate_argnums=0, static_argnums=4)

    def _chunk_sharding(self):
        """(steps, batch, ...) arrays split over the mesh along the batch axis."""
        spec = jax.sharding.PartitionSpec(None, *self.batch_sharding.spec)
        return jax.sharding.NamedSharding(self.batch_sharding.mesh, spec)

    def _local_columns(self, batch_size: int) -> slice:
        """This process's rows of each global batch (all of them with a single process)."""
        if self.batch_sharding is None or not is_multi_process():
            return slice(None)
        indices = self._chunk_sharding().addressable_devices_indices_map((1, batch_size))
        starts = [index[1].start or 0 for index in indices.values()]
        stops = [
            batch_size if index[1].stop is None else index[1].stop for index in indices.values()
        ]
        return slice(min(starts), max(stops))

    def _put(self, data: dict, rows: np.ndarray):
        """Gathers this process's rows of ``rows`` (steps, batch) and places them, split over
        the mesh along the batch axis if there is one."""
        local = self._gather(data, rows[:, self._local_columns(rows.shape[1])])
        if self.batch_sharding is None:
            return jax.device_put(local)
        sharding = self._chunk_sharding()
        if not is_multi_process():
            return jax.device_put(local, sharding)
        return {
            key: jax.make_array_from_process_local_data(
                sharding, value, (*rows.shape, *value.shape[2:])
            )
            for key, value in local.items()
        }

    def _gather(self, data: dict, rows: np.ndarray) -> dict:
        """The rows ``rows`` (steps, batch) of each column, as (steps, batch, ...) arrays."""
        flat = rows.reshape(-1)
        return {
            key: read_rows(data[key], flat).reshape(*rows.shape, *data[key].shape[1:])
            for key in ("audio", "video")
        }

    def compile_for(self, state, data):
        """Compiles the full-chunk program now (so the loop reports it) and returns the epoch."""
        plan = self.plan_of(data["audio"].shape[0])
        steps = min(self.steps_per_chunk, max(plan.num_batches, 1))
        template = {
            key: jax.ShapeDtypeStruct((steps, plan.batch_size, *data[key].shape[1:]), np.float32)
            for key in ("audio", "video")
        }
        step_indices = jax.ShapeDtypeStruct((steps,), np.int32)
        key = jax.eval_shape(lambda s: epoch_order(s, plan.num_rows)[1], state)
        self._chunk.lower(state, template, step_indices, key, self.hyper).compile()
        return self

    def __call__(self, state, data):
        """One epoch; returns ``(state, metrics)`` with each step's metrics stacked."""
        plan = self.plan_of(data["audio"].shape[0])
        order, step_key = self._order(state, plan.num_rows)
        order = host_copy(order)
        batches = plan.full_batches(order)
        starts = list(range(0, plan.num_batches, self.steps_per_chunk))
        metrics = []

        def prepare(start):
            rows = batches[start : start + self.steps_per_chunk]
            steps = np.arange(start, start + rows.shape[0], dtype=np.int32)
            return self._put(data, rows), steps

        ready = prepare(starts[0]) if starts else None
        for index in range(len(starts)):
            chunk_batches, chunk_steps_ = ready
            state, chunk_metrics = self._chunk(
                state, chunk_batches, chunk_steps_, step_key, self.hyper
            )
            metrics.append(chunk_metrics)
            # Gathered while the device trains the chunk just dispatched; then wait for that
            # chunk, or asynchronous dispatch would queue every chunk of the epoch (and hold
            # all their batches) before the first one is done.
            ready = prepare(starts[index + 1]) if index + 1 < len(starts) else None
            jax.block_until_ready(chunk_metrics)
        if plan.partial_rows:
            batch = self._put(data, plan.partial_batch(order, np)[None])
            batch = jax.tree.map(lambda column: column[0], batch)
            state, last = self._partial(state, batch, step_key, self.hyper, plan)
            metrics.append(jax.tree.map(lambda one: one[None], last))
        stacked = jax.tree.map(lambda *parts: jnp.concatenate(parts), *metrics)
        return {**state, "epoch": state["epoch"] + 1}, stacked
