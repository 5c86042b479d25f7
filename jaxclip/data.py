"""Paired embedding datasets: loading, validation and fingerprints."""

import hashlib
import sys

import numpy as np

from jaxclip.errors import UserInputError
from jaxclip.fileio import load_arrays

AST_LOGITS_DIM = 527
MINECLIP_DIM = 512


def validate_pairs(
    arrays: dict[str, np.ndarray],
    source: str,
    *,
    audio_dim: int,
    video_dim: int = MINECLIP_DIM,
    drop_nonfinite: bool = False,
    audio_hint: str = "",
) -> dict[str, np.ndarray]:
    """Checks keys, dtypes, dimensions, row counts and finiteness; returns float32 arrays.

    Extra keys with the same number of rows (``task``, ``episode``) are carried along.
    Raises UserInputError with one line that names the file and the problem.
    """
    missing = [key for key in ("audio", "video") if key not in arrays]
    if missing:
        found = ", ".join(sorted(arrays)) or "nothing"
        raise UserInputError(f"{source}: missing key(s) {', '.join(missing)} (found: {found})")
    checked = {}
    for key, dim in (("audio", audio_dim), ("video", video_dim)):
        array = arrays[key]
        if not np.issubdtype(array.dtype, np.floating):
            # An int array is not an embedding (labels or indices saved under the wrong key);
            # casting it silently would train on nonsense.
            raise UserInputError(
                f"{source}: {key} has dtype {array.dtype}; embeddings must be floats (float32)"
            )
        if array.ndim != 2 or array.shape[1] != dim:
            hint = audio_hint if key == "audio" else ""
            raise UserInputError(
                f"{source}: {key} has shape {array.shape}, expected (N, {dim}){hint}"
            )
        checked[key] = array.astype(np.float32, copy=False)
    n = checked["audio"].shape[0]
    if checked["video"].shape[0] != n:
        raise UserInputError(
            f"{source}: audio has {n} rows but video has {checked['video'].shape[0]}"
        )
    for key, array in arrays.items():
        if key in checked:
            continue
        if array.ndim >= 1 and array.shape[0] == n:
            checked[key] = array
    finite = np.isfinite(checked["audio"]).all(axis=1) & np.isfinite(checked["video"]).all(axis=1)
    bad = int(n - finite.sum())
    if bad:
        if not drop_nonfinite:
            raise UserInputError(
                f"{source}: {bad} of {n} rows contain NaN or Inf; "
                "pass --drop-nonfinite to skip them"
            )
        print(f"warning: {source}: dropped {bad} of {n} rows with NaN or Inf", file=sys.stderr)
        checked = {key: array[finite] for key, array in checked.items()}
    if checked["audio"].shape[0] == 0:
        raise UserInputError(f"{source}: no rows left to use")
    return checked


def load_pairs(path, *, audio_dim: int, drop_nonfinite: bool = False, audio_hint: str = ""):
    """Loads and validates ``audio`` (N, audio_dim) / ``video`` (N, 512) pairs from a file."""
    return validate_pairs(
        load_arrays(path),
        str(path),
        audio_dim=audio_dim,
        drop_nonfinite=drop_nonfinite,
        audio_hint=audio_hint,
    )


def fingerprint(data: dict[str, np.ndarray]) -> str:
    """A content hash of the paired arrays, stored in checkpoints to catch a changed dataset."""
    digest = hashlib.blake2b(digest_size=16)
    for key in ("audio", "video"):
        array = np.ascontiguousarray(data[key], dtype=np.float32)
        digest.update(f"{key}{array.shape}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def require_min_rows(data: dict[str, np.ndarray], batch_size: int, source: str) -> None:
    n = data["audio"].shape[0]
    if n < batch_size:
        raise UserInputError(
            f"{source}: {n} samples is fewer than one batch of {batch_size}; "
            "lower --batch-size or add data"
        )
