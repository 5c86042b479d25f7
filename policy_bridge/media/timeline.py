"""One clock for a recording's streams: where each stream has data, and where it has holes.

Every time here is in seconds on the container's clock, counted from the container's start
(the earliest stream start, as ffmpeg reports it), so an audio stream that starts late, or
video that starts late, keeps its place against the other stream.
"""

import dataclasses

# A gap in a stream longer than this is a hole: the windows that overlap it are dropped.
# Shorter gaps are timestamp jitter (MKV stores milliseconds) or a codec's frame rounding.
HOLE_SECONDS = 0.020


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
