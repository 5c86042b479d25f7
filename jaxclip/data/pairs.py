"""Paired embedding datasets: loading, validation and fingerprints."""

import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np

from jaxclip.data.arrays import (
    is_npy_dir,
    load_npy_dir,
    load_npz,
    load_torch_tensors,
    release_memmap,
)
from jaxclip.errors import UserInputError, command, option
from jaxclip.fileio import TORCH_SUFFIXES

AST_LOGITS_DIM = 527
MINECLIP_DIM = 512


def validate_embeddings(
    arrays: dict[str, np.ndarray],
    source: str,
    dims: dict[str, int],
    *,
    drop_nonfinite: bool = False,
    hints: dict[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """Checks that each key of ``dims`` holds a float (N, dim) array, rows agree and are finite.

    Returns them as float32; extra keys with the same number of rows (``task``, ``episode``)
    are carried along. Raises UserInputError with one line naming the file and the problem.
    """
    hints = hints or {}
    missing = [key for key in dims if key not in arrays]
    if missing:
        found = ", ".join(sorted(arrays)) or "nothing"
        raise UserInputError(f"{source}: missing key(s) {', '.join(missing)} (found: {found})")
    checked = {}
    for key, dim in dims.items():
        array = arrays[key]
        if not np.issubdtype(array.dtype, np.floating):
            # An int array is not an embedding (labels or indices saved under the wrong key);
            # casting it silently would train on nonsense.
            raise UserInputError(
                f"{source}: {key} has dtype {array.dtype}; embeddings must be floats (float32)"
            )
        if array.ndim != 2 or array.shape[1] != dim:
            raise UserInputError(
                f"{source}: {key} has shape {array.shape}, expected (N, {dim}){hints.get(key, '')}"
            )
        checked[key] = array.astype(np.float32, copy=False)
    first, *others = dims
    n = checked[first].shape[0]
    for key in others:
        if checked[key].shape[0] != n:
            raise UserInputError(
                f"{source}: {first} has {n} rows but {key} has {checked[key].shape[0]}"
            )
    for key, array in arrays.items():
        if key not in checked and array.ndim >= 1 and array.shape[0] == n:
            checked[key] = array
    finite = np.ones(n, bool)
    for key in dims:
        # In blocks of rows, so a memory-mapped dataset is never read into memory whole.
        for start, block in row_blocks(checked[key]):
            finite[start : start + block.shape[0]] &= np.isfinite(block).all(axis=1)
    bad = int(n - finite.sum())
    if bad:
        if not drop_nonfinite:
            raise UserInputError(
                f"{source}: {bad} of {n} rows contain NaN or Inf; "
                f"pass {option('drop_nonfinite')} to skip them"
            )
        print(f"warning: {source}: dropped {bad} of {n} rows with NaN or Inf", file=sys.stderr)
        checked = {key: array[finite] for key, array in checked.items()}
    if checked[first].shape[0] == 0:
        raise UserInputError(f"{source}: no rows left to use")
    return checked


def validate_pairs(
    arrays: dict[str, np.ndarray],
    source: str,
    *,
    audio_dim: int,
    video_dim: int = MINECLIP_DIM,
    drop_nonfinite: bool = False,
    audio_hint: str = "",
) -> dict[str, np.ndarray]:
    """``audio`` (N, audio_dim) / ``video`` (N, 512) pairs; see ``validate_embeddings``."""
    return validate_embeddings(
        arrays,
        source,
        {"audio": audio_dim, "video": video_dim},
        drop_nonfinite=drop_nonfinite,
        hints={"audio": audio_hint},
    )


def load_pairs(
    path, *, audio_dim: int, drop_nonfinite: bool = False, audio_hint: str = "", mapped=False
):
    """Loads and validates ``audio`` (N, audio_dim) / ``video`` (N, 512) pairs from a file;
    ``mapped``: a ``DS/`` stays memory-mapped (``fileio.load_arrays``)."""
    return validate_pairs(
        load_arrays(path, mapped),
        str(path),
        audio_dim=audio_dim,
        drop_nonfinite=drop_nonfinite,
        audio_hint=audio_hint,
    )


def load_conditions(path, *, dim: int, drop_nonfinite: bool = False, hint: str = ""):
    """Loads ``audio`` (N, dim) alone: what a prior needs to predict goals (no video)."""
    return validate_embeddings(
        load_arrays(path),
        str(path),
        {"audio": dim},
        drop_nonfinite=drop_nonfinite,
        hints={"audio": hint},
    )


ROW_BLOCK_BYTES = 64 * 1024**2


def row_blocks(array: np.ndarray):
    """``(start, block)`` over consecutive blocks of rows of about 64 MiB; the pages of a
    memory-mapped array are handed back after each block."""
    row_bytes = max(int(np.prod(array.shape[1:])) * array.dtype.itemsize, 1)
    rows = max(ROW_BLOCK_BYTES // row_bytes, 1)
    for start in range(0, array.shape[0], rows):
        yield start, np.asarray(array[start : start + rows])
        release_memmap(array)


def column_mean(array: np.ndarray) -> np.ndarray:
    """The mean row, accumulated in float64 block by block (memory-mapped arrays too)."""
    total = np.zeros(array.shape[1:], np.float64)
    for _, block in row_blocks(array):
        total += np.sum(block, axis=0, dtype=np.float64)
    return total / array.shape[0]


def fingerprint(data: dict[str, np.ndarray]) -> str:
    """A content hash of the paired arrays, stored in checkpoints to catch a changed dataset.

    Hashed block by block: the digest is that of the whole float32 bytes in row order."""
    digest = hashlib.blake2b(digest_size=16)
    for key in ("audio", "video"):
        array = data[key]
        digest.update(f"{key}{array.shape}".encode())
        for _, block in row_blocks(array):
            digest.update(np.ascontiguousarray(block, dtype=np.float32).tobytes())
    return digest.hexdigest()


def unfinished_shards(folder: Path) -> str:
    """What is left of a split build in ``folder``, from its shard manifests' names and
    statuses ("shard 1 of 2: 3 videos pending; shard 2 of 3 not started"), or ""."""
    from jaxclip.data.dataset_dir import PENDING, SHARD_MANIFEST_GLOB

    left, seen, count = [], set(), 0
    for manifest in sorted(folder.glob(SHARD_MANIFEST_GLOB)):
        index, count = map(int, re.findall(r"\d+", manifest.name)[:2])
        seen.add(index)
        try:
            sources = json.loads(manifest.read_text()).get("sources", [])
        except (OSError, ValueError, AttributeError):
            continue  # A damaged manifest: the merge names it.
        pending = sum(isinstance(s, dict) and s.get("status") == PENDING for s in sources)
        if pending:
            left.append(f"shard {index} of {count}: {pending} videos pending")
    left += [f"shard {i} of {count} not started" for i in range(count) if i not in seen]
    return "; ".join(left)


def load_arrays(path, mapped: bool = False) -> dict[str, np.ndarray]:
    """Arrays from an .npz, a torch ``.pt``/``.pth`` dict of tensors, a built ``DS/``, or a
    directory of ``.npy`` files (memory-mapped). ``mapped``: a ``DS/``'s shards stay
    memory-mapped, not concatenated (``RowShards``), for a dataset streamed from the host."""
    from jaxclip.data.dataset_dir import SHARD_MANIFEST_GLOB, is_dataset_dir, load_dataset_dir

    path = Path(path)
    if is_dataset_dir(path):
        return load_dataset_dir(path, mapped)
    if is_npy_dir(path):
        return load_npy_dir(path)
    if path.is_dir() and any(path.glob(SHARD_MANIFEST_GLOB)):
        merge = f"{command('merge_dataset')} {path} {option('out')} {path}"
        unfinished = unfinished_shards(path)
        if unfinished:
            raise UserInputError(
                f"{path}: holds the shards of a split build that has not finished "
                f"({unfinished}); once every shard has finished, join them with {merge}"
            )
        raise UserInputError(
            f"{path}: holds the shards of a split build but no manifest.json; join them with "
            f"{merge}"
        )
    if path.is_dir():
        raise UserInputError(
            f"{path}: is a directory, expected an .npz or .pt file, a directory with "
            "audio.npy and video.npy, or a build-dataset DS/"
        )
    if not path.is_file():
        raise UserInputError(f"{path}: file not found")
    if path.suffix.lower() in TORCH_SUFFIXES:
        return load_torch_tensors(path)
    return load_npz(path)
