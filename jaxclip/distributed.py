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
    from jaxclip.arguments import non_negative_int, positive_int

    parser.add_argument(
        "--coordinator",
        help="HOST:PORT of process 0: start the multi-process runtime (default: only when a "
        "cluster environment such as SLURM's names more than one task)",
    )
    parser.add_argument("--num-processes", type=positive_int, help="with --coordinator")
    parser.add_argument("--process-id", type=non_negative_int, help="with --coordinator: 0 .. N-1")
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
    if not 1 <= int(port) <= 65535:
        raise UserInputError(f"--coordinator {args.coordinator!r}: port {port} is not in 1-65535")
    if args.num_processes is None or args.process_id is None:
        raise UserInputError("--coordinator needs --num-processes and --process-id")
    if not 0 <= args.process_id < args.num_processes:
        raise UserInputError(
            f"--process-id {args.process_id} is out of range for --num-processes "
            f"{args.num_processes} (0 .. {args.num_processes - 1})"
        )
    if args.process_id == 0:
        _gather_processes(int(port), args.num_processes, args.coordinator_timeout)
    else:
        _join_coordinator(host, int(port), args.process_id, args.coordinator_timeout)
    _initialize(
        args.coordinator_timeout,
        coordinator_address=args.coordinator,
        num_processes=args.num_processes,
        process_id=args.process_id,
    )


# XLA's coordination service aborts the whole process (a C++ fatal error, no exception) when
# a peer cannot connect or when peers are missing at its timeout. So the processes first meet
# on the coordinator's port over a plain socket: process 0 listens, every other process says
# who it is, and only when all are there does process 0 close the socket, answer "go" and
# start the runtime's own service on that port. Anyone missing is then a clean error.
_GO = b"go\n"


def _gather_processes(port: int, count: int, timeout: int) -> None:
    """Process 0: waits at most ``timeout`` seconds for processes 1 .. count-1 to check in."""
    deadline = time.monotonic() + timeout
    family = socket.AF_INET6 if socket.has_dualstack_ipv6() else socket.AF_INET
    joined = {}
    try:
        with socket.create_server(
            ("", port), family=family, dualstack_ipv6=family == socket.AF_INET6
        ) as server:
            while len(joined) < count - 1:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    missing = sorted(set(range(1, count)) - joined.keys())
                    raise UserInputError(
                        f"could not start the multi-process runtime: process(es) "
                        f"{', '.join(map(str, missing))} of {count} did not join the "
                        f"coordinator on port {port} within {timeout} s"
                    )
                server.settimeout(remaining)
                try:
                    connection, _ = server.accept()
                    connection.settimeout(max(deadline - time.monotonic(), 1))
                    line = connection.makefile("rb").readline().strip()
                except OSError:  # A timeout, or a peer that hung up mid-hello: look again.
                    continue
                if line.isdigit() and 0 < int(line) < count:
                    joined[int(line)] = connection
                else:
                    connection.close()
        for connection in joined.values():
            with connection:
                connection.sendall(_GO)
                connection.recv(1)  # The peer hangs up first, so its side holds TIME_WAIT.
    except OSError as error:
        raise UserInputError(
            f"could not start the multi-process runtime: port {port} ({error.strerror or error})"
        ) from None
    finally:
        for connection in joined.values():
            connection.close()


def _join_coordinator(host: str, port: int, process_id: int, timeout: int) -> None:
    """Any other process: checks in with process 0, waits for its "go", then for the runtime's
    service on the same port; gives up with a clean error after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout

    def connect():
        while True:
            try:
                return socket.create_connection((host, port), timeout=2)
            except OSError as error:
                if time.monotonic() >= deadline:
                    raise UserInputError(
                        f"could not start the multi-process runtime: the coordinator "
                        f"{host}:{port} did not answer within {timeout} s "
                        f"({error.strerror or error})"
                    ) from None
                time.sleep(0.5)

    with connect() as connection:
        try:
            connection.settimeout(max(deadline - time.monotonic(), 1))
            connection.sendall(f"{process_id}\n".encode())
            answer = connection.recv(len(_GO))
        except OSError:
            answer = b""
    if answer != _GO:
        raise UserInputError(
            f"could not start the multi-process runtime: the coordinator {host}:{port} did "
            f"not gather every process within {timeout} s"
        )
    connect().close()  # The runtime's own service is up once its port accepts again.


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
