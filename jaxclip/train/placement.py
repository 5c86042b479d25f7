"""Where a run's training happens: over which devices, and whether the data lives on them."""

import dataclasses

from jax.sharding import Mesh

from jaxclip.errors import UserInputError, option
from jaxclip.memory import (
    format_size,
)
from jaxclip.parallel.devices import batch_sharding, check_batch_divisible, data_mesh
from jaxclip.parallel.distributed import is_multi_process
from jaxclip.train.host_epoch import (
    DEFAULT_DATA_ON,
    choose_data_on,
    chunk_steps,
    dataset_bytes,
)


@dataclasses.dataclass
class Placement:
    mesh: Mesh
    host_data: bool  # Streamed from the host in chunks of steps, not held on the devices.
    epoch_options: dict  # For jaxclip.train.runners.make_epoch.
    notes: tuple[str, ...] = ()  # Shown once the run is open.


def plan_placement(
    train_config, train_data: dict, *, devices=None, data_on=DEFAULT_DATA_ON, budget=None
) -> Placement:
    """Checks the device count and the budget against the batch, before anything is written."""
    mesh = data_mesh(devices)
    batch_size = train_config.batch_size
    check_batch_divisible(batch_size, mesh)
    options = {"batch_sharding": batch_sharding(mesh)}
    if is_multi_process():
        if data_on == "device":
            raise UserInputError(
                f"{option('data_on')} device needs one process; with several, each process "
                f"streams its own rows of each batch from the host ({option('data_on')} host or "
                "auto)"
            )
        data_on = "host"
    host = choose_data_on(data_on, train_data, budget) == "host"
    notes = ()
    if host:
        num_batches = train_data["audio"].shape[0] // batch_size
        steps = chunk_steps(train_data, batch_size, budget, num_batches)
        options["host_chunk_steps"] = steps
        notes = (
            f"note: the dataset ({format_size(dataset_bytes(train_data))}) stays on the host "
            f"and is streamed to the device in chunks of {steps} steps",
        )
    return Placement(mesh, host, options, notes)
