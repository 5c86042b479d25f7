"""Reading arrays safely: .npz (loaded or memory-mapped after a CRC check), torch tensor files
(``weights_only``, never a pickle), directories of .npy files, and rows read from a mapping."""

import mmap
import os
import struct
import zipfile
from pathlib import Path

import numpy as np

from jaxclip.data.row_shards import RowShards
from jaxclip.errors import UserInputError
from jaxclip.fileio import open_error, torch_load_reason

ZIP_MAGIC = b"PK\x03\x04"


NPY_MAGIC = b"\x93NUMPY"


PICKLE_MAGIC = b"\x80"  # Protocol 2 and later start with the PROTO opcode.


def _file_kind(path) -> str:
    try:
        with open(path, "rb") as handle:
            head = handle.read(8)
    except FileNotFoundError:
        raise UserInputError(f"{path}: file not found") from None
    except OSError as error:
        raise open_error(path, error) from None
    if head.startswith(ZIP_MAGIC):
        return "zip"
    if head.startswith(NPY_MAGIC):
        return "npy"
    if head.startswith(PICKLE_MAGIC):
        return "pickle"
    return "other"


def load_npz(path) -> dict[str, np.ndarray]:
    """Every array of an .npz, refusing pickled objects (allow_pickle=False)."""
    kind = _file_kind(path)
    if kind == "npy":
        raise UserInputError(
            f"{path}: a bare .npy array; expected an .npz archive with 'audio' and 'video' "
            "arrays (np.savez(path, audio=..., video=...))"
        )
    if kind == "pickle":
        raise UserInputError(f"{path}: holds pickled objects, which are refused; expected an .npz")
    if kind != "zip":
        raise UserInputError(f"{path}: not an .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {}
            for name in archive.files:
                # NpzFile hands back raw bytes for a member without the .npy header.
                value = archive[name]
                if f"{name}.npy" not in archive.zip.namelist() or not isinstance(value, np.ndarray):
                    raise UserInputError(f"{path}: member {name!r} is not an .npy array")
                arrays[name] = value
            return arrays
    except UserInputError:
        raise
    except ValueError as error:
        if "pickle" in str(error).lower():
            raise UserInputError(
                f"{path}: holds pickled objects or object arrays, which are refused"
            ) from None
        raise UserInputError(f"{path}: corrupt or truncated .npz ({error})") from None
    except PermissionError as error:
        raise open_error(path, error) from None
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as error:
        raise UserInputError(f"{path}: corrupt or truncated .npz ({error})") from None


def _tensor_to_array(torch, path, name: str, value) -> np.ndarray:
    """A dense CPU tensor as an array; bf16 and fp16 are widened to float32 (numpy has no
    bf16), sparse and meta tensors are refused."""
    if value.is_sparse or value.layout != torch.strided:
        raise UserInputError(f"{path}: entry {name!r} is a sparse tensor; save it dense")
    if value.is_meta:
        raise UserInputError(f"{path}: entry {name!r} is a meta tensor and holds no data")
    if value.dtype in (torch.bfloat16, torch.float16):
        value = value.to(torch.float32)
    try:
        return value.detach().cpu().numpy()
    except (TypeError, RuntimeError) as error:
        raise UserInputError(f"{path}: entry {name!r} cannot be read ({error})") from None


def load_torch_tensors(path) -> dict[str, np.ndarray]:
    """A torch file holding a dict of tensors, read with weights_only=True (no arbitrary pickle)."""
    import torch  # Imported lazily: torch costs seconds to import and most commands skip it.

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except PermissionError as error:
        raise open_error(path, error) from None
    except Exception as error:  # torch raises many types for corrupt or unsafe pickles.
        raise UserInputError(
            f"{path}: not a safe torch tensor file: {torch_load_reason(error)}"
        ) from None
    if not isinstance(obj, dict):
        raise UserInputError(f"{path}: expected a dict of tensors, found {type(obj).__name__}")
    arrays = {}
    for name, value in obj.items():
        if not isinstance(value, torch.Tensor):
            raise UserInputError(f"{path}: entry {name!r} is {type(value).__name__}, not a tensor")
        arrays[str(name)] = _tensor_to_array(torch, path, str(name), value)
    return arrays


def is_npy_dir(path) -> bool:
    return Path(path).is_dir() and (Path(path) / "audio.npy").is_file()


def load_npy_dir(path) -> dict[str, np.ndarray]:
    """``DIR/audio.npy``, ``DIR/video.npy`` (and any other ``DIR/*.npy``), memory-mapped:
    rows are read from disk when they are used, so a dataset larger than memory trains with
    ``--data-on host``. Pickled object arrays are refused."""
    arrays = {}
    for file in sorted(Path(path).glob("*.npy")):
        try:
            array = np.load(file, mmap_mode="r", allow_pickle=False)
        except ValueError as error:
            raise UserInputError(f"{file}: not a plain numeric .npy array ({error})") from None
        except OSError as error:
            raise open_error(file, error) from None
        arrays[file.stem] = array
    return arrays


def verify_npz(path) -> None:
    """Reads every byte of an .npz once against its zip CRC-32s: a mapped file is otherwise
    never checked, since its rows are read straight from the pages (cost: one sequential
    read of the file)."""
    kind = _file_kind(path)
    if kind != "zip":
        load_npz(path)  # Which names what the file is instead.
        return
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except PermissionError as error:
        raise open_error(path, error) from None
    except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError) as error:
        raise UserInputError(f"{path}: corrupt or truncated .npz ({error})") from None
    if bad is not None:
        raise UserInputError(f"{path}: member {bad!r} fails its CRC check (the file is corrupt)")


def memmap_npz(path) -> dict[str, np.ndarray]:
    """The arrays of an .npz, memory-mapped, after ``verify_npz``: np.savez stores its members
    uncompressed, each a plain .npy at a fixed offset of the zip. A compressed or unusual
    archive is read whole."""
    verify_npz(path)
    arrays = {}
    try:
        with zipfile.ZipFile(path) as archive, open(path, "rb") as raw:
            for info in archive.infolist():
                array = _memmap_member(path, raw, info)
                if array is None:
                    return load_npz(path)
                arrays[info.filename[: -len(".npy")]] = array
    except (OSError, zipfile.BadZipFile, ValueError):
        return load_npz(path)  # Which names the problem.
    return arrays


def _memmap_member(path, raw, info):
    if not info.filename.endswith(".npy") or info.compress_type != zipfile.ZIP_STORED:
        return None
    raw.seek(info.header_offset)
    local_header = raw.read(30)  # The zip's local file header: sizes of the name and extra.
    name_size, extra_size = struct.unpack("<HH", local_header[26:30])
    raw.seek(info.header_offset + 30 + name_size + extra_size)
    version = np.lib.format.read_magic(raw)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(raw)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(raw)
    else:
        return None
    if dtype.hasobject:
        raise UserInputError(f"{path}: holds pickled objects, which are refused")
    if not int(np.prod(shape)):
        return np.zeros(shape, dtype)
    order = "F" if fortran else "C"
    return np.memmap(path, dtype, "r", offset=raw.tell(), shape=shape, order=order)


def release_memmap(array) -> None:
    """Hands back the pages of a memory-mapped array that the process has read (they stay in
    the page cache): without this, every row ever read counts in the process's RSS."""
    if isinstance(array, RowShards):
        for part in array.parts:
            release_memmap(part)
        return
    mapping = getattr(array, "_mmap", None) if isinstance(array, np.memmap) else None
    if mapping is not None:
        mapping.madvise(mmap.MADV_DONTNEED)


def read_rows(array: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``array[rows]`` as float32; a memory-mapped array's rows are read from its file.

    Through the mapping, one row read at random maps far more than the row: the page cache
    holds a file in large folios (up to 2 MiB) and a fault maps the whole folio into the
    process, so random rows soon map most of the file (docs/internals.md). ``pread`` copies
    just the row's bytes and leaves the pages in the cache, out of RSS."""
    if isinstance(array, RowShards):
        return array.take(rows, read_rows).astype(np.float32, copy=False)
    source = _mapped_file_position(array)
    if source is None:
        return np.asarray(array[rows], np.float32)
    path, position = source
    out = np.empty((rows.size, *array.shape[1:]), array.dtype)
    row_bytes = out[0].nbytes if rows.size else 0
    view = memoryview(out.reshape(-1).view(np.uint8))
    descriptor = os.open(path, os.O_RDONLY)
    try:
        offsets = (position + rows.astype(np.int64) * array.strides[0]).tolist()
        for index, offset in enumerate(offsets):
            target = view[index * row_bytes : (index + 1) * row_bytes]
            if os.preadv(descriptor, [target], offset) != row_bytes:
                raise UserInputError(f"{path}: the file is shorter than its array (truncated?)")
    except OSError as error:
        raise open_error(Path(path), error) from None
    finally:
        os.close(descriptor)
    return out.astype(np.float32, copy=False)


def _mapped_file_position(array: np.ndarray):
    """``(file, offset of row 0)`` of a memory-mapped array whose rows are contiguous; None
    for anything else. The offset comes from the data pointer, so row slices work too."""
    mapping = getattr(array, "_mmap", None) if isinstance(array, np.memmap) else None
    row = array[0] if array.ndim >= 1 and array.shape[0] else None
    if mapping is None or array.filename is None or row is None or not row.flags.c_contiguous:
        return None
    mapped_from = array.offset - array.offset % mmap.ALLOCATIONGRANULARITY  # As numpy maps.
    base = np.frombuffer(mapping, np.uint8).ctypes.data
    return array.filename, mapped_from + (array.ctypes.data - base)
