"""The frames a dataset row was made from: a strip of a window's frames, read with the
builder's own decoder and clock (``timeline_frames`` on the 32 fps timeline, ticks from the
container's start, the build's frame sampling and resize), so a strip shows the moment the
row's video embedding saw."""

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from policy_bridge.media.timeline import MediaError
from policy_bridge.media.video import timeline_frames
from policy_bridge.media.windows import FRAMES_PER_WINDOW, window_ticks

STRIP_FRAMES = 4  # Of a window's 16: its first, its last and two evenly between.


def strip_offsets(count: int = STRIP_FRAMES) -> np.ndarray:
    """Which of a window's 16 frames a strip of ``count`` shows: evenly spread, first and
    last included (one frame: the first)."""
    if not 1 <= count <= FRAMES_PER_WINDOW:
        raise ValueError(f"a strip shows 1 to {FRAMES_PER_WINDOW} frames, not {count}")
    return np.round(np.linspace(0, FRAMES_PER_WINDOW - 1, count)).astype(np.int64)


def strip_ticks(start_s: float, sampling: str, count: int = STRIP_FRAMES) -> np.ndarray:
    """The 32 fps ticks of the strip of the window starting at ``start_s``."""
    return window_ticks(np.array([start_s]), sampling)[0][strip_offsets(count)]


@dataclasses.dataclass(frozen=True)
class Strip:
    """A window's frames ((160, 256, 3) uint8 each) with their ticks, or why there are none."""

    ticks: np.ndarray
    frames: list[np.ndarray] | None
    problem: str | None = None


def read_strips(
    windows: list[tuple[Path, float]],
    sampling: str,
    resize: str,
    count: int = STRIP_FRAMES,
    on_video: Callable[[], None] | None = None,
) -> list[Strip]:
    """The strip of every (video, start_s) in ``windows``, in order. Each video is decoded
    once, for the ticks of all its windows; a video that is missing or cannot be decoded
    gives strips that say why, and the others are still read. ``on_video()`` is called as
    each video is done."""
    ticks = [strip_ticks(start, sampling, count) for _, start in windows]
    by_video: dict[Path, list[int]] = {}
    for number, (path, _) in enumerate(windows):
        by_video.setdefault(Path(path), []).append(number)
    strips: list[Strip | None] = [None] * len(windows)
    for path, numbers in by_video.items():
        wanted = sorted({int(t) for n in numbers for t in ticks[n]})
        frames, problem = _decode(path, wanted, resize)
        for n in numbers:
            shown = None if problem else [frames[int(t)] for t in ticks[n]]
            strips[n] = Strip(ticks[n], shown, problem)
        if on_video:
            on_video()
    return strips


def _decode(path: Path, ticks: list[int], resize: str) -> tuple[dict, str | None]:
    if not path.is_file():
        return {}, f"{path} is no longer there"
    try:
        return dict(timeline_frames(path, ticks, resize=resize)), None
    except MediaError as error:
        return {}, f"{path}: {error}"
