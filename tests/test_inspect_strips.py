"""Strips and clips of windows (``policy_bridge.inspect.strips``) read from small videos
whose frames draw their own index, checked frame by frame against the timeline worked out by
hand: each video decoded once, the order kept, resize as the build resized, and what a
missing, corrupt or silent video gives."""

import numpy as np
import pytest

from experiments.synthetic_video import decode_index, write_video
from policy_bridge.media.windows import frame_offsets
from tests.test_inspect import LATE_FRAMES, expected_frame


@pytest.fixture(scope="module")
def indexed_videos(tmp_path_factory):
    root = tmp_path_factory.mktemp("strips")
    write_video(root / "a_plain.mkv", 4.0, seed=1, audio_codec="pcm_s16le")
    write_video(root / "b_late.mkv", 4.0, seed=2, audio_codec="pcm_s16le", frame_times=LATE_FRAMES)
    write_video(root / "c_silent.mkv", 3.0, seed=3, audio_codec=None)
    (root / "d_broken.mkv").write_bytes(b"not a video at all")
    return root


def test_read_strips_decodes_each_video_once_and_keeps_their_order(indexed_videos, tmp_path):
    from policy_bridge.inspect.strips import read_strips

    plain, late = indexed_videos / "a_plain.mkv", indexed_videos / "b_late.mkv"
    windows = [(plain, 2.0), (tmp_path / "gone.mkv", 1.0), (late, 1.0), (plain, 1.0)]
    done = []
    strips = read_strips(windows, "floor", "linear", count=2, on_video=lambda: done.append(1))
    assert len(done) == 3  # Three videos, one of them twice.
    assert strips[1].frames is None
    assert strips[1].problem == f"{tmp_path / 'gone.mkv'} is no longer there"
    assert strips[1].ticks.tolist() == [32, 63]
    for strip, start, times in ((strips[0], 2.0, None), (strips[2], 1.0, LATE_FRAMES),
                                (strips[3], 1.0, None)):  # fmt: skip
        assert strip.problem is None
        ticks = [round(start * 32), round(start * 32) + 31]
        assert strip.ticks.tolist() == ticks
        assert [decode_index(f) for f in strip.frames] == [expected_frame(t, times) for t in ticks]


def test_strips_are_resized_as_the_build_resized(indexed_videos):
    """A DS/ built with --resize area shows its strips resized by area, as its rows were."""
    from policy_bridge.inspect.strips import read_strips
    from policy_bridge.media.video import timeline_frames

    video = indexed_videos / "a_plain.mkv"
    (area,) = read_strips([(video, 1.0)], "floor", "area", count=1)
    (linear,) = read_strips([(video, 1.0)], "floor", "linear", count=1)
    ((_, built),) = list(timeline_frames(video, [32], resize="area"))
    np.testing.assert_array_equal(area.frames[0], built)
    assert not np.array_equal(area.frames[0], linear.frames[0])


def test_each_strip_with_clips_gives_the_windows_frames_and_audio(indexed_videos):
    from policy_bridge.inspect.strips import each_strip, window_audio
    from policy_bridge.media.audio_io import decode_audio

    plain, late = indexed_videos / "a_plain.mkv", indexed_videos / "b_late.mkv"
    silent, broken = indexed_videos / "c_silent.mkv", indexed_videos / "d_broken.mkv"
    windows = [(late, 1.0), (plain, 0.5), (silent, 1.0), (broken, 1.0), (late, 2.0), (broken, 2.0)]
    seen = []
    made = dict(
        each_strip(windows, "floor", "linear", 2, clips=True, on_video=lambda: seen.append(1))
    )
    assert sorted(made) == [0, 1, 2, 3, 4, 5] and len(seen) == 4
    for number, (path, start) in enumerate(windows[:3]):
        strip = made[number]
        times = LATE_FRAMES if path == late else None
        ticks = [round(start * 32) + t for t in frame_offsets("floor")]
        expected = [expected_frame(t, times) for t in ticks]
        assert [decode_index(f) for f in strip.clip_frames] == expected
        assert [decode_index(f) for f in strip.frames] == [expected[0], expected[-1]]
    track = decode_audio(late).waveform
    np.testing.assert_array_equal(made[0].audio, window_audio(track, 1.0))
    np.testing.assert_array_equal(made[4].audio, window_audio(track, 2.0))
    assert made[0].audio_problem is None and made[0].audio.shape == (16000,)
    assert made[2].audio is None and made[2].audio_problem.startswith("no audio: ")
    for number in (3, 5):  # Every window of a broken video says why.
        assert made[number].frames is None and made[number].problem.startswith(f"{broken}: ")
    # Without clips: no clip frames, no audio read (so a silent video's strip has no problem).
    for video in (late, silent):
        (only,) = [strip for _, strip in each_strip([(video, 1.0)], "floor", "linear", 2)]
        assert only.clip_frames is None and only.audio is None and only.audio_problem is None
        assert only.problem is None and len(only.frames) == 2
    # The build's audio stream: a video with one has no stream 1.
    ((_, other),) = each_strip([(late, 1.0)], "floor", "linear", 2, clips=True, audio_stream=1)
    assert other.audio is None and "no audio stream 1" in other.audio_problem


def test_a_clip_holds_its_frames_at_16_fps_and_its_second_of_sound(tmp_path):
    import av

    from policy_bridge.inspect.clips import write_clip

    frames = [np.full((160, 256, 3), 10 * n, np.uint8) for n in range(16)]
    tone = (0.5 * np.sin(np.arange(16000) * 2 * np.pi * 440 / 16000)).astype(np.float32)
    write_clip(tmp_path / "c.webm", frames, tone)
    with av.open(str(tmp_path / "c.webm")) as container:
        assert container.format.name.split(",")[0] in ("matroska", "webm")
        video, audio = container.streams.video[0], container.streams.audio[0]
        assert (video.codec_context.name, audio.codec_context.name) == ("vp8", "opus")
        assert (video.width, video.height) == (256, 160)
        assert video.average_rate == 16 and audio.channels == 1
        shown = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(shown) == 16
    assert [round(float(f.mean()) / 10) for f in shown] == list(range(16))
    with av.open(str(tmp_path / "c.webm")) as container:
        sound = np.concatenate([f.to_ndarray().reshape(-1) for f in container.decode(audio=0)])
    assert 0.95 < len(sound) / 48000 < 1.1
    assert 0.3 < np.sqrt(np.mean(sound[4800:-4800] ** 2)) < 0.4  # 0.5 / sqrt(2), Opus-coded.
    write_clip(tmp_path / "quiet.webm", frames[:4], None)
    with av.open(str(tmp_path / "quiet.webm")) as container:
        assert len(container.streams.audio) == 0 and len(container.streams.video) == 1
    # A loud second is clipped to full scale, not wrapped.
    write_clip(tmp_path / "loud.webm", frames[:2], 4 * tone)
    with av.open(str(tmp_path / "loud.webm")) as container:
        loud = np.concatenate([f.to_ndarray().reshape(-1) for f in container.decode(audio=0)])
    assert np.abs(loud).max() < 1.2 and np.sqrt(np.mean(loud[4800:-4800] ** 2)) > 0.6
    write_clip(tmp_path / "one.webm", frames[5:6], None)  # A clip of a single frame.
    with av.open(str(tmp_path / "one.webm")) as container:
        (single,) = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert single.shape == (160, 256, 3) and round(float(single.mean())) == 50
    names = ["c.webm", "loud.webm", "one.webm", "quiet.webm"]
    assert sorted(p.name for p in tmp_path.iterdir()) == names
