"""Video streams on the container's clock, from small videos written here with known frame
times: each frame draws its own index, so a decoded frame says which one it is
(``decode_index``), and every expected time, span and tick is worked out from how the file
was written (MKV keeps times to the millisecond)."""

import types

import cv2
import numpy as np
import pytest

from experiments.synthetic_video import decode_index, write_video
from policy_bridge.media.timeline import MediaError, StreamSpan
from policy_bridge.media.video import (
    FRAME_HEIGHT,
    FRAME_WIDTH,
    probe_video,
    resize_frame,
    timeline_frames,
)

SIZE = (90, 160)
# 40 ms frames, then 400 ms without one (a hole past the 250 ms held-frame limit), then 40 ms.
TIMES = np.r_[np.arange(10) * 0.04, 0.76 + np.arange(10) * 0.04]


def write(path, times=TIMES, **options):
    return write_video(path, 1.0, frame_times=times, size=SIZE, audio_codec=None, **options)


def test_a_probe_gives_the_frames_times_span_holes_rate_and_size(tmp_path):
    track = probe_video(write(tmp_path / "v.mkv"))
    np.testing.assert_allclose(track.frame_times, TIMES, atol=1e-9)
    assert track.origin_s == 0.0
    # From the first frame to a period past the last; the hole from a period past frame 9.
    assert track.span.start_s == 0.0 and track.span.end_s == pytest.approx(1.16, abs=1e-9)
    assert np.allclose(track.span.holes, [(0.4, 0.76)], atol=1e-9)
    assert (track.width, track.height, track.rotation) == (160, 90, 0)
    assert track.record()["frames"] == 20
    held = probe_video(tmp_path / "v.mkv", held_frame_seconds=0.5)  # Holds a 400 ms gap.
    assert held.span.holes == ()


def test_the_rate_is_the_streams_own_or_else_its_median_period(tmp_path, monkeypatch):
    from policy_bridge.media import video

    assert probe_video(write(tmp_path / "v.mkv")).frame_rate == 30.0  # As written (fps=30).
    steady = write_video(tmp_path / "s.mp4", 1.0, fps=20, size=SIZE, audio_codec=None)
    assert probe_video(steady).frame_rate == 20.0
    real_open = video._open_video

    class Rateless:  # The same container, its video stream stating no average rate.
        def __init__(self, path):
            self.container = real_open(path)
            self.stream = self.container.streams.video[0]
            facade = types.SimpleNamespace(
                time_base=self.stream.time_base,
                codec_context=self.stream.codec_context,
                average_rate=None,
                real=self.stream,
            )
            self.streams = types.SimpleNamespace(video=[facade])
            self.start_time = self.container.start_time

        def demux(self, stream):
            return self.container.demux(stream.real)

        def close(self):
            self.container.close()

    monkeypatch.setattr(video, "_open_video", Rateless)
    monkeypatch.setattr(video, "display_rotation", lambda path: 0)
    assert probe_video(tmp_path / "v.mkv").frame_rate == pytest.approx(25.0, rel=1e-9)


def test_a_lone_frame_lasts_one_tick(tmp_path):
    track = probe_video(write(tmp_path / "one.mkv", times=np.array([0.5])))
    assert track.origin_s == 0.5  # Its only stream starts the container.
    assert track.span == StreamSpan(0.0, 1 / 32, ())


def test_the_display_rotation_is_read_in_whole_degrees_from_0_to_360(tmp_path):
    assert probe_video(write(tmp_path / "a.mkv", rotation=90)).rotation == 90
    assert probe_video(write(tmp_path / "b.mkv", rotation=-90)).rotation == 270
    assert probe_video(write(tmp_path / "c.mkv", rotation=180)).rotation == 180


def test_what_a_file_without_usable_video_says(tmp_path):
    import soundfile

    wav = tmp_path / "a.wav"
    soundfile.write(wav, np.zeros(1600, np.float32), 16000)
    with pytest.raises(MediaError, match="^no video stream$"):
        probe_video(wav)
    with pytest.raises(MediaError, match="^no video stream$"):
        list(timeline_frames(wav, [0]))
    broken = tmp_path / "broken.mkv"
    broken.write_bytes(b"not a video at all")
    with pytest.raises(MediaError, match=r"^unreadable or corrupt video \("):
        probe_video(broken)


def test_each_tick_shows_the_latest_frame_at_or_before_it(tmp_path):
    """Tick g is g/32 s: by hand, the frame written last at or before it, the first frame
    before the first, and the frame before a hole all through it."""
    path = write(tmp_path / "v.mkv")
    ticks = [0, 1, 2, 3, 12, 20, 24, 25, 26, 37]
    expected = [int(np.searchsorted(TIMES, g / 32 + 1e-6, side="right")) - 1 for g in ticks]
    assert expected == [0, 0, 1, 2, 9, 9, 9, 10, 11, 19]  # 0.4-0.76 s: frame 9 holds.
    decoded = list(timeline_frames(path, ticks))
    assert [tick for tick, _ in decoded] == ticks
    assert [decode_index(frame) for _, frame in decoded] == expected
    assert all(
        f.shape == (FRAME_HEIGHT, FRAME_WIDTH, 3) and f.dtype == np.uint8 for _, f in decoded
    )
    assert decoded[0][1] is decoded[1][1]  # Ticks of one source frame share its conversion.


def test_a_frame_stamped_on_a_tick_belongs_to_it(tmp_path):
    """A frame at exactly 0.25 s (tick 8): tick 8 shows it, tick 7 the frame before."""
    path = write(tmp_path / "v.mkv", times=np.array([0.0, 0.25, 0.5]))
    assert [decode_index(f) for _, f in timeline_frames(path, [7, 8, 15, 16])] == [0, 1, 1, 2]


def test_ticks_count_from_the_container_start_or_a_given_origin(tmp_path):
    times = np.round(10.0 + np.arange(30) * 0.04, 3)
    path = write(tmp_path / "ten.mkv", times=times)
    track = probe_video(path)
    assert track.origin_s == 10.0 and track.span.start_s == 0.0
    np.testing.assert_allclose(track.frame_times, np.arange(30) * 0.04, atol=1e-9)
    assert [decode_index(f) for _, f in timeline_frames(path, [0, 8, 16])] == [0, 6, 12]
    later = timeline_frames(path, [0, 8], origin_s=10.5)
    assert [decode_index(f) for _, f in later] == [12, 18]


@pytest.mark.parametrize(
    ("resize", "flag"), [("linear", cv2.INTER_LINEAR), ("area", cv2.INTER_AREA)]
)
def test_resize_is_opencvs_filter_to_160_by_256(resize, flag):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    expected = cv2.resize(image, (256, 160), interpolation=flag)
    np.testing.assert_array_equal(resize_frame(image, resize), expected)
    assert resize_frame(image).shape == (160, 256, 3)
    with pytest.raises(ValueError, match="^unknown resize 'cubic'$"):
        resize_frame(image, "cubic")


def test_a_probe_records_every_field_to_the_thousandth_of_a_frame_per_second(tmp_path):
    from policy_bridge.media.video import VideoTrack

    track = probe_video(write(tmp_path / "v.mkv"))
    assert track.record() == {
        "start_s": 0.0,
        "end_s": 1.16,
        "holes": [[0.4, 0.76]],
        "frames": 20,
        "fps": 30.0,
        "width": 160,
        "height": 90,
        "rotation": 0,
    }
    odd = VideoTrack(0.0, np.zeros(1), StreamSpan(0.0, 1.0), 1 / 0.0337, 64, 48, 90)
    assert odd.record()["fps"] == 29.674 and odd.record()["rotation"] == 90


def test_two_frames_last_one_period_each(tmp_path):
    track = probe_video(write(tmp_path / "two.mkv", times=np.array([0.0, 0.1])))
    assert track.span.end_s == pytest.approx(0.2, abs=1e-9)


class Reading:
    """A real container of ``path`` whose packets and frames come from ``read`` instead."""

    def __init__(self, path, read, real_open):
        self.container = real_open(path)
        self.streams, self.start_time = self.container.streams, self.container.start_time
        self.demux = self.decode = read

    def close(self):
        self.container.close()

    def __enter__(self):
        return self

    def __exit__(self, *exception):
        self.close()


def test_a_video_stream_without_frames_says_so_everywhere(tmp_path, monkeypatch):
    from policy_bridge.media import video

    path = write(tmp_path / "v.mkv")
    real_open = video._open_video
    monkeypatch.setattr(video, "_open_video", lambda p: Reading(p, lambda *s: iter(()), real_open))
    with pytest.raises(MediaError, match="^no decodable video frames$"):
        probe_video(path)
    with pytest.raises(MediaError, match="^no decodable video frames$"):
        list(timeline_frames(path, [0]))
    assert video.display_rotation(path) == 0
    monkeypatch.undo()
    assert video.display_rotation(tmp_path / "missing.mkv") == 0  # Read elsewhere, it says why.


def write_audio_first(path):
    """An MKV whose first packet is audio, then 10 frames at 10 fps: a reader of every
    stream's frames meets audio first."""
    import fractions

    import av

    with av.open(str(path), "w") as container:
        audio = container.add_stream("pcm_s16le", rate=16000, layout="mono")
        picture = container.add_stream("mpeg4", rate=10)
        picture.width, picture.height, picture.pix_fmt = 160, 90, "yuv420p"
        picture.set_display_rotation(90)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 1600), np.int16), format="s16",
                                           layout="mono")  # fmt: skip
        frame.sample_rate, frame.pts, frame.time_base = 16000, 0, fractions.Fraction(1, 16000)
        for packet in audio.encode(frame):
            container.mux(packet)
        for packet in audio.encode():
            container.mux(packet)
        from experiments.synthetic_video import frame_image, texture_for

        texture = texture_for(0, SIZE)
        for index in range(10):
            image = av.VideoFrame.from_ndarray(frame_image(index, SIZE, texture), "rgb24")
            for packet in picture.encode(image):
                container.mux(packet)
        for packet in picture.encode():
            container.mux(packet)
    return path


def test_only_the_video_streams_frames_are_read_beside_audio(tmp_path):
    from policy_bridge.media.video import display_rotation

    path = write_audio_first(tmp_path / "mixed.mkv")
    assert display_rotation(path) == 90
    assert [decode_index(f) for _, f in timeline_frames(path, [0, 4, 8, 31])] == [0, 1, 2, 9]
    with_aac = write_video(tmp_path / "aac.mkv", 1.0, fps=10, size=SIZE)
    assert [decode_index(f) for _, f in timeline_frames(with_aac, [0, 4, 31])] == [0, 1, 9]


def test_timeline_frames_take_the_asked_filter(tmp_path):
    import av

    path = write(tmp_path / "v.mkv")
    with av.open(str(path)) as container:
        first = next(container.decode(container.streams.video[0])).to_ndarray(format="rgb24")
    ((_, area),) = list(timeline_frames(path, [0], resize="area"))
    expected = cv2.resize(first, (256, 160), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(area, expected)


def test_a_stream_that_fails_mid_read_is_unreadable_not_a_traceback(tmp_path, monkeypatch):
    import av

    from policy_bridge.media import video

    def fail(*streams):
        raise av.error.InvalidDataError(1094995529, "Invalid data found")
        yield  # A generator, as PyAV's demux and decode are.

    path = write(tmp_path / "v.mkv")
    real_open = video._open_video
    monkeypatch.setattr(video, "_open_video", lambda p: Reading(p, fail, real_open))
    message = r"^unreadable or corrupt video \(\[Errno 1094995529\] Invalid data found\)$"
    with pytest.raises(MediaError, match=message):
        probe_video(path)
    with pytest.raises(MediaError, match=message):
        list(timeline_frames(path, [0]))
    assert video.display_rotation(path) == 0  # Its frames say why where they are read.
