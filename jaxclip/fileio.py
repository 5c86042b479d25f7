"""Atomic writes (a temporary file, then a rename: nothing half-written) and JSON reads."""

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError

TORCH_SUFFIXES = (".pt", ".pth")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp", before_rename=None):
    """Yields a temporary path beside ``path``; renames it over ``path`` only on success.

    The rename is atomic on one filesystem, so readers see the old file or the new one, never
    a partial write. On error the temporary file is removed and ``path`` is untouched, and an
    OSError that names no file (a full disk, a file-size limit) is re-raised naming ``path``.
    ``suffix`` lets writers that pick a format by extension (OpenCV) see the real one;
    ``before_rename`` runs once the temporary file is complete (a test hook).
    """
    path = Path(path)
    if path.is_dir():
        raise UserInputError(f"{path}: is a directory; give a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp's 0600 would surprise readers.
        if before_rename:
            before_rename()
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(error, OSError) and (not error.filename or str(error.filename) == tmp):
            raise OSError(error.errno, error.strerror or str(error), str(path)) from None
        raise


STAGING_MARK = ".new-"  # A folder ``atomic_dir`` builds is ``.NAME.new-XXXXXX`` beside NAME.


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, replace: bool = False):
    """Yields a new hidden folder beside ``path`` to fill; on success it is renamed to
    ``path`` in one step, so readers see no folder (or the old one) or the whole new one,
    never a half-made one.

    ``path`` must be missing, unless ``replace``: then an existing folder is swapped out and
    removed once the new one is in place. A ``path`` that another process made meanwhile
    raises FileExistsError. On error the hidden folder goes, ``path`` is untouched, and an
    OSError naming the hidden folder is re-raised naming ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{path.name}{STAGING_MARK}", dir=path.parent))
    try:
        yield work
        os.chmod(work, 0o777 & ~current_umask())  # mkdtemp's 0700 would surprise readers.
        if replace and path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.rename(path, old / path.name)
            os.rename(work, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            _rename_new(work, path)
    except BaseException as error:
        shutil.rmtree(work, ignore_errors=True)
        if isinstance(error, OSError) and not isinstance(error, FileExistsError):
            # Name the caller's path, not the hidden folder it never made.
            where = str(error.filename or path).replace(str(work), str(path))
            raise OSError(error.errno, error.strerror or str(error), where) from None
        raise


def _rename_new(work: Path, path: Path) -> None:
    try:
        os.rename(work, path)
    except OSError:
        if path.exists():
            raise FileExistsError(
                errno.EEXIST, "made by another process meanwhile", str(path)
            ) from None
        raise


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_npz_atomic(path, arrays: dict[str, np.ndarray], before_rename=None) -> None:
    """An .npz (a zip of .npy members, as np.savez writes) under an atomic rename.

    Written member by member because np.savez cannot take an array named ``file``, and with
    allow_pickle=False so an object array can never be written either.
    """
    with (
        atomic_path(path, before_rename=before_rename) as tmp,
        zipfile.ZipFile(tmp, "w", allowZip64=True) as archive,
    ):
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)


def save_arrays(path, arrays: dict[str, np.ndarray]) -> None:
    """Writes arrays in the format the name asks for: a torch dict of tensors for ``.pt`` /
    ``.pth`` (what ``load_arrays`` reads back), an .npz otherwise."""
    if Path(path).suffix.lower() not in TORCH_SUFFIXES:
        save_npz_atomic(path, arrays)
        return
    import torch

    tensors = {}
    for name, array in arrays.items():
        if array.dtype.kind not in "fiub":
            raise UserInputError(
                f"{path}: {name} holds {array.dtype} values, which a torch file cannot hold; "
                "write an .npz instead"
            )
        tensors[name] = torch.from_numpy(np.ascontiguousarray(array))
    with atomic_path(path) as tmp:
        torch.save(tensors, tmp)


def file_digest(path, chunk_size: int = 1 << 22) -> str:
    """A file's BLAKE2b-128 content hash in hex, read in chunks (videos are gigabytes)."""
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_size):
            digest.update(chunk)
    return digest.hexdigest()


def torch_load_reason(error: Exception) -> str:
    """One plain line for why ``torch.load(weights_only=True)`` refused a file: torch's own
    message spans lines of advice (including how to run the pickle) and terminal escapes."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))
    unsafe = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if unsafe:
        return (
            f"it holds a pickled Python object ({unsafe.group(1)}), which is never run from a "
            "file; only tensors and plain containers are read"
        )
    if "Weights only load failed" in text or "WeightsUnpickler" in text:
        return "not a torch tensor file (its pickle is damaged or holds more than tensors)"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


def write_json_atomic(path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_text_atomic(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def open_error(path, error: OSError) -> UserInputError:
    """A read's OSError as the one line a user sees."""
    if isinstance(error, PermissionError):
        return UserInputError(f"{path}: permission denied")
    if isinstance(error, IsADirectoryError):
        return UserInputError(f"{path}: is a directory, expected a file")
    return UserInputError(f"{path}: cannot be read ({error.strerror or error})")


def read_json(path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserInputError(f"{path}: file not found") from None
    except PermissionError as error:
        raise open_error(path, error) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise UserInputError(f"{path}: not valid JSON ({error})") from None


def check_out_dir(path, advice: str = "", name: str = "", may_hold=None) -> Path:
    """``path`` as a folder a command may write into: missing or a directory. Anything else
    is the one refusal, ``NAME PATH: exists and is not a directory; ADVICE``. With
    ``may_hold`` (``folder -> bool``, e.g. ``nothing``), a folder that is not empty must pass
    it: ``NAME PATH: already exists and is not empty; ADVICE`` otherwise."""
    path = Path(path)
    named = f"{name} " if name else ""
    then = f"; {advice}" if advice else ""
    if path.exists() and not path.is_dir():
        raise UserInputError(f"{named}{path}: exists and is not a directory{then}")
    if may_hold and path.is_dir() and any(path.iterdir()) and not may_hold(path):
        raise UserInputError(f"{named}{path}: already exists and is not empty{then}")
    return path


def nothing(folder: Path) -> bool:
    """``check_out_dir``'s ``may_hold`` for a folder that must be missing or empty."""
    del folder
    return False


def first_difference(there, now, where: str = ""):
    """(the dotted key, its value there, its value now) where two JSON values first differ,
    in key order (lists by index, a missing key as None), or None when they are equal."""
    if isinstance(there, dict) and isinstance(now, dict):
        for key in sorted(there.keys() | now.keys()):
            found = first_difference(there.get(key), now.get(key), f"{where}.{key}".lstrip("."))
            if found:
                return found
        return None
    if isinstance(there, list) and isinstance(now, list):
        for index, (a, b) in enumerate(zip(there, now, strict=False)):
            found = first_difference(a, b, f"{where}[{index}]")
            if found:
                return found
        if len(there) != len(now):
            return f"{where} length", len(there), len(now)
        return None
    if there != now or type(there) is not type(now):
        return where, there, now
    return None
