"""Atomic writes and safe reads: nothing half-written, never a pickle."""

import contextlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError

TORCH_SUFFIXES = (".pt", ".pth")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yields a temporary path beside ``path``; renames it over ``path`` only on success.

    The rename is atomic on one filesystem, so readers see the old file or the new one, never
    a partial write. On error the temporary file is removed and ``path`` is untouched.
    ``suffix`` lets writers that pick a format by extension (OpenCV) see the real one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_current_umask())  # mkstemp's 0600 would surprise readers.
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_npz_atomic(path, arrays: dict[str, np.ndarray]) -> None:
    """An .npz (a zip of .npy members, as np.savez writes) under an atomic rename.

    Written member by member because np.savez cannot take an array named ``file``, and with
    allow_pickle=False so an object array can never be written either.
    """
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", allowZip64=True) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)


def write_json_atomic(path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_text_atomic(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def read_json(path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserInputError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise UserInputError(f"{path}: not valid JSON ({error})") from None


def load_npz(path) -> dict[str, np.ndarray]:
    """Every array of an .npz, refusing pickled objects (allow_pickle=False)."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise UserInputError(f"{path}: a bare .npy array, expected an .npz archive")
            return {name: archive[name] for name in archive.files}
    except UserInputError:
        raise
    except ValueError as error:
        if "pickle" in str(error).lower():
            raise UserInputError(
                f"{path}: holds pickled objects or object arrays, which are refused"
            ) from None
        raise UserInputError(f"{path}: corrupt or truncated .npz ({error})") from None
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as error:
        raise UserInputError(f"{path}: corrupt or truncated .npz ({error})") from None


def load_torch_tensors(path) -> dict[str, np.ndarray]:
    """A torch file holding a dict of tensors, read with weights_only=True (no arbitrary pickle)."""
    import torch  # Imported lazily: torch costs seconds to import and most commands skip it.

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for corrupt or unsafe pickles.
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise UserInputError(
            f"{path}: not a safe torch tensor file (loaded with weights_only=True): {reason}"
        ) from None
    if not isinstance(obj, dict):
        raise UserInputError(f"{path}: expected a dict of tensors, found {type(obj).__name__}")
    arrays = {}
    for name, value in obj.items():
        if not isinstance(value, torch.Tensor):
            raise UserInputError(f"{path}: entry {name!r} is {type(value).__name__}, not a tensor")
        arrays[str(name)] = value.detach().cpu().numpy()
    return arrays


def load_arrays(path) -> dict[str, np.ndarray]:
    """Arrays from an .npz or a torch ``.pt``/``.pth`` dict of tensors."""
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"{path}: file not found")
    if path.suffix.lower() in TORCH_SUFFIXES:
        return load_torch_tensors(path)
    return load_npz(path)
