"""One clock for a recording's streams: where each stream has data, and where it has holes.

Every time here is in seconds on the container's clock, counted from the container's start
(the earliest stream start, as ffmpeg reports it), so an audio stream that starts late, or
video that starts late, keeps its place against the other stream.
"""

import dataclasses

# A gap in a stream longer than this is a hole: the windows that overlap it are dropped.
# Shorter gaps are timestamp jitter (MKV stores milliseconds) or a codec's frame rounding.
HOLE_SECONDS = 0.020
# A gap between video frames up to this long is a held frame, as every player shows it: a
# screen recorder's variable frame rate leaves 8-100 ms between frames wherever the picture
# is still. A quarter of a window: a window never loses more than a quarter of its second to
# one held frame, and a gap longer than that is missing or frozen capture, a hole.
HELD_FRAME_SECONDS = 0.25


class MediaError(Exception):
    """A video that cannot be used, with the reason; the build lists it and goes on."""


@dataclasses.dataclass(frozen=True)
class StreamSpan:
    """Where one stream has data: [start_s, end_s) less its holes, each (from_s, to_s)."""

    start_s: float
    end_s: float
    holes: tuple[tuple[float, float], ...] = ()

    def record(self) -> dict:
        """The manifest's view: times rounded to the microsecond."""
        return {
            "start_s": round(self.start_s, 6),
            "end_s": round(self.end_s, 6),
            "holes": [[round(a, 6), round(b, 6)] for a, b in self.holes],
        }


def container_origin(container) -> float:
    """The container's start time in seconds (0 when the demuxer reports none)."""
    start = container.start_time  # In AV_TIME_BASE units (microseconds), or None.
    return 0.0 if start is None else start / 1_000_000


def video_holes(times, period: float, held_frame_seconds: float) -> tuple[tuple[float, float], ...]:
    """The holes of a video stream whose frames are shown at ``times`` (sorted seconds), with
    a median frame period ``period``: each gap longer than both a frame period (plus the
    jitter ``HOLE_SECONDS``) and ``held_frame_seconds``, from one period after the frame
    before it to the frame after it. Shorter gaps hold the frame before them."""
    limit = max(period + HOLE_SECONDS, held_frame_seconds)
    return tuple(
        (float(before + period), float(after))
        for before, after in zip(times[:-1], times[1:], strict=True)
        if after - before > limit
    )
