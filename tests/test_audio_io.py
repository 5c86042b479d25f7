"""Audio streams placed on the container's clock, from small audio-only files written here
packet by packet, so that every expected sample count is worked out by hand from how the
file was written: where each packet starts, what it holds, which were left out.

The files are PCM in MKV (millisecond timestamps) or WAV, 10 ms packets unless a test says.
"""

import fractions

import numpy as np
import pytest

from policy_bridge.media.audio_io import (
    NonFiniteAudioError,
    _stream_seconds,
    decode_audio,
)
from policy_bridge.media.timeline import MediaError

RATE = 16000
PACKET = 160  # 10 ms at 16 kHz.


def ramp(samples: int, offset: int = 0) -> np.ndarray:
    """A signal whose every sample says where it was written: (offset + i) mod 1000 steps of
    1/1024, exact in 16-bit PCM."""
    return (((offset + np.arange(samples)) % 1000) - 500) / 1024


def write_streams(path, streams, video=False):
    """An MKV of ``streams``: each a list of (first sample, samples) packets at ``rate``
    (dict keys ``rate`` and ``packets``); with ``video``, a 1 s video stream too."""
    import av

    with av.open(str(path), "w") as container:
        if video:
            picture = container.add_stream("mpeg4", rate=10)
            picture.width, picture.height, picture.pix_fmt = 32, 32, "yuv420p"
        outs = [
            (container.add_stream("pcm_s16le", rate=s["rate"], layout="mono"), s) for s in streams
        ]
        if video:
            for _ in range(10):
                image = av.VideoFrame.from_ndarray(np.zeros((32, 32, 3), np.uint8), "rgb24")
                for packet in picture.encode(image):
                    container.mux(packet)
            for packet in picture.encode():
                container.mux(packet)
        for out, stream in outs:
            for first, samples in stream["packets"]:
                pcm = np.round(np.asarray(samples)[None] * 32768).astype(np.int16)
                frame = av.AudioFrame.from_ndarray(pcm, format="s16", layout="mono")
                frame.sample_rate, frame.pts = stream["rate"], first
                frame.time_base = fractions.Fraction(1, stream["rate"])
                for packet in out.encode(frame):
                    container.mux(packet)
            for packet in out.encode():
                container.mux(packet)
    return path


def packets(start: int, end: int, size: int = PACKET, leave_out=()):
    """(first sample, ramp) packets covering [start, end), without those starting in any
    [from, to) of ``leave_out``."""
    return [
        (first, ramp(min(size, end - first), first))
        for first in range(start, end, size)
        if not any(a <= first < b for a, b in leave_out)
    ]


def stream(start, end, rate=RATE, **options):
    return {"rate": rate, "packets": packets(start, end, **options)}


def test_a_late_stream_is_silence_from_the_container_start(tmp_path):
    """Stream 0 from 0 s, stream 1 from 0.5 s: the container starts at 0, so stream 1 has
    8,000 samples of silence before its own, which sit where they were written."""
    path = write_streams(tmp_path / "two.mkv", [stream(0, 3 * RATE), stream(8000, 3 * RATE)])
    late = decode_audio(path, 1)
    assert late.origin_s == 0.0
    assert (late.span.start_s, late.span.end_s, late.span.holes) == (0.5, 3.0, ())
    assert late.waveform.shape == (3 * RATE,)
    np.testing.assert_array_equal(late.waveform[:8000], 0.0)
    np.testing.assert_array_equal(late.waveform[8000:], ramp(2 * RATE + 8000, 8000)[:40000])
    assert late.record() == {
        "start_s": 0.5,
        "end_s": 3.0,
        "holes": [],
        "layout": "mono",
        "channels": 1,
        "sample_rate": RATE,
    }
    own = decode_audio(path, 1, from_container_start=False)  # A prompt: from its own start.
    assert own.origin_s == 0.5 and own.span.start_s == 0.0 and own.span.end_s == 2.5
    np.testing.assert_array_equal(own.waveform, ramp(40000, 8000))


def test_a_gap_longer_than_20_ms_is_a_hole_and_any_gap_is_silence(tmp_path):
    gaps = [(32000, 32480), (40000, 40320)]  # 30 ms from 2.0 s; exactly 20 ms from 2.5 s.
    path = write_streams(tmp_path / "gaps.mkv", [stream(0, 3 * RATE, leave_out=gaps)])
    track = decode_audio(path)
    assert track.span.holes == ((2.0, 2.03),)  # 20 ms is not past the limit: no hole.
    expected = ramp(3 * RATE)
    for a, b in gaps:
        expected[a:b] = 0.0
    np.testing.assert_array_equal(track.waveform, expected)


def test_an_earlier_packet_keeps_the_samples_already_placed(tmp_path):
    """The packet at 1.5 s is stamped 30 ms early, over the tail of the one before: the
    samples placed first stand, its overlap is cut, and nothing moves after it."""
    at, early = 24000, 480
    written = stream(0, 3 * RATE)
    written["packets"] = [p for p in written["packets"] if p[0] not in (at - PACKET, at)]
    written["packets"] += [(at - PACKET, ramp(PACKET + early, at - PACKET))]
    written["packets"] += [(at, np.r_[np.full(early, 0.25), ramp(PACKET, at + early)])]
    written["packets"].sort(key=lambda p: p[0])
    written["packets"] = [p for p in written["packets"] if not at < p[0] < at + early + PACKET]
    path = write_streams(tmp_path / "overlap.mkv", [written])
    track = decode_audio(path)
    assert track.span.holes == () and track.waveform.shape == (3 * RATE,)
    np.testing.assert_array_equal(track.waveform, ramp(3 * RATE))


def test_decoding_stops_a_tenth_of_a_second_past_what_is_asked(tmp_path):
    path = write_streams(tmp_path / "long.mkv", [stream(0, 3 * RATE)])
    cut = decode_audio(path, max_seconds=1.0)
    assert cut.waveform.shape == (17600,)  # 1.1 s: the 110th packet ends there.
    assert cut.span.end_s == 1.1
    np.testing.assert_array_equal(cut.waveform, ramp(17600))


def test_another_rate_is_resampled_to_16_khz_and_a_long_silence_in_pieces(tmp_path):
    """48 kHz from 2 s on: 96,000 samples of silence (more than one resampler piece), then a
    440 Hz tone; at 16 kHz the silence is 32,000 samples and the tone is where it was."""
    rate = 48000
    t = np.arange(rate) / rate
    tone = 0.5 * np.sin(2 * np.pi * 440 * t)
    written = {"rate": rate, "packets": [(2 * rate + k, tone[k : k + 480]) for k in
                                         range(0, rate, 480)]}  # fmt: skip
    path = write_streams(tmp_path / "48k.mkv", [stream(0, 3 * RATE), written])
    track = decode_audio(path, 1)
    assert track.span.start_s == 2.0 and track.span.end_s == 3.0
    assert track.record()["sample_rate"] == rate
    assert track.waveform.shape[0] == pytest.approx(48000, abs=32)
    np.testing.assert_allclose(track.waveform[:31900], 0.0, atol=1e-6)
    inner = np.arange(32400, 47600)
    np.testing.assert_allclose(
        track.waveform[inner], 0.5 * np.sin(2 * np.pi * 440 * (inner / RATE - 2.0)), atol=2e-3
    )


def test_what_a_stream_that_cannot_be_read_says(tmp_path):
    path = write_streams(tmp_path / "one.mkv", [stream(0, RATE)])
    with pytest.raises(MediaError) as raised:
        decode_audio(path, 1)
    assert str(raised.value) == "no audio stream 1 (it has 1: 0-0)"
    silent = write_streams(tmp_path / "video.mkv", [], video=True)
    with pytest.raises(MediaError) as raised:
        decode_audio(silent)
    assert str(raised.value) == "no audio stream"
    broken = tmp_path / "broken.mkv"
    broken.write_bytes(b"\x1a\x45\xdf\xa3 and then nothing")
    with pytest.raises(MediaError, match=r"^unreadable or corrupt audio \("):
        decode_audio(broken)


def test_an_empty_stream_and_non_finite_samples_are_refused(tmp_path):
    import soundfile

    empty = tmp_path / "empty.wav"
    soundfile.write(empty, np.zeros(0, np.float32), RATE, subtype="FLOAT")
    with pytest.raises(MediaError, match="^the audio stream holds no samples$"):
        decode_audio(empty)
    samples = np.zeros(RATE, np.float32)
    samples[[5, 6]] = np.nan
    samples[[700, 900, 901]] = [np.inf, -np.inf, np.nan]
    bad = tmp_path / "bad.wav"
    soundfile.write(bad, samples, RATE, subtype="FLOAT")
    with pytest.raises(NonFiniteAudioError) as raised:
        decode_audio(bad)
    assert str(raised.value) == "5 audio samples are NaN or Inf"


def test_a_streams_length_from_its_header_or_what_was_decoded(tmp_path):
    import soundfile

    wav = tmp_path / "a.wav"
    soundfile.write(wav, np.zeros(RATE * 5 // 2, np.float32), RATE)
    assert _stream_seconds(wav, 1.0) == 2.5  # The stream's own duration.
    assert _stream_seconds(wav, 9.0) == 9.0  # Never shorter than what was decoded.
    mkv = write_streams(tmp_path / "a.mkv", [stream(0, 3 * RATE)])  # Only the container's.
    assert _stream_seconds(mkv, 1.0) == pytest.approx(3.0, abs=1e-9)
    assert _stream_seconds(mkv, 4.0) == 4.0
    assert _stream_seconds(tmp_path / "gone.wav", 1.5) == 1.5


def test_decoding_from_a_late_start_stops_past_what_is_asked_after_that_start(tmp_path):
    """Stream 1 starts at 0.5 s on the container's clock: 1 s asked is 1.1 s of it, to 1.6 s."""
    path = write_streams(tmp_path / "two.mkv", [stream(0, 3 * RATE), stream(8000, 3 * RATE)])
    cut = decode_audio(path, 1, max_seconds=1.0)
    assert cut.waveform.shape == (8000 + 17600,)
    assert (cut.span.start_s, cut.span.end_s) == (0.5, 1.6)


def frames_stream(frames):
    """A container and stream of hand-made frames, as ``_decode_stream`` reads them."""
    import types

    container = types.SimpleNamespace(decode=lambda stream: iter(frames))
    stream = types.SimpleNamespace(
        codec_context=types.SimpleNamespace(sample_rate=RATE), time_base=fractions.Fraction(1, 1000)
    )
    return container, stream


def test_frames_without_a_time_continue_where_the_last_one_ended():
    from policy_bridge.media.audio_io import _decode_stream
    from tests.test_timeline import fake_frame

    untimed = [fake_frame(np.full(100, k + 1.0), None) for k in range(3)]
    track = _decode_stream(*frames_stream(untimed), origin=None, max_seconds=None)
    assert track.origin_s == 0.0  # No time to start from: the stream's own start is 0.
    np.testing.assert_array_equal(track.waveform, np.repeat([1.0, 2.0, 3.0], 100))
    assert (track.span.start_s, track.span.end_s) == (0.0, 300 / RATE)
    # A timed frame, then untimed ones: each goes on from the end of the one before.
    mixed = [fake_frame(np.full(100, 1.0), 0.5), *untimed[1:]]
    track = _decode_stream(*frames_stream(mixed), origin=0.0, max_seconds=None)
    assert track.span.start_s == 0.5 and track.span.end_s == 0.5 + 300 / RATE
    np.testing.assert_array_equal(track.waveform[8000:], np.repeat([1.0, 2.0, 3.0], 100))


def test_frames_that_hold_no_samples_are_a_stream_with_none():
    from policy_bridge.media.audio_io import _decode_stream
    from tests.test_timeline import fake_frame

    empty = [fake_frame(np.zeros(0), 0.0), fake_frame(np.zeros(0), 0.0)]
    with pytest.raises(MediaError, match="^the audio stream holds no samples$"):
        _decode_stream(*frames_stream(empty), origin=0.0, max_seconds=None)
