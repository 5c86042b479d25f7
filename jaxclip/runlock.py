"""One writer per run directory: an exclusive kernel lock on ``RUN/.lock``, held for the run.

``fcntl.flock`` locks belong to the open file, and the kernel drops them when the process dies,
however it dies. So a run killed with ``kill -9`` never blocks ``--resume``, while a second
live writer is refused. The lock file also holds the holder's pid, for the error message only.
"""

import contextlib
import fcntl
import os
from pathlib import Path

from jaxclip.errors import UserInputError

LOCK_FILE = ".lock"


class RunLock:
    """An acquired lock; ``release()`` (or process death) frees it."""

    def __init__(self, fd: int):
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # Closing the descriptor drops the flock.
            self._fd = None


def _holder(fd: int) -> str:
    with contextlib.suppress(OSError, ValueError):
        os.lseek(fd, 0, os.SEEK_SET)
        return str(int(os.read(fd, 32).decode().strip()))
    return "unknown"


def lock_run_dir(run_dir, shown_as=None, lock_file: str = LOCK_FILE, wait: bool = False) -> RunLock:
    """Takes the run's lock without waiting; a held lock is a one-line error naming its pid.
    ``lock_file``: another lock in the same directory, for writers of disjoint files.
    ``wait``: wait for a held lock instead, for a short step that writers take in turn."""
    fd = os.open(Path(run_dir) / lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise UserInputError(f"{shown_as or run_dir}: is in use by process {holder}") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return RunLock(fd)


def raise_if_locked(run_dir) -> None:
    """Refuses a directory another live process holds; creates no lock file where none is."""
    path = Path(run_dir) / LOCK_FILE
    if path.is_file():
        lock_run_dir(run_dir).release()


def is_unlocked(run_dir) -> bool:
    """True when no live process holds ``run_dir``'s lock (or it has none)."""
    try:
        raise_if_locked(run_dir)
    except UserInputError:
        return False
    return True
