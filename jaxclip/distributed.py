"""Many processes (hosts) training one run, on JAX's own multi-controller runtime.

Every process runs the same program; ``jax.distributed.initialize`` connects them through a
coordinator, and the mesh of ``jaxclip.devices`` then spans every process's devices. Each
process reads only its own rows of each global batch (``jaxclip.streaming``) and only process
0 writes the run directory: checkpoints, metrics and the progress bar. On CPU the processes'
collectives go over gloo.
"""

import os
import socket
import time

import jax
import numpy as np

from jaxclip.errors import UserInputError

# Environments in which ``jax.distributed.initialize()`` finds its cluster by itself.
CLUSTER_HINTS = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "JAX_COORDINATOR_ADDRESS")


def add_distributed_arguments(parser) -> None:
    from jaxclip.arguments import positive_int

    parser.add_argument(
        "--coordinator",
        help="HOST:PORT of process 0: start the multi-process runtime (default: only when a "
        "cluster environment such as SLURM's names more than one task)",
    )
    parser.add_argument("--num-processes", type=positive_int, help="with --coordinator")
    parser.add_argument("--process-id", type=int, help="with --coordinator: 0 .. N-1")
    parser.add_argument(
        "--coordinator-timeout",
        type=positive_int,
        default=120,
        help="seconds to wait for every process to join before giving up (120)",
    )


def _cluster_size() -> int:
    for name in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        if os.environ.get(name, "").isdigit():
            return int(os.environ[name])
    return 2 if os.environ.get("JAX_COORDINATOR_ADDRESS") else 1


def start_distributed(args) -> None:
    """Starts the runtime when asked to (or when the environment names a cluster); must run
    before anything touches a JAX device. Bad flags are one-line errors."""
    if args.coordinator is None:
        if args.num_processes is not None or args.process_id is not None:
            raise UserInputError("--num-processes and --process-id need --coordinator HOST:PORT")
        if _cluster_size() > 1:
            _initialize(args.coordinator_timeout)
        return
    host, _, port = args.coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise UserInputError(f"--coordinator {args.coordinator!r}: expected HOST:PORT")
    if args.num_processes is None or args.process_id is None:
        raise UserInputError("--coordinator needs --num-processes and --process-id")
    if not 0 <= args.process_id < args.num_processes:
        raise UserInputError(
            f"--process-id {args.process_id} is out of range for --num-processes "
            f"{args.num_processes} (0 .. {args.num_processes - 1})"
        )
    if args.process_id != 0:
        _wait_for_coordinator(host, int(port), args.coordinator_timeout)
    _initialize(
        args.coordinator_timeout,
        coordinator_address=args.coordinator,
        num_processes=args.num_processes,
        process_id=args.process_id,
    )


def _wait_for_coordinator(host: str, port: int, timeout: int) -> None:
    """Waits until process 0's coordinator accepts connections, at most ``timeout`` seconds.

    XLA's coordination client aborts the whole process (a C++ fatal error, no exception)
    when it cannot connect, so the address is probed here first, for a clean error."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, port), timeout=2):
                return
        except OSError as error:
            if time.monotonic() >= deadline:
                raise UserInputError(
                    f"could not start the multi-process runtime: the coordinator "
                    f"{host}:{port} did not answer within {timeout} s ({error.strerror or error})"
                ) from None
            time.sleep(0.5)


def _initialize(timeout: int, **where) -> None:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(initialization_timeout=timeout, **where)
    except Exception as error:  # The runtime raises plain RuntimeErrors and XlaRuntimeErrors.
        detail = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        target = where.get("coordinator_address", "the cluster's coordinator")
        raise UserInputError(
            f"could not start the multi-process runtime with {target} within {timeout} s "
            f"({detail[:200]})"
        ) from None


def is_main_process() -> bool:
    return jax.process_index() == 0


def is_multi_process() -> bool:
    return jax.process_count() > 1


def host_copy(tree):
    """numpy copies of a tree of (fully replicated) arrays, read from this process's own
    replica: no collective, so process 0 alone can write them."""

    def local(leaf):
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            return np.asarray(leaf.addressable_data(0))
        return np.asarray(leaf)

    return jax.tree.map(local, tree)


def place_replicated(tree, sharding):
    """The same value on every device of ``sharding``'s mesh, across processes too (each
    process passes its own identical copy)."""
    if not is_multi_process():
        return jax.device_put(tree, sharding)
    return jax.tree.map(
        lambda leaf: jax.make_array_from_process_local_data(sharding, np.asarray(leaf)), tree
    )
