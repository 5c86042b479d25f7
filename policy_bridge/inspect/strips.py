"""The frames a dataset row was made from: a strip of a window's frames, read with the
builder's own decoder and clock (``timeline_frames`` on the 32 fps timeline, ticks from the
container's start, the build's frame sampling and resize), so a strip shows the moment the
row's video embedding saw; and, for a clip, all 16 of the window's frames from the same
decode and its second of audio cut from the build's 16 kHz track as the builder cuts it."""

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from policy_bridge.media.audio_io import decode_audio
from policy_bridge.media.timeline import MediaError
from policy_bridge.media.video import timeline_frames
from policy_bridge.media.windows import FRAMES_PER_WINDOW, WINDOW_SECONDS, window_ticks
from policy_bridge.models.fbank import SAMPLE_RATE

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


def clip_ticks(start_s: float, sampling: str) -> np.ndarray:
    """The ticks of a clip's frames: the window's 16, the frames its video embedding saw."""
    return window_ticks(np.array([start_s]), sampling)[0]


@dataclasses.dataclass(frozen=True)
class Strip:
    """A window's frames ((160, 256, 3) uint8 each) with their ticks, or why there are none;
    with clips asked for, all 16 of its frames (``clip_frames``, on ``clip_ticks``) and its
    second of 16 kHz mono audio (None where the video has no
    readable audio: ``audio_problem`` says why)."""

    ticks: np.ndarray
    frames: list[np.ndarray] | None
    problem: str | None = None
    clip_frames: list[np.ndarray] | None = None
    audio: np.ndarray | None = None
    audio_problem: str | None = None


def read_strips(
    windows: list[tuple[Path, float]],
    sampling: str,
    resize: str,
    count: int = STRIP_FRAMES,
    on_video: Callable[[], None] | None = None,
) -> list[Strip]:
    """The strip of every (video, start_s) in ``windows``, in order (``each_strip`` with the
    strips kept)."""
    strips: list[Strip | None] = [None] * len(windows)
    for number, strip in each_strip(windows, sampling, resize, count, on_video=on_video):
        strips[number] = strip
    return strips


def each_strip(
    windows: list[tuple[Path, float]],
    sampling: str,
    resize: str,
    count: int = STRIP_FRAMES,
    *,
    clips: bool = False,
    audio_stream: int = 0,
    on_video: Callable[[], None] | None = None,
) -> Iterator[tuple[int, Strip]]:
    """Yields (index in ``windows``, its Strip) for every (video, start_s), a video at a
    time, so only one video's frames are held at once. Each video is decoded once, for the
    ticks of all its windows (and with ``clips``, its audio once, on the container's clock
    as the build reads it); a video that is missing or cannot be decoded gives strips that
    say why, and the others are still read. ``on_video()`` is called as each video is done."""
    ticks = [strip_ticks(start, sampling, count) for _, start in windows]
    seconds = [clip_ticks(start, sampling) for _, start in windows] if clips else None
    by_video: dict[Path, list[int]] = {}
    for number, (path, _) in enumerate(windows):
        by_video.setdefault(Path(path), []).append(number)
    for path, numbers in by_video.items():
        # A clip's ticks are the window's 16, among which the strip's are.
        wanted = {int(t) for n in numbers for t in (seconds or ticks)[n]}
        frames, problem = _decode(path, sorted(wanted), resize)
        waveform, audio_problem = (None, None)
        if clips and not problem:
            waveform, audio_problem = _decode_audio(path, audio_stream)
        for n in numbers:
            if problem:
                yield n, Strip(ticks[n], None, problem)
                continue
            clip, audio = None, None
            if seconds is not None:
                clip = [frames[int(t)] for t in seconds[n]]
                audio = None if waveform is None else window_audio(waveform, windows[n][1])
            shown = [frames[int(t)] for t in ticks[n]]
            yield n, Strip(ticks[n], shown, None, clip, audio, audio_problem)
        if on_video:
            on_video()


def window_audio(waveform: np.ndarray, start_s: float) -> np.ndarray:
    """The window's second of a 16 kHz waveform that starts at the container's start, cut
    where the builder cuts it (silence past the stream's end)."""
    length = int(WINDOW_SECONDS * SAMPLE_RATE)
    offset = int(round(start_s * SAMPLE_RATE))
    part = waveform[offset : offset + length]
    return np.pad(part, (0, length - len(part))).astype(np.float32)


def _decode(path: Path, ticks: list[int], resize: str) -> tuple[dict, str | None]:
    if not path.is_file():
        return {}, f"{path} is no longer there"
    try:
        return dict(timeline_frames(path, ticks, resize=resize)), None
    except MediaError as error:
        return {}, f"{path}: {error}"


def _decode_audio(path: Path, stream: int) -> tuple[np.ndarray | None, str | None]:
    try:
        return decode_audio(path, stream).waveform, None
    except MediaError as error:
        return None, f"no audio: {error}"
