"""A dataset row's audio and video come from the same moment of the recording.

Oracles that are not the code under test: stub encoders (tests/stub_encoders.py) report which
source frames a row's video came from and which slot of the stepped tone, and where its
click, its audio holds; the expected values are worked out here from how the videos were
written (frame i at i / fps, or at its own VFR time; slot k's pitch and click at k · 0.25 s).
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from experiments.synthetic_video import (
    frame_image,
    slot_mel_bin,
    texture_for,
    write_video,
)
from jaxclip.data.dataset_dir import load_dataset_dir
from policy_bridge.dataset.build import BuildSettings, build_dataset, video_rows
from policy_bridge.dataset.window_encoder import EncoderCalls, WindowEncoder
from policy_bridge.media.audio_io import decode_audio, read_wav_16k_mono
from policy_bridge.media.video import timeline_frames
from policy_bridge.media.windows import frame_offsets
from tests.stub_encoders import FrameIndexVideoEncoder, ToneReportingAST, reported_frames

SKIP = 1.0
CLICK_FRAME = 4  # The click at 50-52 ms: the 25 ms frame every 10 ms centred nearest is 4.
VFR_TIMES = np.cumsum(np.r_[0.0, np.tile([1 / 30, 1 / 60, 1 / 45], 60)])[:150]
LATE_VIDEO_TIMES = 0.5 + np.arange(105) / 30  # Frames from 0.5 s to 4 s, audio from 0.
FROZEN_TIMES = np.r_[np.arange(60), np.arange(75, 120)] / 30  # No frame from 2.0 s to 2.5 s.
# The authors' np.linspace(s, e - 1, 16, dtype=int): 31 k / 15 for k = 0..15, truncated.
FLOOR_OFFSETS = [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 31]
PCM = {"audio_codec": "pcm_s16le"}

# name -> (write_video arguments, frame times or fps). Every video is 4 s unless it says.
VIDEOS = {
    "aligned.mp4": ({}, 30),
    "late_audio.mp4": ({"audio_start_s": 0.5}, 30),
    "audio_hole.mp4": ({"audio_holes": ((2.0, 2.5),)}, 30),
    "aligned.mkv": (PCM, 30),
    "late_audio.mkv": ({**PCM, "audio_start_s": 0.5}, 30),
    "audio_hole.mkv": ({**PCM, "audio_holes": ((2.0, 2.5),)}, 30),
    "sixty.mp4": ({"fps": 60}, 60),
    "variable.mkv": ({**PCM, "frame_times": VFR_TIMES}, VFR_TIMES),
    "late_video.mkv": ({**PCM, "frame_times": LATE_VIDEO_TIMES}, LATE_VIDEO_TIMES),
    "video_hole.mkv": ({**PCM, "frame_times": FROZEN_TIMES}, FROZEN_TIMES),
}


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pairing")
    for name, (arguments, _) in VIDEOS.items():
        write_video(root / name, 4.0, seed=len(name), **arguments)
    return root


@pytest.fixture(scope="module")
def stub_encoder():
    return WindowEncoder(FrameIndexVideoEncoder(), ToneReportingAST())


def stub_rows(encoder, path, **settings):
    settings = BuildSettings(skip_seconds=settings.pop("skip_seconds", SKIP), **settings)
    return video_rows(encoder, Path(path), 0, None, settings, EncoderCalls())


def expected_frames(starts, frames) -> np.ndarray:
    """By hand: tick g is g / 32 s; it shows the latest frame written at or before it."""
    ticks = np.round(np.asarray(starts) * 32).astype(int)[:, None] + np.array(FLOOR_OFFSETS)
    moments = ticks / 32 + 1e-6
    if np.isscalar(frames):
        return np.floor(moments * frames).astype(int)
    return np.searchsorted(frames, moments, side="right") - 1


def assert_rows_pair(rows, frames) -> None:
    slots = np.round(rows["start_s"] / 0.25).astype(int)
    np.testing.assert_array_equal(rows["audio"][:, 0], [slot_mel_bin(k) for k in slots])
    np.testing.assert_array_equal(rows["audio"][:, 1], CLICK_FRAME)
    np.testing.assert_array_equal(reported_frames(rows), expected_frames(rows["start_s"], frames))


@pytest.mark.parametrize("name", sorted(VIDEOS))
def test_each_row_holds_one_moment_of_both_streams(videos, stub_encoder, name):
    rows, streams = stub_rows(stub_encoder, videos / name)
    assert_rows_pair(rows, VIDEOS[name][1])
    arguments = VIDEOS[name][0]
    starts = rows["start_s"].tolist()
    if "hole" in name:  # 2.0-2.5 s (AAC: to its 1024-sample frame edges).
        (hole,) = streams["audio"]["holes"] + streams["video"]["holes"]
        assert abs(hole[0] - 2.0) < 0.03 and abs(hole[1] - 2.5) < 0.03
        assert all(s + 1.0 <= hole[0] + 1e-6 or s >= hole[1] - 1e-6 for s in starts)
        assert streams["windows_dropped"] >= 5 and len(starts) == 9 - streams["windows_dropped"]
    else:
        # By hand: the last frame's time plus one median frame period ends the video.
        end = 4.0 if name != "variable.mkv" else VFR_TIMES[-1] + 1 / 45
        assert starts == [1.0 + 0.25 * k for k in range(int((end - 2.0) / 0.25) + 1)]
    if "audio_start_s" in arguments:
        assert abs(streams["audio"]["start_s"] - 0.5) < 0.03  # AAC: its priming frame first.
    assert streams["video"]["start_s"] == (0.5 if name == "late_video.mkv" else 0.0)


def test_a_rate_error_of_a_hundredth_of_a_percent_shows_after_minutes(tmp_path, stub_encoder):
    # 0.01 % of 295 s is 30 ms: the click moves three 10 ms frames, the frames one index.
    path = write_video(tmp_path / "long.mkv", 300.0, size=(48, 80), layout="mono", seed=3, **PCM)
    rows, streams = stub_rows(stub_encoder, path, skip_seconds=295.0)
    assert rows["start_s"].size == 17 and streams["video"]["frames"] == 9000
    assert_rows_pair(rows, 30)


def test_late_audio_and_holes_give_the_aligned_rows_with_real_encoders(tmp_path, media_encoders):
    """The done criterion: PCM, so the content is bit-identical; real (small) encoders."""
    paths = {
        name: write_video(tmp_path / f"{name}.mkv", 5.0, seed=7, **PCM, **arguments)
        for name, arguments in {
            "aligned": {},
            "late": {"audio_start_s": 0.5},
            "hole": {"audio_holes": ((2.5, 3.0),)},
            "mono": {"layout": "mono"},
        }.items()
    }
    rows = {name: stub_rows(media_encoders, path)[0] for name, path in paths.items()}
    reference = rows["aligned"]
    for name in ("late", "hole", "mono"):
        ours = rows[name]
        same = np.isin(reference["start_s"], ours["start_s"])
        assert same.sum() == ours["start_s"].size and same.sum() >= 8, name
        for stream, tolerance in (("audio", 1e-4), ("video", 1e-5)):
            expected = reference[stream][same]
            error = np.linalg.norm(ours[stream] - expected) / np.linalg.norm(expected)
            assert error <= tolerance, (name, stream, error)


@pytest.fixture(scope="module")
def media_encoders(tmp_path_factory):
    from experiments.main import main
    from policy_bridge.models.ast_model import load_ast
    from policy_bridge.models.mineclip_checkpoint import load_mineclip

    root = tmp_path_factory.mktemp("pairing_encoders")
    assert main(["encoders", "random", "--out", str(root), "--seed", "4"]) == 0
    return WindowEncoder(load_mineclip(root / "mineclip_attn.pth"), load_ast(root / "ast"))


@pytest.mark.parametrize(
    "layout, gains",
    [
        ("mono", (0.8,)),
        ("stereo", (1.0, 0.0)),
        ("stereo", (0.6, 0.6)),
        ("5.1", (1, 0.5, 0.25, 0, 1, 1)),
    ],
)
def test_the_level_is_the_channel_mean(tmp_path, layout, gains):
    path = write_video(
        tmp_path / "level.mkv", 2.0, tone_hz=440.0, layout=layout, channel_gains=gains, **PCM
    )
    waveform = decode_audio(path).waveform
    assert waveform.shape == (32000,)
    # By hand: every channel is gain · 0.3 sin(2π 440 t); the mean has amplitude mean(gain).
    expected = np.mean(gains) * 0.3 * np.sin(2 * np.pi * 440.0 * np.arange(32000) / 16000)
    np.testing.assert_allclose(waveform[200:-200], expected[200:-200], atol=2e-3)


def test_prompts_and_the_dataset_read_audio_alike(tmp_path):
    import av

    path = tmp_path / "prompt.wav"
    rate, seconds = 48000, 1.5
    times = np.arange(int(rate * seconds)) / rate
    left, right = 0.4 * np.sin(2 * np.pi * 700 * times), 0.2 * np.sin(2 * np.pi * 1300 * times)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("pcm_s16le", rate=rate, layout="stereo")
        pcm = np.round(np.stack([left, right]).T.reshape(1, -1) * 32767).astype(np.int16)
        frame = av.AudioFrame.from_ndarray(pcm, format="s16", layout="stereo")
        frame.sample_rate = rate
        for packet in [*stream.encode(frame), *stream.encode()]:
            container.mux(packet)
    prompt, _ = read_wav_16k_mono(path)
    dataset = decode_audio(path).waveform
    np.testing.assert_allclose(prompt, dataset, atol=1e-6)
    at_16k = np.arange(24000) / 16000
    expected = 0.2 * np.sin(2 * np.pi * 700 * at_16k) + 0.1 * np.sin(2 * np.pi * 1300 * at_16k)
    assert prompt.shape == (24000,)
    np.testing.assert_allclose(prompt[200:-200], expected[200:-200], atol=2e-3)


@pytest.mark.parametrize("resize, flag", [("linear", cv2.INTER_LINEAR), ("area", cv2.INTER_AREA)])
def test_frames_are_rgb_resized_with_the_chosen_opencv_filter(tmp_path, resize, flag):
    size = (360, 640)  # Textured, and lossless (FFV1 RGB), so the filter alone decides.
    path = write_video(tmp_path / "lossless.mkv", 1.0, codec="ffv1", size=size, seed=5, **PCM)
    texture = texture_for(5, size)
    for tick, frame in timeline_frames(path, [0, 16, 31], resize=resize):
        source = frame_image((tick * 30) // 32, size, texture)
        np.testing.assert_array_equal(frame, cv2.resize(source, (256, 160), interpolation=flag))
    other = cv2.INTER_AREA if flag == cv2.INTER_LINEAR else cv2.INTER_LINEAR
    assert np.abs(frame.astype(int) - cv2.resize(source, (256, 160), interpolation=other)).max() > 8


def test_audio_stream_picks_the_track_and_a_missing_one_is_a_skip(tmp_path, stub_encoder):
    import av

    path = tmp_path / "two_tracks.mkv"
    write_video(path, 3.0, **PCM)
    with av.open(str(path)) as source, av.open(str(tmp_path / "mic.mkv"), "w") as target:
        mapping = {s.index: target.add_stream_from_template(s) for s in source.streams}
        microphone = target.add_stream("pcm_s16le", rate=16000, layout="mono")
        for packet in source.demux():
            if packet.dts is not None:
                packet.stream = mapping[packet.stream.index]
                target.mux(packet)
        silence = av.AudioFrame.from_ndarray(
            np.zeros((1, 48000), np.int16), format="s16", layout="mono"
        )
        silence.sample_rate = 16000
        for packet in [*microphone.encode(silence), *microphone.encode()]:
            target.mux(packet)
    rows, streams = stub_rows(stub_encoder, tmp_path / "mic.mkv", audio_stream=0)
    assert_rows_pair(rows, 30)
    rows, streams = stub_rows(stub_encoder, tmp_path / "mic.mkv", audio_stream=1)
    assert streams["audio"]["stream"] == 1 and streams["audio"]["sample_rate"] == 16000
    assert np.all(rows["audio"][:, 2] < -15)  # The microphone track is silent.
    from policy_bridge.media.timeline import MediaError

    with pytest.raises(MediaError, match="no audio stream 2"):
        stub_rows(stub_encoder, tmp_path / "mic.mkv", audio_stream=2)


def test_the_manifest_records_each_streams_clock(videos, stub_encoder, tmp_path):
    out = tmp_path / "DS"
    chosen = [videos / "late_audio.mkv", videos / "audio_hole.mkv"]
    settings = BuildSettings(skip_seconds=SKIP)
    build_dataset(chosen, stub_encoder, out, settings, {"stub": "1"})
    manifest = json.loads((out / "manifest.json").read_text())
    late, hole = manifest["sources"]
    assert late["audio"]["start_s"] == 0.5 and late["video"]["start_s"] == 0.0
    assert late["audio"]["layout"] == "stereo" and late["audio"]["channels"] == 2
    assert late["video"]["fps"] == 30.0 and late["video"]["rotation"] == 0
    assert (late["video"]["width"], late["video"]["height"]) == (320, 180)
    assert hole["audio"]["holes"] == [[2.0, 2.5]] and hole["windows_dropped"] == 5
    assert manifest["settings"]["frame_sampling"] == "floor"
    assert manifest["settings"]["resize"] == "linear" and manifest["settings"]["audio_stream"] == 0
    data = load_dataset_dir(out)
    assert data["audio"].shape[0] == 9 + 4


def test_floor_sampling_is_the_authors_truncating_linspace():
    assert frame_offsets("floor").tolist() == FLOOR_OFFSETS
    assert frame_offsets("stride").tolist() == list(range(0, 32, 2))


# A screen recorder's variable frame rate: 8-100 ms between frames, on MKV's 1 ms clock.
RECORDER_GAPS_MS = np.random.default_rng(11).integers(8, 101, 200)
RECORDER_TIMES = (
    np.cumsum(np.r_[0, RECORDER_GAPS_MS])[
        : np.searchsorted(np.cumsum(np.r_[0, RECORDER_GAPS_MS]), 4000)
    ]
    / 1000
)


def test_a_variable_frame_rate_gives_the_rows_of_a_constant_rate_copy(tmp_path, media_encoders):
    """Gaps up to the held-frame limit hold their frame: the rows equal those of a 32 fps copy
    whose tick g shows, by hand, the latest recorder frame at or before g/32 s. Lossless video
    and PCM audio, so the two files' content is bit-identical; real (small) encoders."""
    assert RECORDER_GAPS_MS.max() > 80 and RECORDER_GAPS_MS.min() < 15
    ticks = np.arange(4 * 32)
    shown = np.searchsorted(RECORDER_TIMES, ticks / 32 + 1e-6, side="right") - 1
    common = {"codec": "ffv1", "size": (72, 128), "audio_seconds": 3.5, "seed": 6, **PCM}
    recorder = write_video(tmp_path / "vfr.mkv", 4.0, frame_times=RECORDER_TIMES, **common)
    # AVI: its 1/32 s clock is exact (MKV would round g/32 s to milliseconds).
    constant = write_video(tmp_path / "cfr.avi", 4.0, fps=32, shown=shown, **common)
    ours, streams = stub_rows(media_encoders, recorder)
    theirs, _ = stub_rows(media_encoders, constant)
    assert streams["video"]["holes"] == [] and streams["windows_dropped"] == 0
    assert ours["start_s"].tolist() == [1.0 + 0.25 * k for k in range(7)]  # Audio ends at 3.5.
    for key in ("audio", "video", "start_s"):
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
    # Under the rule before held frames (a gap over a frame period and 20 ms is a hole), the
    # recorder's long gaps reach every window.
    from policy_bridge.media.timeline import MediaError

    with pytest.raises(MediaError, match="overlaps a hole"):
        stub_rows(media_encoders, recorder, held_frame_seconds=0.0)


def test_a_gap_past_the_held_frame_limit_is_a_hole(tmp_path, stub_encoder):
    # 30 fps with no frame from 2.0 s to 2.3 s (a 333 ms gap): a hole at the default 0.25 s,
    # held at 0.4 s.
    times = np.r_[np.arange(61), np.arange(70, 120)] / 30
    path = write_video(tmp_path / "gap.mkv", 4.0, frame_times=times, **PCM)
    rows, streams = stub_rows(stub_encoder, path)
    ((start, end),) = streams["video"]["holes"]
    assert start == pytest.approx(2.0 + 1 / 30, abs=2e-3) and end == pytest.approx(
        70 / 30, abs=1e-3
    )
    kept = rows["start_s"].tolist()
    assert kept == [1.0] + [2.5, 2.75, 3.0]  # Windows over [2.033, 2.333) are dropped.
    assert streams["windows_dropped"] == 5
    rows, streams = stub_rows(stub_encoder, path, held_frame_seconds=0.4)
    assert streams["video"]["holes"] == [] and rows["start_s"].size == 9
    assert_rows_pair(rows, times)


def test_a_rotated_video_is_recorded_warned_of_and_used_as_stored(tmp_path, stub_encoder, capsys):
    plain = write_video(tmp_path / "plain.mkv", 3.0, seed=2, **PCM)
    turned = write_video(tmp_path / "turned.mkv", 3.0, seed=2, rotation=90, **PCM)
    out = tmp_path / "DS"
    build_dataset([plain, turned], stub_encoder, out, BuildSettings(skip_seconds=SKIP), {"s": "1"})
    err = capsys.readouterr().err
    assert f"warning: {turned}: its display matrix turns the picture 90 degrees" in err
    assert f"warning: {plain}" not in err
    manifest = json.loads((out / "manifest.json").read_text())
    assert [s["video"]["rotation"] for s in manifest["sources"]] == [0, 90]
    data = load_dataset_dir(out)
    first, second = (data["episode"] == 0), (data["episode"] == 1)
    np.testing.assert_array_equal(data["video"][first], data["video"][second])  # Unrotated.


def test_a_container_that_starts_at_ten_seconds_is_timed_from_its_start(tmp_path, stub_encoder):
    """Both streams from 10 s on the container's clock (as a cut from a long recording keeps
    them): windows count from the container's start, 10 s. By hand: row s shows frame
    floor(30 s) and the tone of slot (10 + s) / 0.25."""
    times = np.round(10_000 + np.arange(120) * 1000 / 30) / 1000  # MKV's 1 ms clock.
    path = write_video(
        tmp_path / "from_ten.mkv", 4.0, frame_times=times, audio_start_s=10.0,
        audio_seconds=14.0, **PCM,
    )  # fmt: skip
    rows, streams = stub_rows(stub_encoder, path)
    assert streams["clock_origin_s"] == 10.0
    assert streams["audio"]["start_s"] == 0.0 and streams["video"]["start_s"] == 0.0
    starts = rows["start_s"]
    assert starts.tolist() == [1.0 + 0.25 * k for k in range(9)]
    slots = 40 + np.round(starts / 0.25).astype(int)
    np.testing.assert_array_equal(rows["audio"][:, 0], [slot_mel_bin(k) for k in slots])
    np.testing.assert_array_equal(reported_frames(rows), expected_frames(starts, times - 10))


@pytest.mark.parametrize(
    ("arguments", "first"),
    [
        ({"audio_start_s": 1.6}, 1.75),  # The audio starts after the 1 s skip: it binds.
        ({"frame_times": np.arange(39, 120) / 30}, 1.5),  # The video, from 1.3 s.
    ],
)
def test_a_stream_that_starts_after_the_skip_binds_the_first_window(
    tmp_path, stub_encoder, arguments, first
):
    path = write_video(tmp_path / "late.mkv", 4.0, seed=3, **PCM, **arguments)
    rows, _ = stub_rows(stub_encoder, path)
    assert rows["start_s"].tolist() == [first + 0.25 * k for k in range(int((3 - first) * 4) + 1)]
    assert_rows_pair(rows, arguments.get("frame_times", 30))


@pytest.mark.parametrize("hole_ms", [10, 30, 50, 100])
def test_audio_gaps_past_20_ms_are_holes(tmp_path, stub_encoder, hole_ms):
    """PCM in 10 ms packets, with the packets from 2.0 s to 2.0 s + the gap left out: a gap
    over 20 ms drops the windows over it, 1.25-2.0 s; a 10 ms one is silence in a window."""
    gap = (2.0, 2.0 + hole_ms / 1000)
    path = write_video(tmp_path / "gap.mkv", 4.0, audio_holes=(gap,), seed=2, **PCM)
    rows, streams = stub_rows(stub_encoder, path)
    all_starts = [1.0 + 0.25 * k for k in range(9)]
    if hole_ms > 20:
        ((start, end),) = streams["audio"]["holes"]
        assert start == pytest.approx(2.0, abs=1e-3) and end == pytest.approx(gap[1], abs=1e-3)
        dropped = [1.25, 1.5, 1.75, 2.0]
        assert streams["windows_dropped"] == 4
        assert rows["start_s"].tolist() == [s for s in all_starts if s not in dropped]
    else:
        assert streams["audio"]["holes"] == [] and streams["windows_dropped"] == 0
        assert rows["start_s"].tolist() == all_starts
    kept = ~np.isin(rows["start_s"], [1.25, 1.5, 1.75, 2.0])
    slots = np.round(rows["start_s"][kept] / 0.25).astype(int)
    np.testing.assert_array_equal(rows["audio"][kept, 0], [slot_mel_bin(k) for k in slots])
