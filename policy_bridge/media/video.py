"""Video frames on the container's clock, sampled on a 32 fps timeline.

PyAV demuxes and decodes: each frame keeps its presentation time (pts × time_base), so
variable frame rates and streams that start late keep their place. Tick g of the timeline
(g/32 s after the container's start) takes the latest frame shown at or before it, converted
to RGB and resized to 160x256 (HxW) with ``cv2.INTER_LINEAR`` (STEVE-1's and MineCLIP's
resize) or ``cv2.INTER_AREA``.
"""

import contextlib
import dataclasses
from collections.abc import Iterable, Iterator

import numpy as np

from policy_bridge.media.timeline import (
    HELD_FRAME_SECONDS,
    MediaError,
    StreamSpan,
    container_origin,
    video_holes,
)
from policy_bridge.media.windows import TIMELINE_FPS

FRAME_HEIGHT, FRAME_WIDTH = 160, 256  # MineCLIP's input (and STEVE-1's observations).
TICK_EPSILON = 1e-6  # Seconds; a frame stamped exactly on a tick belongs to it.
RESIZES = ("linear", "area")


@dataclasses.dataclass(frozen=True)
class VideoTrack:
    """A video stream's frame times (seconds from ``origin_s``) and what it shows."""

    origin_s: float
    frame_times: np.ndarray
    span: StreamSpan  # Seconds from origin_s.
    frame_rate: float  # The stream's average frame rate (its timestamps' median if unknown).
    width: int
    height: int
    # Degrees counterclockwise that the stream's display matrix asks a player to turn the
    # picture. The frames are used as stored, unrotated (see ``probe_video``).
    rotation: int = 0

    def record(self) -> dict:
        return {
            **self.span.record(),
            "frames": int(self.frame_times.size),
            "fps": round(self.frame_rate, 3),
            "width": self.width,
            "height": self.height,
            "rotation": self.rotation,
        }


def _open_video(path):
    import av

    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError, ValueError) as error:
        raise MediaError(f"unreadable or corrupt video ({error})") from None
    if not container.streams.video:
        container.close()
        raise MediaError("no video stream")
    return container


def probe_video(path, held_frame_seconds: float = HELD_FRAME_SECONDS) -> VideoTrack:
    """The first video stream's frame times from its packets, its span, its holes (gaps
    longer than a frame period and ``held_frame_seconds``: missing frames, a frozen capture;
    shorter gaps hold their frame) and its display rotation, from its first frame.

    A rotated video's frames are used as stored, not turned as a player turns them: gameplay
    is captured from a landscape screen, so a rotation flag on a recording is a phone's or a
    tool's, and turning it would squeeze a portrait picture into MineCLIP's landscape 160x256.
    The rotation is recorded, and the build warns."""
    import av

    container = _open_video(path)
    try:
        stream = container.streams.video[0]
        origin = container_origin(container)
        times = shown_frame_times(container.demux(stream), stream.time_base, origin)
        width, height = stream.codec_context.width, stream.codec_context.height
        nominal_rate = stream.average_rate
    except av.FFmpegError as error:
        raise MediaError(f"unreadable or corrupt video ({error})") from None
    finally:
        container.close()
    if not times.size:
        raise MediaError("no decodable video frames")
    span, period = video_span(times, held_frame_seconds)
    rate = float(nominal_rate) if nominal_rate else 1 / period
    return VideoTrack(origin, times, span, rate, width, height, display_rotation(path))


def shown_frame_times(packets, time_base, origin_s: float) -> np.ndarray:
    """Sorted seconds from ``origin_s`` of the frames that ``packets`` show, each once.
    Packets without a time, empty ones and those flagged discard (cut by an edit list, as
    ffmpeg cuts them) show no frame."""
    stamps = [p.pts for p in packets if p.pts is not None and p.size and not p.is_discard]
    return np.unique(np.asarray(stamps, np.int64)) * float(time_base) - origin_s


def video_span(times: np.ndarray, held_frame_seconds: float) -> tuple[StreamSpan, float]:
    """(the span, the median frame period) of frames shown at ``times``: from the first frame
    to one period past the last, less its holes. A lone frame lasts one timeline tick."""
    period = float(np.median(np.diff(times))) if times.size > 1 else 1 / TIMELINE_FPS
    holes = video_holes(times, period, held_frame_seconds)
    return StreamSpan(float(times[0]), float(times[-1] + period), holes), period


def display_rotation(path) -> int:
    """The first decodable frame's display-matrix rotation, whole degrees in [0, 360); 0
    without one. A file whose frames do not decode says so where they are read."""
    import av

    with contextlib.suppress(av.FFmpegError, MediaError), _open_video(path) as container:
        for frame in container.decode(container.streams.video[0]):
            return round(frame.rotation) % 360
    return 0


def resize_frame(rgb: np.ndarray, resize: str = "linear") -> np.ndarray:
    """(H, W, 3) uint8 -> (160, 256, 3) uint8 with OpenCV's bilinear or area filter."""
    import cv2

    flags = {"linear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA}
    if resize not in flags:
        raise ValueError(f"unknown resize {resize!r}")
    return cv2.resize(rgb, (FRAME_WIDTH, FRAME_HEIGHT), interpolation=flags[resize])


def timeline_frames(
    path, ticks: Iterable[int], *, origin_s: float | None = None, resize: str = "linear"
) -> Iterator[tuple[int, np.ndarray]]:
    """Yields (tick, (160, 256, 3) uint8 RGB) for the sorted 32 fps ``ticks``, decoding the
    video once; tick g is ``origin_s + g/32`` s (default: the container's start) and gets the
    latest frame shown at or before it (the first frame serves ticks before it)."""
    import av

    container = _open_video(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        origin = container_origin(container) if origin_s is None else origin_s
        frames = (f for f in container.decode(stream) if f.time is not None)

        def read():
            frame = next(frames, None)
            return None if frame is None else (float(frame.time) - origin, frame)

        current = read()
        if current is None:
            raise MediaError("no decodable video frames")
        upcoming, resized = read(), None
        for tick in ticks:
            moment = tick / TIMELINE_FPS + TICK_EPSILON
            while upcoming is not None and upcoming[0] <= moment:
                current, upcoming, resized = upcoming, read(), None
            if resized is None:  # Ticks sharing a source frame share its conversion.
                resized = resize_frame(current[1].to_ndarray(format="rgb24"), resize)
            yield tick, resized
    except av.FFmpegError as error:
        raise MediaError(f"unreadable or corrupt video ({error})") from None
    finally:
        container.close()
