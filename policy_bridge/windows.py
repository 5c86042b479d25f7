"""The paired 1-second windows of a video, in plain arithmetic (REFERENCE §1, Table 1).

A window starts every ``1 - overlap`` seconds (0.25 s at the default 75 % overlap), from the
skip (120 s: intros) to the last full second that has both audio and frames. Its audio is
16,000 samples; its video is 16 of the 32 ticks of the 32 fps timeline that it spans.
"""

import math

import numpy as np

# Frames a second of the timeline that windows are cut from (policy_bridge.media reads it).
TIMELINE_FPS = 32

WINDOW_SECONDS = 1.0
FRAMES_PER_WINDOW = 16
WINDOW_TICKS = int(WINDOW_SECONDS * TIMELINE_FPS)
FRAME_SAMPLINGS = ("linspace", "stride")


def frame_offsets(sampling: str) -> np.ndarray:
    """Ticks of a window's 16 frames, from its start.

    ``linspace``: ``round(linspace(0, 31, 16))`` = 0, 2, ..., 14, 17, ..., 31, evenly over the
    whole second; our best reading of the unreleased original, whose compiled traces point
    to linspace sampling. ``stride``: every second tick, 0, 2, ..., 30.
    """
    if sampling == "linspace":
        return np.round(np.linspace(0, WINDOW_TICKS - 1, FRAMES_PER_WINDOW)).astype(np.int64)
    if sampling == "stride":
        return np.arange(0, WINDOW_TICKS, WINDOW_TICKS // FRAMES_PER_WINDOW, dtype=np.int64)
    raise ValueError(f"unknown frame sampling {sampling!r}")


def window_starts(usable_seconds: float, skip_seconds: float, overlap: float) -> np.ndarray:
    """Start times (s) of every full window in [skip, usable]; empty when none fits."""
    hop = WINDOW_SECONDS * (1 - overlap)
    room = usable_seconds - skip_seconds - WINDOW_SECONDS
    if room < -1e-9:
        return np.zeros(0)
    count = math.floor(room / hop + 1e-9) + 1
    return skip_seconds + hop * np.arange(count)


def start_ticks(starts: np.ndarray) -> np.ndarray:
    """The timeline tick each window starts on."""
    return np.round(np.asarray(starts) * TIMELINE_FPS).astype(np.int64)


def window_ticks(starts: np.ndarray, sampling: str) -> np.ndarray:
    """(windows, 16) timeline ticks of every window's frames."""
    return start_ticks(starts)[:, None] + frame_offsets(sampling)[None, :]
