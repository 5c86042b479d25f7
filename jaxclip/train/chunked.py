"""Evaluation-mode forward passes over whole datasets, in fixed-size chunks."""

import jax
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


def mean_over_batches(batch_fn, arrays: dict, batch_size: int):
    """Mean of ``batch_fn(batch, index)`` over consecutive batches, in order: of a scalar, or
    of each value of a dict of scalars.

    Every row counts: the trailing partial batch is a batch of its own, as the original's
    DataLoader (drop_last=False) makes it, and the mean is over batches, as its test loops
    average per-batch losses. It costs one more compile, for the partial batch's shape.
    """
    num_rows = next(iter(arrays.values())).shape[0]
    values = [
        jax.device_get(
            batch_fn(
                {key: value[start : start + batch_size] for key, value in arrays.items()},
                index,
            )
        )
        for index, start in enumerate(range(0, num_rows, batch_size))
    ]
    if isinstance(values[0], dict):
        return {key: float(np.mean([value[key] for value in values])) for key in values[0]}
    return float(np.mean(values))
