"""Evaluation-mode forward passes over whole datasets, in fixed-size chunks."""

import numpy as np


def apply_in_chunks(jitted_fn, *arrays: np.ndarray, chunk_size: int = 4096) -> np.ndarray:
    """``jitted_fn(*chunks) -> (chunk, ...)`` over row chunks, concatenated on the host.

    The last chunk is zero-padded to ``chunk_size`` so ``jitted_fn`` compiles once; padded rows
    are cut off. Fine for row-independent functions, such as eval-mode BatchNorm nets.
    """
    num_rows = arrays[0].shape[0]
    chunk_size = min(chunk_size, num_rows)
    outputs = []
    for start in range(0, num_rows, chunk_size):
        chunks = [array[start : start + chunk_size] for array in arrays]
        valid = chunks[0].shape[0]
        if valid < chunk_size:
            chunks = [
                np.pad(chunk, [(0, chunk_size - valid)] + [(0, 0)] * (chunk.ndim - 1))
                for chunk in chunks
            ]
        outputs.append(np.asarray(jitted_fn(*chunks))[:valid])
    return np.concatenate(outputs, axis=0)


def mean_over_batches(batch_fn, arrays: dict, batch_size: int) -> float:
    """Mean of ``batch_fn(batch) -> scalar`` over consecutive full batches, in order.

    The original's test loops average per-batch losses; with fewer rows than one batch, the
    whole set is one batch. A trailing partial batch is skipped, as in training.
    """
    num_rows = next(iter(arrays.values())).shape[0]
    batch_size = min(batch_size, num_rows)
    values = [
        float(batch_fn({key: value[start : start + batch_size] for key, value in arrays.items()}))
        for start in range(0, num_rows - batch_size + 1, batch_size)
    ]
    return float(np.mean(values))
