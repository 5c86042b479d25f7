"""The timeline's decisions as pure arithmetic, each against values worked out by hand: where
an audio frame goes (late starts, gaps, holes, overlaps, samples before the origin), the
timestamp jitter a frame may have, which packets show a frame, a video's span, the
container's start, and the window grid and its frames."""

import types
from fractions import Fraction

import numpy as np
import pytest

from policy_bridge.media.audio_io import Placement, jitter_tolerance, place_frame
from policy_bridge.media.timeline import HOLE_SECONDS, StreamSpan, container_origin
from policy_bridge.media.video import shown_frame_times, video_span
from policy_bridge.media.windows import (
    frame_offsets,
    needed_ticks,
    paired_window_starts,
    start_ticks,
    window_starts,
    window_ticks,
)

RATE = 44100
TOLERANCE = 46  # MKV's 1 ms at 44.1 kHz is 44.1 samples: 45, and one for the rounding.


def test_jitter_tolerance_is_one_tick_of_the_time_base_and_a_sample():
    assert jitter_tolerance(Fraction(1, 1000), RATE) == TOLERANCE
    assert jitter_tolerance(Fraction(1, 1000), 16000) == 17  # Exactly 16: 16 + 1.
    assert jitter_tolerance(Fraction(1, RATE), RATE) == 2  # A sample-exact clock (MP4).
    assert jitter_tolerance(None, RATE) == 1  # No time base: a sample.


@pytest.mark.parametrize(
    ("position", "stamp", "expected"),
    [
        (None, 0, Placement(0, 0)),  # The first frame at the origin.
        (None, 22050, Placement(0, 22050)),  # A stream that starts 0.5 s late: silence first.
        (None, -1024, Placement(1024, 0)),  # Samples before the origin (priming): cut.
        (1000, 1000, Placement(0, 0)),  # Continues exactly.
        (1000, 1000 + TOLERANCE, Placement(0, 0)),  # Within the jitter: continues.
        (1000, 1000 - TOLERANCE, Placement(0, 0)),
        (1000, 1000 + TOLERANCE + 1, Placement(0, TOLERANCE + 1)),  # A gap, too short a hole.
        (1000, 1000 - TOLERANCE - 1, Placement(TOLERANCE + 1, 0)),  # An overlap: cut its front.
        (1000, 1000 + 441, Placement(0, 441)),  # 10 ms: silence, no hole.
        (1000, 1000 + 1323, Placement(0, 1323, (1000, 2323))),  # 30 ms: a hole.
        (1000, 1000 + 4410, Placement(0, 4410, (1000, 5410))),  # 100 ms.
        (1000, 1000 - 1323, Placement(1323, 0)),  # 30 ms of overlap: the earlier stand.
    ],
)
def test_place_frame_by_hand(position, stamp, expected):
    assert place_frame(position, stamp, RATE, TOLERANCE) == expected


def test_a_gap_just_past_the_hole_limit_is_a_hole():
    limit = round(HOLE_SECONDS * RATE)  # 882 samples, 20 ms.
    assert place_frame(0, limit, RATE, TOLERANCE).hole is None  # Exactly 20 ms: no hole.
    assert place_frame(0, limit + 1, RATE, TOLERANCE).hole == (0, limit + 1)
    assert HOLE_SECONDS == 0.020


def packet(pts, size=100, discard=False):
    return types.SimpleNamespace(pts=pts, size=size, is_discard=discard)


def test_shown_frame_times_keep_timed_nonempty_kept_packets_once_each():
    packets = [
        packet(3000),
        packet(1000),
        packet(None),  # No timestamp.
        packet(2000, size=0),  # Empty (a flush packet).
        packet(0, discard=True),  # Cut by an edit list.
        packet(1000),  # The same frame twice.
        packet(4000),
    ]
    times = shown_frame_times(iter(packets), Fraction(1, 1000), 0.5)
    np.testing.assert_allclose(times, [0.5, 2.5, 3.5])
    assert shown_frame_times([], Fraction(1, 90000), 0.0).size == 0


def test_video_span_by_hand():
    span, period = video_span(np.array([1.0, 1.5, 2.0, 3.0]), held_frame_seconds=0.25)
    assert period == 0.5  # The median of 0.5, 0.5, 1.0.
    assert span == StreamSpan(1.0, 3.5, ((2.5, 3.0),))  # One period past the last frame.
    span, period = video_span(np.array([2.0]), held_frame_seconds=0.25)
    assert (span, period) == (StreamSpan(2.0, 2.0 + 1 / 32), 1 / 32)


def test_the_container_start_is_in_microseconds():
    assert container_origin(types.SimpleNamespace(start_time=10_500_000)) == 10.5
    assert container_origin(types.SimpleNamespace(start_time=None)) == 0.0
    assert container_origin(types.SimpleNamespace(start_time=0)) == 0.0


def test_window_grid_by_hand():
    # 4.5 s of both streams, skip 1: windows at 1.0, 1.25, ..., 3.5 (ends at 4.5 exactly).
    np.testing.assert_allclose(window_starts(4.5, 1.0, 0.75), 1.0 + 0.25 * np.arange(11))
    # A stream from 1.6 s: the grid stays on 1 + k/4; the first window is the first at or
    # after 1.6, 1.75; from exactly 1.75, the same.
    np.testing.assert_allclose(window_starts(4.0, 1.0, 0.75, 1.6)[:2], [1.75, 2.0])
    np.testing.assert_allclose(window_starts(4.0, 1.0, 0.75, 1.75)[:2], [1.75, 2.0])
    np.testing.assert_allclose(window_starts(4.0, 1.0, 0.75, 0.3)[:1], [1.0])  # The skip binds.
    # No overlap: a window a second.
    np.testing.assert_allclose(window_starts(4.0, 0.0, 0.0), [0.0, 1.0, 2.0, 3.0])
    assert window_starts(1.999, 1.0, 0.75).size == 0
    np.testing.assert_allclose(window_starts(2.0, 1.0, 0.75), [1.0])  # Exactly one second.


def test_paired_windows_take_the_later_start_the_earlier_end_and_drop_holes():
    audio = StreamSpan(0.0, 5.0, ((3.0, 3.05),))  # A 50 ms hole.
    video = StreamSpan(1.6, 4.5)  # Starts after the 1 s skip: it binds the first window.
    kept, dropped = paired_window_starts((audio, video), 1.0, 0.75)
    # Grid 1.75 .. 3.5 (ends by 4.5); windows over [3.0, 3.05): 2.25, 2.5, 2.75, 3.0.
    np.testing.assert_allclose(kept, [1.75, 2.0, 3.25, 3.5])
    np.testing.assert_allclose(dropped, [2.25, 2.5, 2.75, 3.0])
    # A window that ends exactly where a hole begins, or starts where it ends, keeps.
    kept, dropped = paired_window_starts((StreamSpan(0.0, 4.0, ((2.0, 2.5),)),), 0.0, 0.5)
    np.testing.assert_allclose(kept, [0.0, 0.5, 1.0, 2.5, 3.0])
    np.testing.assert_allclose(dropped, [1.5, 2.0])


def test_window_ticks_by_hand():
    assert frame_offsets("floor").tolist() == [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26,
                                               28, 31]  # fmt: skip
    assert frame_offsets("stride").tolist() == list(range(0, 32, 2))
    with pytest.raises(ValueError, match="unknown frame sampling"):
        frame_offsets("nearest")
    ticks = start_ticks(np.array([0.0, 0.25, 1.0, 120.75]))
    assert ticks.tolist() == [0, 8, 32, 3864] and ticks.dtype == np.int64  # Frame numbers.
    ticks = window_ticks(np.array([1.0]), "stride")
    assert ticks.tolist() == [[32 + 2 * k for k in range(16)]]
    # Two windows 0.25 s apart share their ticks: floor uses 0-28 even and 31, then 8-36
    # even and 39.
    needed = needed_ticks(np.array([0.0, 0.25]), "floor")
    assert needed.tolist() == sorted({*range(0, 29, 2), 31, *range(8, 37, 2), 39})


def test_a_span_is_recorded_to_the_microsecond():
    span = StreamSpan(1.23456789, 2.5000004, ((1.2500004, 1.7234567891),))
    assert span.record() == {"start_s": 1.234568, "end_s": 2.5, "holes": [[1.25, 1.723457]]}
    assert StreamSpan(0.0, 1.0).record() == {"start_s": 0.0, "end_s": 1.0, "holes": []}


def fake_frame(samples, time):
    layout = types.SimpleNamespace(name="mono", channels=[object()])
    sample_format = types.SimpleNamespace(name="flt", is_planar=False)
    return types.SimpleNamespace(
        to_ndarray=lambda: samples[None].astype(np.float32),
        layout=layout,
        format=sample_format,
        time=time,
    )


def test_a_stream_on_a_millisecond_clock_decodes_without_jitter_gaps():
    """16 kHz frames of 161 samples (10.0625 ms) stamped to the millisecond, as MKV stores
    them: each stamp is up to 0.5 ms (8 samples) off where the frame before ended. One tick
    of the time base (16 samples) and a sample absorb that: the samples run on unbroken."""
    from policy_bridge.media.audio_io import _decode_stream

    frames = [fake_frame(np.full(161, k + 1.0), round(k * 161 / 16000, 3)) for k in range(50)]
    container = types.SimpleNamespace(decode=lambda stream: iter(frames))
    stream = types.SimpleNamespace(
        codec_context=types.SimpleNamespace(sample_rate=16000),
        rate=16000,
        time_base=Fraction(1, 1000),
    )
    track = _decode_stream(container, stream, origin=0.0, max_seconds=None)
    np.testing.assert_array_equal(track.waveform, np.repeat(np.arange(1.0, 51.0), 161))
    assert track.span == StreamSpan(0.0, 50 * 161 / 16000)
