"""Several arrays of the same row shape read as one, never concatenated: the shards of a
``build-dataset`` ``DS/``, each memory-mapped, for a dataset that streams from the host.

``RowShards`` answers what training asks of a column: its shape, dtype and size, slices of
consecutive rows (``jaxclip.data.pairs.row_blocks``) and gathers of rows in any order. Anything
else turns it into one in-memory array (``np.asarray``), as placing it on a device does.
"""

import numpy as np


class RowShards:
    def __init__(self, parts: list[np.ndarray]):
        self.parts = parts
        self.starts = np.cumsum([0, *(len(part) for part in parts)])
        first = parts[0]
        self.shape = (int(self.starts[-1]), *first.shape[1:])
        self.dtype, self.ndim = first.dtype, first.ndim
        self.nbytes = sum(int(part.nbytes) for part in parts)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None):
        whole = np.concatenate(self.parts)
        return whole if dtype is None else whole.astype(dtype)

    def astype(self, dtype, copy=True):
        if not copy and np.dtype(dtype) == self.dtype:
            return self
        return np.asarray(self).astype(dtype)

    def __getitem__(self, index):
        if isinstance(index, slice):
            start, stop, step = index.indices(len(self))
            if step == 1:
                return self.take(np.arange(start, stop))
            index = np.arange(start, stop, step)
        index = np.asarray(index)
        return self.take(np.flatnonzero(index) if index.dtype == bool else index)

    def take(self, rows, read=None) -> np.ndarray:
        """The rows ``rows`` (any order, repeats allowed); ``read(part, local_rows)`` reads a
        part's rows (default: indexing it)."""
        read = read or (lambda part, local: part[local])
        rows = np.asarray(rows, np.int64)
        rows = np.where(rows < 0, rows + len(self), rows)
        if rows.size and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"row index out of range for {len(self)} rows")
        which = np.searchsorted(self.starts, rows, side="right") - 1
        out = np.empty((rows.size, *self.shape[1:]), self.dtype)
        for part in np.unique(which):
            positions = np.flatnonzero(which == part)
            out[positions] = read(self.parts[part], rows[positions] - self.starts[part])
        return out
