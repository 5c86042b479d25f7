"""Decoding gameplay videos: the audio track at 16 kHz mono, and frames on a 32 fps timeline.

* Audio: PyAV decodes the container's first audio stream and its resampler (ffmpeg's own
  swresample) downmixes to mono float32 at 16 kHz, as the original's
  ``ffmpeg -acodec pcm_s16le -ar 16000`` did. Samples are placed from the stream's start;
  an encoder's priming samples (AAC: 1024 at the source rate, ~23 ms) are not trimmed.
* Frames: OpenCV's ``VideoCapture`` decodes, each frame carrying its own timestamp. Tick g of
  the 32 fps timeline (time g/32 s) takes the latest source frame at or before it, converted
  BGR -> RGB and resized to 160x256 (HxW) with ``cv2.INTER_LINEAR``.
"""

import math
from collections.abc import Iterable, Iterator

import numpy as np

from policy_bridge.fbank import SAMPLE_RATE
from policy_bridge.mineclip_model import FRAME_HEIGHT, FRAME_WIDTH
from policy_bridge.windows import TIMELINE_FPS

TICK_EPSILON = 1e-6  # Seconds; a frame stamped exactly on a tick belongs to it.


class MediaError(Exception):
    """A video that cannot be used, with the reason; the build lists it and goes on."""


def read_audio_16k_mono(path) -> np.ndarray:
    """(samples,) float32: the first audio stream, mono, 16 kHz."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise MediaError("no audio stream")
            stream = container.streams.audio[0]
            resampler = av.AudioResampler(format="flt", layout="mono", rate=SAMPLE_RATE)
            chunks = []
            for frame in container.decode(stream):
                chunks.extend(out.to_ndarray().reshape(-1) for out in resampler.resample(frame))
            chunks.extend(out.to_ndarray().reshape(-1) for out in resampler.resample(None))
    except MediaError:
        raise
    except (av.FFmpegError, OSError, ValueError) as error:
        raise MediaError(f"unreadable or corrupt audio ({error})") from None
    if not chunks:
        raise MediaError("the audio stream holds no samples")
    waveform = np.concatenate(chunks).astype(np.float32, copy=False)
    if not np.isfinite(waveform).all():
        raise MediaError("the audio holds NaN or Inf samples")
    return waveform


def video_frame_times(path) -> tuple[float, int]:
    """(duration in seconds covered by frames, frame count), from a full decode pass's
    timestamps: the last frame's time plus one source frame period."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise MediaError("unreadable or corrupt video (OpenCV cannot open it)")
    try:
        fps = capture.get(cv2.CAP_PROP_FPS) or TIMELINE_FPS
        count, last = 0, None
        while capture.grab():
            last = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000
            count += 1
    finally:
        capture.release()
    if count == 0:
        raise MediaError("no decodable video frames")
    return last + 1 / fps, count


def timeline_frames(path, ticks: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
    """Yields (tick, (160, 256, 3) uint8 RGB) for the sorted 32 fps ``ticks``, decoding the
    video once; each tick gets the latest source frame stamped at or before g/32 s."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise MediaError("unreadable or corrupt video (OpenCV cannot open it)")

    def read():
        ok, frame = capture.read()
        return (capture.get(cv2.CAP_PROP_POS_MSEC) / 1000, frame) if ok else None

    try:
        current, upcoming = read(), None
        if current is None:
            raise MediaError("no decodable video frames")
        upcoming, resized = read(), None  # The first frame also serves ticks before it.
        for tick in ticks:
            moment = tick / TIMELINE_FPS + TICK_EPSILON
            while upcoming is not None and upcoming[0] <= moment:
                current, upcoming, resized = upcoming, read(), None
            if resized is None:  # Ticks sharing a source frame share its resize.
                rgb = cv2.cvtColor(current[1], cv2.COLOR_BGR2RGB)
                resized = cv2.resize(
                    rgb, (FRAME_WIDTH, FRAME_HEIGHT), interpolation=cv2.INTER_LINEAR
                )
            yield tick, resized
    finally:
        capture.release()


def seconds_to_ticks(seconds: float) -> int:
    return math.floor(seconds * TIMELINE_FPS + TICK_EPSILON)
