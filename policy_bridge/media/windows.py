"""The paired 1-second windows of a video, in plain arithmetic (REFERENCE §1, Table 1).

Windows start every ``1 - overlap`` seconds (0.25 s at the default 75 % overlap) on one grid,
``skip + k · hop`` seconds from the container's start (the skip, 120 s, passes over intros).
A window is kept when both streams have data over its whole second and no hole of either
stream overlaps it, so a stream that starts late or has a gap only removes windows; the
others keep their start times. A window's audio is 16,000 samples; its video is 16 of the 32
ticks of the 32 fps timeline that it spans.
"""

import math

import numpy as np

# Frames a second of the timeline that windows are cut from (policy_bridge.media.video reads it).
TIMELINE_FPS = 32

WINDOW_SECONDS = 1.0
FRAMES_PER_WINDOW = 16
WINDOW_TICKS = int(WINDOW_SECONDS * TIMELINE_FPS)
FRAME_SAMPLINGS = ("floor", "stride")
EDGE_EPSILON = 1e-9  # Seconds; a window that ends exactly where a stream ends still fits.


def frame_offsets(sampling: str) -> np.ndarray:
    """Ticks of a window's 16 frames, from its start.

    ``floor``: the authors' loader (``AVDataset.__getitem__`` and ``Dataloader.load_data`` in
    steve_multimodal's compiled files), ``np.linspace(start, end - 1, 16, dtype=int)``;
    ``dtype=int`` truncates, giving 0, 2, ..., 14, 16, 18, ..., 28, 31. ``stride``: every
    second tick, 0, 2, ..., 30.
    """
    if sampling == "floor":
        return np.linspace(0, WINDOW_TICKS - 1, FRAMES_PER_WINDOW, dtype=np.int64)
    if sampling == "stride":
        return np.arange(0, WINDOW_TICKS, WINDOW_TICKS // FRAMES_PER_WINDOW, dtype=np.int64)
    raise ValueError(f"unknown frame sampling {sampling!r}")


def window_starts(
    end_seconds: float, skip_seconds: float, overlap: float, begin_seconds: float = 0.0
) -> np.ndarray:
    """Start times (s) on the grid ``skip + k · hop`` of every full window inside
    [max(skip, begin), end]; empty when none fits."""
    hop = WINDOW_SECONDS * (1 - overlap)
    first = max(0, math.ceil((begin_seconds - skip_seconds) / hop - EDGE_EPSILON))
    room = end_seconds - skip_seconds - WINDOW_SECONDS
    if room < -EDGE_EPSILON:
        return np.zeros(0)
    last = math.floor(room / hop + EDGE_EPSILON)
    return skip_seconds + hop * np.arange(first, last + 1)


def paired_window_starts(spans, skip_seconds: float, overlap: float):
    """(kept starts, starts dropped for a hole) of the windows that every ``StreamSpan`` in
    ``spans`` covers; a window is dropped when a hole of any span overlaps its second."""
    begin = max(span.start_s for span in spans)
    end = min(span.end_s for span in spans)
    starts = window_starts(end, skip_seconds, overlap, begin)
    holes = [hole for span in spans for hole in span.holes]
    hit = np.zeros(starts.shape, bool)
    for hole_start, hole_end in holes:
        hit |= (starts < hole_end) & (starts + WINDOW_SECONDS > hole_start)
    return starts[~hit], starts[hit]


def start_ticks(starts: np.ndarray) -> np.ndarray:
    """The timeline tick each window starts on."""
    return np.round(np.asarray(starts) * TIMELINE_FPS).astype(np.int64)


def window_ticks(starts: np.ndarray, sampling: str) -> np.ndarray:
    """(windows, 16) timeline ticks of every window's frames."""
    return start_ticks(starts)[:, None] + frame_offsets(sampling)[None, :]


def needed_ticks(starts: np.ndarray, sampling: str) -> np.ndarray:
    """The sorted 32 fps ticks whose frames the windows at ``starts`` use."""
    return np.unique(window_ticks(starts, sampling))
