"""What the host loop (``jaxclip.train.trainer``) drives: a ``Runner`` advances one or more
lanes (runs) an epoch at a time. A single run is one lane, on its device, data parallel over
a mesh, or streamed from the host; a sweep's group is many (``jaxclip.train.trials``).

``make_epoch(kind)`` is a single run's epoch: ``epoch_body`` jitted with the state donated,
and the run's own hyperparameter values (``kind.hyper_of()``) passed to the program as inputs,
never baked into it. So on device-resident data a run equals the same trial of a sweep
bitwise: XLA computes with inputs exactly as it computes each trial, where constants would be
folded and rounded otherwise.
"""

from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.parallel.distributed import host_copy, place_replicated
from jaxclip.train.epoch import epoch_body, epoch_plan, recipe_steps
from jaxclip.train.kind import RunKind


class Runner(Protocol):
    # What was compiled, for the line the loop prints ("the epoch", "one epoch of 3 trials").
    compiled_what: str
    # The transfer guard of an epoch: "disallow" (any hidden host<->device copy inside the
    # epoch is a bug), or "allow" where streaming rows to the device is the point.
    transfers: str

    def compile(self) -> None:
        """Compiles the epoch's program (the loop times it)."""

    def advance(self, epoch: int, active: list[bool]) -> tuple[list, list]:
        """Trains ``epoch`` for the ``active`` lanes; returns ``(metrics, states)`` by lane: each
        active lane's per-step metrics as host arrays (None for an inactive lane) and every
        lane's state after the epoch. Every copy between host and devices is explicit."""

    def retire(self, lane: int) -> None:
        """``lane`` trains no more (finished, diverged or stopped early): a runner whose lanes
        share products stops computing it; its state stays the one ``advance`` last gave."""


class SingleRun:
    """One run's epoch (``make_epoch``) over its data: one lane."""

    compiled_what = "the epoch"

    def __init__(self, run_epoch, state: dict, data: dict):
        self.run_epoch, self.state, self.data = run_epoch, state, data
        self.transfers = run_epoch.transfers
        self._compiled = None

    def compile(self) -> None:
        self._compiled = self.run_epoch.compile_for(self.state, self.data)

    def advance(self, epoch: int, active: list[bool]) -> tuple[list, list]:
        del epoch, active  # The loop advances a single run at every epoch it runs.
        self.state, metrics = self._compiled(self.state, self.data)
        # With several processes each reads its own replica of the (replicated) metrics.
        return [host_copy(metrics)], [self.state]

    def retire(self, lane: int) -> None:
        del lane  # Its one lane retiring ends the loop.


def make_epoch(kind: RunKind, *, batch_sharding=None, host_chunk_steps: int | None = None):
    """A run's epoch, ``run_epoch(state, data) -> (state, metrics)``; ``compile_for(state,
    data)`` compiles it for ``SingleRun`` and ``lower`` gives the program's text.
    ``host_chunk_steps`` streams a host-resident dataset in chunks of that many steps
    (``jaxclip.train.host_epoch``), with the same traced inputs."""
    hyper = _place_hyper(kind.hyper_of(), batch_sharding)
    if host_chunk_steps:
        from jaxclip.train.host_epoch import HostEpoch

        return HostEpoch(
            lambda traced: recipe_steps(kind, traced, batch_sharding),
            hyper,
            lambda num_rows: epoch_plan(kind, num_rows),
            host_chunk_steps,
            batch_sharding=batch_sharding,
        )
    return TracedHyperEpoch(
        lambda traced: epoch_body(kind, traced, batch_sharding=batch_sharding), hyper
    )


def _place_hyper(values: dict, batch_sharding=None) -> dict:
    """Hyperparameter values as the program's inputs: strongly typed scalars, as a sweep's
    trial-stacked arrays give each trial (a weakly typed Python float would promote
    differently), replicated over the batch's mesh when there is one."""
    arrays = {name: np.asarray(jnp.array(np.asarray(value))) for name, value in values.items()}
    if batch_sharding is None:
        return jax.device_put(arrays)
    replicated = jax.sharding.NamedSharding(batch_sharding.mesh, jax.sharding.PartitionSpec())
    return place_replicated(arrays, replicated)


class TracedHyperEpoch:
    """A jitted epoch whose hyperparameters are inputs of the program, not constants in it."""

    transfers = "disallow"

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
