"""What a goal asks for, in numbers: the dataset windows nearest to it by cosine, how its
cosines to every window spread, how the goals of different prompts resemble each other, and
a 2-D map of the windows. numpy only; the rows are read in chunks, so a DS/ of millions of
windows is never held as one matrix of cosines."""

import dataclasses
from collections.abc import Callable

import numpy as np

from policy_bridge.media.windows import WINDOW_SECONDS

HISTOGRAM_BINS = np.linspace(-1.0, 1.0, 401)  # Cosines fall in [-1, 1]; 0.005 a bin.
ROW_CHUNK = 65_536  # Rows whose cosines are in memory at once: 64k x M floats.
MAP_ROWS = 20_000  # At most this many rows fit the map's PCA and are drawn on it.


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length in float64; an all-zero row stays zero (cosine 0 to all)."""
    x = np.asarray(x, np.float64)
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(norms > 0, norms, 1.0)


@dataclasses.dataclass(frozen=True)
class Neighbours:
    """Each goal's ``k`` nearest rows, best first (a tie goes to the lower row), their
    cosines, and the counts of the goal's cosines to every row over ``HISTOGRAM_BINS``."""

    rows: np.ndarray  # (M, k) int64 row indices.
    cosines: np.ndarray  # (M, k) float64.
    histogram: np.ndarray  # (M, len(HISTOGRAM_BINS) - 1) int64.
    zero_rows: np.ndarray  # Indices of rows of length 0 (cosine 0 to every goal).


class NonFiniteRowError(ValueError):
    """A row holds NaN or Inf: no cosine to it means anything."""

    def __init__(self, row: int):
        super().__init__(f"row {row} holds NaN or Inf")
        self.row = row


def nearest_rows(
    goals: np.ndarray,
    rows,
    k: int,
    chunk: int = ROW_CHUNK,
    on_chunk: Callable[[int], None] | None = None,
) -> Neighbours:
    """Cosine top-k of every goal among ``rows`` (anything sliceable: an array, a memory map,
    ``RowShards``), read ``chunk`` rows at a time; ``on_chunk(n)`` is told each chunk's size."""
    goals = unit_rows(goals)
    total = len(rows)
    if not 1 <= k <= total:
        raise ValueError(f"k = {k} must be between 1 and the {total} rows")
    best_rows = np.zeros((len(goals), 0), np.int64)
    best_cosines = np.zeros((len(goals), 0))
    counts = np.zeros((len(goals), len(HISTOGRAM_BINS) - 1), np.int64)
    zero_rows = []
    for start in range(0, total, chunk):
        raw = np.asarray(rows[start : start + chunk], np.float64)
        finite = np.isfinite(raw).all(axis=1)
        if not finite.all():
            raise NonFiniteRowError(start + int(np.argmin(finite)))
        zero_rows.append(start + np.flatnonzero(~raw.any(axis=1)))
        block = unit_rows(raw)
        cosines = np.clip(goals @ block.T, -1.0, 1.0)
        for goal, values in enumerate(cosines):
            counts[goal] += np.histogram(values, HISTOGRAM_BINS)[0]
        indices = np.broadcast_to(np.arange(start, start + len(block)), cosines.shape)
        best_rows = np.concatenate([best_rows, indices], axis=1)
        best_cosines = np.concatenate([best_cosines, cosines], axis=1)
        # Highest cosine first, then the lower row: a stable order whatever the chunking.
        order = np.lexsort((best_rows, -best_cosines), axis=1)[:, :k]
        best_rows = np.take_along_axis(best_rows, order, axis=1)
        best_cosines = np.take_along_axis(best_cosines, order, axis=1)
        if on_chunk:
            on_chunk(len(block))
    return Neighbours(best_rows, best_cosines, counts, np.concatenate(zero_rows))


def goal_cosines(goals: np.ndarray) -> np.ndarray:
    """(M, M) cosines between the goals."""
    unit = unit_rows(goals)
    return np.clip(unit @ unit.T, -1.0, 1.0)


def distinct_moments(
    ranked: np.ndarray,
    episode: np.ndarray | None,
    start_s: np.ndarray | None,
    k: int,
    window_seconds: float = WINDOW_SECONDS,
) -> np.ndarray:
    """The first ``k`` of ``ranked`` (row indices, best first) that are distinct moments: a
    row whose window starts less than ``window_seconds`` from a kept row's of the same
    episode shows the same moment and is passed over (the kept one ranks higher). Rows
    that name no episode or start are each a moment of their own. Fewer than ``k`` come
    back when ``ranked`` runs out."""
    if episode is None or start_s is None:
        return np.asarray(ranked[:k], np.int64)
    kept: list[int] = []
    starts_by_episode: dict[int, list[float]] = {}
    for row in np.asarray(ranked).tolist():
        if len(kept) == k:
            break
        taken = starts_by_episode.setdefault(int(episode[row]), [])
        start = float(start_s[row])
        if any(abs(start - other) < window_seconds - 1e-9 for other in taken):
            continue
        taken.append(start)
        kept.append(row)
    return np.array(kept, np.int64)


@dataclasses.dataclass(frozen=True)
class RowMap:
    """A 2-D PCA of unit rows: ``mean`` and two ``axes`` fitted on (a sample of) the rows,
    the share of the variance each axis holds, and the sampled rows' places."""

    mean: np.ndarray
    axes: np.ndarray  # (2, D), unit, by decreasing variance.
    explained: np.ndarray  # (2,) shares of the rows' total variance.
    sample: np.ndarray  # Indices of the rows drawn.
    points: np.ndarray  # (len(sample), 2).

    def place(self, x: np.ndarray) -> np.ndarray:
        return (unit_rows(x) - self.mean) @ self.axes.T


def row_map(rows, max_rows: int = MAP_ROWS, seed: int = 0) -> RowMap:
    """The map of ``rows``, fitted on at most ``max_rows`` of them drawn without repeats
    (all of them when there are fewer), on unit rows: cosine is what the neighbours use."""
    total = len(rows)
    sample = np.arange(total)
    if total > max_rows:
        sample = np.sort(np.random.default_rng(seed).choice(total, max_rows, replace=False))
    unit = unit_rows(rows[sample] if total > max_rows else rows[:total])
    mean = unit.mean(axis=0)
    centred = unit - mean
    _, singular, vt = np.linalg.svd(centred, full_matrices=False)
    axes = np.zeros((2, unit.shape[1]))
    axes[: min(2, len(vt))] = vt[:2]
    # An axis's sign is arbitrary; fixing it keeps a map the same between runs and hosts.
    for axis in axes:
        if axis.any() and axis[np.argmax(np.abs(axis))] < 0:
            axis *= -1
    variance = singular**2
    explained = np.zeros(2)
    if variance.sum() > 0:
        explained[: min(2, len(variance))] = variance[:2] / variance.sum()
    return RowMap(mean, axes, explained, sample, centred @ axes.T)
