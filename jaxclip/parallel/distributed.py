"""Many processes (hosts) training one run, on JAX's own multi-controller runtime.

Every process runs the same program; ``jax.distributed.initialize`` connects them through a
coordinator, and the mesh of ``jaxclip.parallel.devices`` then spans every process's devices. Each
process reads only its own rows of each global batch (``jaxclip.train.host_epoch``) and only process
0 writes the run directory: checkpoints, metrics and the progress bar. On CPU the processes'
collectives go over gloo.
"""

import dataclasses
import json
import os
import socket
import time

import jax
import numpy as np

from jaxclip.errors import UserInputError, first_line, option

# Environments in which ``jax.distributed.initialize()`` finds its cluster by itself.
CLUSTER_HINTS = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "JAX_COORDINATOR_ADDRESS")


def _cluster_size() -> int:
    for name in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        if os.environ.get(name, "").isdigit():
            return int(os.environ[name])
    return 2 if os.environ.get("JAX_COORDINATOR_ADDRESS") else 1


@dataclasses.dataclass(frozen=True)
class DistributedOptions:
    """How this process joins a run of several: process 0's HOST:PORT, the number of processes
    and this one's id (all None for a run of one, unless a cluster environment names more),
    and how long the processes wait for each other."""

    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    coordinator_timeout: int = 120


def describe_difference(ours: dict, theirs: dict, process_id: int) -> str | None:
    """One line naming the first setting (a key of the agreements, as the caller names it) in
    which process ``process_id`` differs from process 0, or None when they agree."""
    for name in sorted(set(ours) | set(theirs)):
        mine, other = ours.get(name), theirs.get(name)
        if mine != other:
            return (
                f"the processes of this run disagree: process {process_id} has {name} "
                f"{other!r}, process 0 has {mine!r}; start every process with the same flags "
                "and data"
            )
    return None


def start_distributed(options: DistributedOptions, agreement: dict | None = None) -> None:
    """Starts the runtime when asked to (or when the environment names a cluster); must run
    before anything touches a JAX device. Bad options are one-line errors. With a
    coordinator, every process first checks that the others bring the same ``agreement``
    (JSON values by the names a difference is reported under) and the same number of
    processes; all of them exit with one line naming a difference."""
    coordinator, count, process_id = options.coordinator, options.num_processes, options.process_id
    timeout = options.coordinator_timeout
    if coordinator is None:
        if count is not None or process_id is not None:
            raise UserInputError(
                f"{option('num_processes')} and {option('process_id')} need "
                f"{option('coordinator')} HOST:PORT"
            )
        if _cluster_size() > 1:
            _initialize(timeout)
        return
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise UserInputError(f"{option('coordinator')} {coordinator!r}: expected HOST:PORT")
    if not 1 <= int(port) <= 65535:
        raise UserInputError(
            f"{option('coordinator')} {coordinator!r}: port {port} is not in 1-65535"
        )
    if count is None or process_id is None:
        raise UserInputError(
            f"{option('coordinator')} needs {option('num_processes')} and {option('process_id')}"
        )
    if not 0 <= process_id < count:
        raise UserInputError(
            f"{option('process_id')} {process_id} is out of range for "
            f"{option('num_processes')} {count} (0 .. {count - 1})"
        )
    # As JSON, so process 0's own record compares equal to what its peers send.
    agreement = json.loads(json.dumps({**(agreement or {}), PROCESS_COUNT: count}, default=str))
    if process_id == 0:
        _gather_processes(int(port), count, timeout, agreement)
    else:
        _join_coordinator(host, int(port), process_id, timeout, agreement)
    _initialize(
        timeout, coordinator_address=coordinator, num_processes=count, process_id=process_id
    )


# The process count's name in an agreement: compared whatever else the caller brings.
PROCESS_COUNT = "the number of processes"


# XLA's coordination service aborts the whole process (a C++ fatal error, no exception) when
# a peer cannot connect or when peers are missing at its timeout, and gloo aborts when the
# processes' programs differ. So the processes first meet on the coordinator's port over a
# plain socket: process 0 listens, every other process says who it is and what it will run
# (its agreement, one JSON line), and only when all are there and agree does process 0 close
# the socket, answer "go" and start the runtime's own service on that port. A missing process
# or a difference is then a clean error on every process.
_GO = "go"
_DIFFER = "differ "


def _gather_processes(port: int, count: int, timeout: int, agreement: dict) -> None:
    """Process 0: waits at most ``timeout`` seconds for processes 1 .. count-1 to check in,
    each with the same ``agreement``."""
    deadline = time.monotonic() + timeout
    family = socket.AF_INET6 if socket.has_dualstack_ipv6() else socket.AF_INET
    joined, refused = {}, []
    difference = None
    try:
        with socket.create_server(
            ("", port), family=family, dualstack_ipv6=family == socket.AF_INET6
        ) as server:
            while len(joined) < count - 1 and difference is None:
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
                    line = connection.makefile("rb").readline().decode(errors="replace")
                except OSError:  # A timeout, or a peer that hung up mid-hello: look again.
                    continue
                peer, theirs = _parse_hello(line)
                if peer is None:
                    connection.close()
                    continue
                difference = describe_difference(agreement, theirs, peer)
                if difference is None and peer in joined:
                    difference = f"two processes were started with {option('process_id')} {peer}"
                if difference is None:
                    joined[peer] = connection
                else:
                    refused.append(connection)
        answer = _GO if difference is None else _DIFFER + difference
        for connection in [*joined.values(), *refused]:
            with connection:
                connection.sendall(f"{answer}\n".encode())
                connection.recv(1)  # The peer hangs up first, so its side holds TIME_WAIT.
    except OSError as error:
        raise UserInputError(
            f"could not start the multi-process runtime: port {port} ({error.strerror or error})"
        ) from None
    finally:
        for connection in [*joined.values(), *refused]:
            connection.close()
    if difference is not None:
        raise UserInputError(difference)


def _parse_hello(line: str):
    """``(process id, agreement)`` of a peer's hello line, or ``(None, None)``."""
    number, _, payload = line.strip().partition(" ")
    try:
        agreement = json.loads(payload)
    except json.JSONDecodeError:
        return None, None
    if not number.isdigit() or not isinstance(agreement, dict):
        return None, None
    return int(number), agreement


def _join_coordinator(host: str, port: int, process_id: int, timeout: int, agreement) -> None:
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

    hello = f"{process_id} {json.dumps(agreement, sort_keys=True, default=str)}\n"
    with connect() as connection:
        try:
            connection.settimeout(max(deadline - time.monotonic(), 1))
            connection.sendall(hello.encode())
            answer = connection.makefile("rb").readline().decode(errors="replace").strip()
        except OSError:
            answer = ""
    if answer.startswith(_DIFFER):
        raise UserInputError(answer.removeprefix(_DIFFER))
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
        detail = first_line(error) or type(error).__name__
        target = where.get("coordinator_address", "the cluster's coordinator")
        raise UserInputError(
            f"could not start the multi-process runtime with {target} within {timeout} s "
            f"({detail[:200]})"
        ) from None


def is_main_process() -> bool:
    return jax.process_index() == 0


def is_multi_process() -> bool:
    return jax.process_count() > 1


def main_process_word(word: str | None, told: str) -> str | None:
    """Whether process 0 said a word (``word`` not None there), told to every process: where
    it did, each process keeps its own word or, having none, gets ``told``; where it did not,
    None. A collective: every process calls it."""
    from jax.experimental import multihost_utils

    spoke = multihost_utils.broadcast_one_to_all(np.int32(word is not None))
    if not int(spoke):
        return None
    return told if word is None else word


def host_copy(tree):
    """numpy copies of a tree of (fully replicated) arrays, read from this process's own
    replica: no collective, so process 0 alone can write them."""

    def local(leaf):
        # ``device_get`` is an explicit copy, which an epoch's transfer guard allows.
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            return np.asarray(jax.device_get(leaf.addressable_data(0)))
        return np.asarray(jax.device_get(leaf))

    return jax.tree.map(local, tree)


def place_replicated(tree, sharding):
    """The same value on every device of ``sharding``'s mesh, across processes too (each
    process passes its own identical copy)."""
    if not is_multi_process():
        return jax.device_put(tree, sharding)
    return jax.tree.map(
        lambda leaf: jax.make_array_from_process_local_data(sharding, np.asarray(leaf)), tree
    )
