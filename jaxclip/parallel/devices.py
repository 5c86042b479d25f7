"""Data parallelism over a process's devices: a 1-D mesh whose ``data`` axis splits the batch.

Parameters, optimizer state and a device-resident dataset are replicated on every device; each
step's global batch is gathered by the same global permutation as on one device and then
sharded over the mesh, so XLA's partitioner (GSPMD) inserts the collectives: the contrastive
loss sees every audio against every video of the global batch, and BatchNorm's statistics are
over the global batch. The math does not depend on the device count.
"""

import os

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxclip.errors import UserInputError, field, option

DATA_AXIS = "data"


def data_mesh(num_devices: int | None = None) -> Mesh:
    """The mesh over the first ``num_devices`` local devices (all of them by default); with
    several processes, over every device of every process."""
    if jax.process_count() > 1:
        if num_devices is not None:
            raise UserInputError(
                f"{option('devices')} applies to one process; with several processes every "
                "device of every process is used"
            )
        return Mesh(jax.devices(), (DATA_AXIS,))
    devices = jax.local_devices()
    if num_devices is None:
        num_devices = len(devices)
    if num_devices > len(devices):
        raise UserInputError(
            f"{option('devices')} {num_devices}: only {len(devices)} {devices[0].platform} device"
            f"{'s are' if len(devices) > 1 else ' is'} present"
        )
    return Mesh(devices[:num_devices], (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding | None:
    """How a step's (B, ...) batch is laid out: split by rows; None on a single device, where
    the step compiles exactly as it always did."""
    if mesh.size == 1:
        return None
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def check_batch_divisible(batch_size: int, mesh: Mesh) -> None:
    count = mesh.size
    if batch_size % count:
        below, above = batch_size - batch_size % count, batch_size - batch_size % count + count
        options = f"{below} or {above}" if below else f"{above}"
        raise UserInputError(
            f"{field('batch_size')} {batch_size} is not divisible by the {count} devices; use a "
            f"multiple of {count}, such as {options} (or fewer {option('devices')})"
        )


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, as taskset or a cgroup sets it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def split_cpu_into_devices(count: int | None = None) -> int:
    """Presents the host CPU as ``count`` JAX devices (default: one per usable core); returns
    how many CPU devices the process has.

    Several CPU devices run their programs concurrently, each on its own runtime thread, where
    one device's program keeps the cores busy only as far as its own operations allow. A sweep
    spreads its trials over them. The split must precede JAX's first operation: once the
    backend is up (a command run inside a process that already used JAX), or where the user
    chose a device count (``XLA_FLAGS``, ``JAX_NUM_CPU_DEVICES``), the devices stay as they are.
    """
    chosen = count or usable_cores()
    user_set = "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    if count is None and (user_set or jax.config.jax_num_cpu_devices != -1):
        chosen = None
    if chosen is not None:
        try:
            jax.config.update("jax_num_cpu_devices", chosen)
        except RuntimeError:  # The backend is already initialised.
            pass
    return len(jax.devices("cpu"))
