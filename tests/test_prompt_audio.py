"""Reading a prompt: its samples, every warning it can earn (cut, shorter than a frame, short,
silent), its refusals, and finding prompts in folders. The wavs are written here, so every
expected length and line is worked out from how they were written."""

import numpy as np
import pytest
import soundfile

from jaxclip.errors import UserInputError
from policy_bridge.media.audio_io import collect_wavs, read_wav_16k_mono

RATE = 16000


def wav(path, samples, rate=RATE, subtype="PCM_16"):
    soundfile.write(path, np.asarray(samples, np.float64), rate, subtype=subtype)
    return path


def tone(seconds, rate=RATE, level=0.5):
    return level * np.sin(2 * np.pi * 440 * np.arange(round(seconds * rate)) / rate)


def test_a_plain_clip_reads_whole_without_warnings(tmp_path):
    path = wav(tmp_path / "a.wav", tone(1.0))
    samples, warnings = read_wav_16k_mono(path)
    assert samples.shape == (16000,) and samples.dtype == np.float32
    np.testing.assert_allclose(samples, tone(1.0), atol=1 / 32768)
    assert warnings == []


def test_a_long_clip_is_cut_to_the_encoders_input_and_says_so(tmp_path):
    path = wav(tmp_path / "long.wav", tone(3.0))
    samples, warnings = read_wav_16k_mono(path, max_samples=16000)
    assert samples.shape == (16000,)
    assert warnings == [
        f"{path}: 3.0 s long; only its first 1.00 s are used, the length of the AST's input"
    ]
    samples, warnings = read_wav_16k_mono(path, max_samples=48000)  # Exactly its length.
    assert samples.shape == (48000,) and warnings == []


@pytest.mark.parametrize(
    ("samples", "expected"),
    [
        (200, "only 12 ms, shorter than one 25 ms frame; the goal comes from silence"),
        (399, "only 25 ms, shorter than one 25 ms frame; the goal comes from silence"),
        (400, "only 0.03 s long; AST pads it with silence"),  # One whole 25 ms frame.
        (7999, "only 0.50 s long; AST pads it with silence"),  # 0.4999 s.
        (8000, None),  # Half a second.
    ],
)
def test_short_clips_are_warned_of(tmp_path, samples, expected):
    path = wav(tmp_path / "short.wav", tone(1.0)[:samples])
    decoded, warnings = read_wav_16k_mono(path)
    assert decoded.shape == (samples,)
    assert warnings == ([f"{path}: {expected}"] if expected else [])


def test_a_silent_clip_is_warned_of(tmp_path):
    quiet = wav(tmp_path / "quiet.wav", tone(1.0, level=2e-4), subtype="FLOAT")  # -77 dBFS.
    assert read_wav_16k_mono(quiet)[1] == []
    silent = wav(tmp_path / "silent.wav", tone(1.0, level=1e-4), subtype="FLOAT")  # RMS 7e-5.
    assert read_wav_16k_mono(silent)[1] == [f"{silent}: the clip is silent"]


def test_unreadable_and_non_finite_clips_are_one_line_errors(tmp_path):
    broken = tmp_path / "broken.wav"
    broken.write_bytes(b"RIFF....not a wav at all")
    with pytest.raises(UserInputError, match=r"broken.wav: not a readable audio file \("):
        read_wav_16k_mono(broken)
    samples = tone(0.5)
    samples[100:103] = np.nan
    nan = wav(tmp_path / "nan.wav", samples, subtype="FLOAT")
    with pytest.raises(UserInputError) as refused:
        read_wav_16k_mono(nan)
    assert str(refused.value) == f"{nan}: 3 audio samples are NaN or Inf"


def test_collect_wavs_finds_prompts_by_task_folder(tmp_path):
    root = tmp_path / "prompts"
    for task, name in (("dig", "b.wav"), ("dig", "a.WAV"), ("swim", "c.wav")):
        (root / task).mkdir(parents=True, exist_ok=True)
        (root / task / name).write_bytes(b"x")
    (root / "swim" / "notes.txt").write_text("not a prompt")
    lone = tmp_path / "elsewhere" / "z.wav"
    lone.parent.mkdir()
    lone.write_bytes(b"x")
    assert collect_wavs([root, lone]) == [
        (root / "dig" / "a.WAV", "dig"),
        (root / "dig" / "b.wav", "dig"),
        (root / "swim" / "c.wav", "swim"),
        (lone, "elsewhere"),
    ]
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserInputError, match="empty: no .wav files in this directory"):
        collect_wavs([tmp_path / "empty"])
    with pytest.raises(UserInputError, match="nowhere.wav: file not found"):
        collect_wavs([tmp_path / "nowhere.wav"])


def test_a_prompt_is_read_from_its_own_first_sample_and_only_as_far_as_needed(
    tmp_path, monkeypatch
):
    """A prompt cut from a recording whose audio starts 0.5 s into the container: no 0.5 s
    of silence before it (the dataset's windows keep the container's clock; a prompt is a
    clip of its own). MKV keeps no per-stream duration: the length is the container's."""
    from experiments.synthetic_video import write_video
    from policy_bridge.media import audio_io

    path = write_video(
        tmp_path / "clip.mkv", 3.0, audio_start_s=0.5, tone_hz=440.0, audio_codec="pcm_s16le"
    )
    samples, warnings = read_wav_16k_mono(path)
    assert samples.shape == (40000,)  # 2.5 s: from 0.5 s to 3 s, none of the lead.
    assert np.sqrt(np.mean(np.square(samples[:1600]))) > 0.1  # Its first 0.1 s is the tone.
    samples, warnings = read_wav_16k_mono(path, max_samples=16000)
    assert warnings == [
        f"{path}: 3.0 s long; only its first 1.00 s are used, the length of the AST's input"
    ]
    asked = []
    real_decode = audio_io.decode_audio

    def recording_decode(*args, **kwargs):
        asked.append(kwargs)
        return real_decode(*args, **kwargs)

    monkeypatch.setattr(audio_io, "decode_audio", recording_decode)
    read_wav_16k_mono(path, max_samples=16000)
    read_wav_16k_mono(path)
    assert asked == [
        {"from_container_start": False, "max_seconds": 1.0},  # Decoding stops near 1 s.
        {"from_container_start": False, "max_seconds": None},
    ]


def frame(values, fmt, layout="stereo"):
    import av

    return av.AudioFrame.from_ndarray(np.asarray(values), format=fmt, layout=layout)


@pytest.mark.parametrize(
    ("values", "fmt", "expected"),
    [
        # Planar: one row a channel. (16384 + 0) / 2 / 32768 = 0.25; (-16384 + 8192) / 2 ...
        (np.array([[16384, -16384], [0, 8192]], np.int16), "s16p", [0.25, -0.125]),
        # Packed: L R L R in one row.
        (np.array([[16384, 0, -16384, 8192]], np.int16), "s16", [0.25, -0.125]),
        (np.array([[2**30, 0], [2**30, -(2**31)]], np.int32), "s32p", [0.5, -0.5]),
        (np.array([[192, 64], [128, 128]], np.uint8), "u8p", [0.25, -0.25]),  # 128 is zero.
        (np.array([[0.5, -1.0], [0.25, 0.5]], np.float32), "fltp", [0.375, -0.25]),
    ],
)
def test_the_channel_mean_of_each_sample_format(values, fmt, expected):
    from policy_bridge.media.audio_io import frame_channel_mean

    mean = frame_channel_mean(frame(values, fmt))
    assert mean.dtype == np.float32
    np.testing.assert_allclose(mean, expected, rtol=0, atol=1e-7)


def test_a_channel_count_without_a_default_layout_keeps_its_count_name():
    import av

    from policy_bridge.media.audio_io import layout_name

    assert layout_name(av.AudioLayout("24C")) == "22.2"  # ffmpeg's default for 24.
    assert layout_name(av.AudioLayout("17C")) == "17 channels"  # ffmpeg has none for 17.
