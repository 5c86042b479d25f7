"""Audio from any container, for the dataset and the prompts alike: 16 kHz mono float32.

One path for both, so training audio and prompt audio match: PyAV decodes the stream
(ffmpeg's demuxers trim encoder priming and apply edit lists), each frame is placed at its own
presentation time on the container's clock, the channels are averaged, and PyAV's resampler
(ffmpeg's swresample, as the original's ``ffmpeg -ar 16000``) converts the rate.

Mono is the plain mean of every channel, LFE included: 0.5·(L+R) for stereo, as ``ffmpeg -ac
1`` gives, and (FL+FR+FC+LFE+BL+BR)/6 for 5.1, which is not ``ffmpeg -ac 1``'s downmix (that
weights the centre and surrounds by 1/√2 and drops LFE). Gameplay audio is stereo, and the
prompts take the same path, so training and prompt audio are reduced alike whatever the
layout. Gaps between frames are filled with
silence; those longer than ``HOLE_SECONDS`` are reported as holes.
"""

import contextlib
import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError
from policy_bridge.media.timeline import HOLE_SECONDS, MediaError, StreamSpan, container_origin
from policy_bridge.models.fbank import FRAME_LENGTH, SAMPLE_RATE

SILENCE_RMS = 1e-4  # Below about -80 dBFS a clip carries no usable sound.
RESAMPLE_CHUNK = 1 << 16  # Source samples handed to the resampler at a time.
RESAMPLE_MARGIN_SECONDS = 0.1
INTEGER_SCALE = {"u8": 128.0, "s16": 32768.0, "s32": 2147483648.0, "s64": 2.0**63}


class NonFiniteAudioError(MediaError):
    """Samples that are NaN or Inf: readable, but nothing to train on or encode."""


@dataclasses.dataclass(frozen=True)
class AudioTrack:
    """A decoded audio stream: ``waveform[0]`` is at ``origin_s`` on the container's clock
    (silence before the stream's own start), and ``span`` says where it has data."""

    waveform: np.ndarray  # (samples,) float32, 16 kHz mono.
    origin_s: float
    span: StreamSpan  # Seconds from origin_s.
    layout: str
    channels: int
    source_rate: int

    def record(self) -> dict:
        return {
            **self.span.record(),
            "layout": self.layout,
            "channels": self.channels,
            "sample_rate": self.source_rate,
        }


def layout_name(layout) -> str:
    """A PyAV channel layout's name. A stream that stores no channel order (PCM in MKV,
    named "6 channels") is named by ffmpeg's default layout for its channel count ("5.1"),
    which is how ffmpeg plays it."""
    import av

    count = len(layout.channels)
    if layout.name == f"{count} channels":
        with contextlib.suppress(ValueError):  # ffmpeg has no default layout for the count.
            return av.AudioLayout(f"{count}c").name
    return layout.name


def frame_channel_mean(frame) -> np.ndarray:
    """(samples,) float32 channel mean of one PyAV audio frame, integers scaled to [-1, 1)."""
    data = frame.to_ndarray()
    channels = len(frame.layout.channels)
    name = frame.format.name.removesuffix("p")  # Planar or packed, the same samples.
    if not frame.format.is_planar:
        data = data.reshape(-1, channels).T
    data = data.astype(np.float64)
    if name == "u8":
        data = data - 128.0
    if name in INTEGER_SCALE:
        data = data / INTEGER_SCALE[name]
    return data.mean(axis=0).astype(np.float32)


class _Resampler:
    """Source-rate mono pieces in, 16 kHz mono out, through one swresample context."""

    def __init__(self, rate: int):
        import av

        self.rate = rate
        self.outputs = []
        self.resampler = None
        if rate != SAMPLE_RATE:  # Its format and layout stay the input's: flt, mono.
            self.resampler = av.AudioResampler(rate=SAMPLE_RATE)

    def push(self, samples: np.ndarray) -> None:
        import av

        if self.resampler is None:
            self.outputs.append(samples)
            return
        for begin in range(0, samples.shape[0], RESAMPLE_CHUNK):
            chunk = np.ascontiguousarray(samples[None, begin : begin + RESAMPLE_CHUNK])
            frame = av.AudioFrame.from_ndarray(chunk, format="flt", layout="mono")
            frame.sample_rate = self.rate
            self._collect(self.resampler.resample(frame))

    def finish(self) -> np.ndarray:
        if self.resampler is not None:
            self._collect(self.resampler.resample(None))
        if not self.outputs:
            return np.zeros(0, np.float32)
        return np.concatenate(self.outputs).astype(np.float32, copy=False)

    def _collect(self, frames) -> None:
        self.outputs.extend(frame.to_ndarray().reshape(-1) for frame in frames)


def decode_audio(
    path, stream_index: int = 0, *, from_container_start: bool = True, max_seconds=None
) -> AudioTrack:
    """Decodes audio stream ``stream_index`` of ``path`` to 16 kHz mono on the container's
    clock (``from_container_start``) or from the stream's own first sample (prompts); with
    ``max_seconds``, decoding stops a little past that much audio.

    Raises:
        MediaError: no such stream, no samples, non-finite samples or an unreadable file.
    """
    import av

    try:
        with av.open(str(path)) as container:
            streams = container.streams.audio
            if not streams:
                raise MediaError("no audio stream")
            if stream_index >= len(streams):
                raise MediaError(
                    f"no audio stream {stream_index} (it has {len(streams)}: 0-{len(streams) - 1})"
                )
            stream = streams[stream_index]
            origin = container_origin(container) if from_container_start else None
            return _decode_stream(container, stream, origin, max_seconds)
    except MediaError:
        raise
    except (av.FFmpegError, OSError, ValueError, IndexError) as error:
        raise MediaError(f"unreadable or corrupt audio ({error})") from None


@dataclasses.dataclass(frozen=True)
class Placement:
    """Where one decoded frame goes on its stream's line of samples, counted from the origin."""

    trim: int  # Samples cut from the frame's front: before the origin, or over earlier ones.
    silence: int  # Samples of silence before it: the stream's late start, or a gap.
    hole: tuple[int, int] | None = None  # A gap longer than HOLE_SECONDS, (from, to).


def place_frame(position: int | None, stamp: int, rate: int, tolerance: int) -> Placement:
    """Places a frame whose first sample belongs at sample ``stamp`` after ``position``
    samples are placed (None before the first frame). A frame within ``tolerance`` of where
    the previous ended continues it; one that starts later leaves a gap of silence; one that
    starts earlier overlaps, and the earlier samples stand."""
    if position is None:
        return Placement(trim=max(-stamp, 0), silence=max(stamp, 0))
    if stamp - position > tolerance:
        long = (stamp - position) / rate > HOLE_SECONDS
        return Placement(0, stamp - position, (position, stamp) if long else None)
    if position - stamp > tolerance:
        return Placement(position - stamp, 0)
    return Placement(0, 0)


def jitter_tolerance(time_base, rate: int) -> int:
    """Samples by which a frame may start off where the previous one ended and still continue
    it: timestamps are only as fine as the stream's time base (MKV: 1 ms), so one tick of it,
    and a sample for the rounding."""
    tick = float(time_base) * rate if time_base else 0.0
    return math.ceil(tick) + 1


def _decode_stream(container, stream, origin, max_seconds) -> AudioTrack:
    rate = int(stream.codec_context.sample_rate)
    tolerance = jitter_tolerance(stream.time_base, rate)
    resampler = _Resampler(rate)
    position = None  # Source samples placed so far, from the origin.
    first, holes, layout, channels = None, [], None, 0
    bad = 0
    # Past a cut, RESAMPLE_MARGIN_SECONDS more, so the resampler's filter sees real samples.
    limit = math.inf if max_seconds is None else (max_seconds + RESAMPLE_MARGIN_SECONDS) * rate
    for frame in container.decode(stream):
        if position is not None and position - first >= limit:
            break
        samples = frame_channel_mean(frame)
        bad += int(np.sum(~np.isfinite(samples)))
        if layout is None:
            layout, channels = layout_name(frame.layout), len(frame.layout.channels)
            if origin is None:
                origin = float(frame.time) if frame.time is not None else 0.0
        stamp = position or 0
        if frame.time is not None:
            stamp = round((float(frame.time) - origin) * rate)
        placement = place_frame(position, stamp, rate, tolerance)
        if placement.hole:
            holes.append((placement.hole[0] / rate, placement.hole[1] / rate))
        if placement.silence:
            resampler.push(np.zeros(placement.silence, np.float32))
        position = (position or 0) + placement.silence
        if first is None:
            first = position
        samples = samples[placement.trim :]
        resampler.push(samples)
        position += samples.shape[0]
    if position is None or position == first:
        raise MediaError("the audio stream holds no samples")
    if bad:
        raise NonFiniteAudioError(f"{bad} audio samples are NaN or Inf")
    waveform = resampler.finish()
    span = StreamSpan(first / rate, position / rate, tuple(holes))
    return AudioTrack(waveform, origin, span, layout, channels, rate)


def read_wav_16k_mono(path, max_samples: int | None = None) -> tuple[np.ndarray, list[str]]:
    """(samples,) float32 at 16 kHz, mono, and warnings about the clip (short, silent, cut).

    The same decoding as the dataset's audio (``decode_audio``), from the clip's first sample.
    With ``max_samples`` (the encoder's input length at 16 kHz), only that much of a longer
    clip is kept, and a warning says the clip was cut. Non-finite samples are an error.
    """
    cut = None if max_samples is None else max_samples / SAMPLE_RATE
    try:
        track = decode_audio(path, from_container_start=False, max_seconds=cut)
    except NonFiniteAudioError as error:
        raise UserInputError(f"{path}: {error}") from None
    except MediaError as error:
        raise UserInputError(f"{path}: not a readable audio file ({error})") from None
    waveform = track.waveform
    warnings = []
    total_seconds = _stream_seconds(path, waveform.shape[0] / SAMPLE_RATE)
    if max_samples is not None and waveform.shape[0] > max_samples:
        waveform = waveform[:max_samples]
        warnings.append(
            f"{path}: {total_seconds:.1f} s long; only its first {max_samples / SAMPLE_RATE:.2f} s "
            "are used, the length of the AST's input"
        )
    seconds = waveform.shape[0] / SAMPLE_RATE
    if waveform.shape[0] < FRAME_LENGTH:
        warnings.append(
            f"{path}: only {seconds * 1000:.0f} ms, shorter than one 25 ms frame; "
            "the goal comes from silence"
        )
    elif seconds < 0.5:
        warnings.append(f"{path}: only {seconds:.2f} s long; AST pads it with silence")
    if waveform.size and float(np.sqrt(np.mean(np.square(waveform)))) < SILENCE_RMS:
        warnings.append(f"{path}: the clip is silent")
    return waveform, warnings


def _stream_seconds(path, decoded_seconds: float) -> float:
    """The first audio stream's length from the container's header, or what was decoded."""
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.audio[0]
            if stream.duration is not None:
                return max(float(stream.duration * stream.time_base), decoded_seconds)
            if container.duration is not None:
                return max(container.duration / 1_000_000, decoded_seconds)
    except (av.FFmpegError, OSError, IndexError):
        pass
    return decoded_seconds


def collect_wavs(paths) -> list[tuple[Path, str]]:
    """Files and directories -> (wav path, task) pairs; a directory is searched recursively,
    laid out like the original's ``audio_prompts/<task>/*.wav``; the task is the folder name."""
    found = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            wavs = sorted(p for p in path.rglob("*") if p.suffix.lower() == ".wav")
            if not wavs:
                raise UserInputError(f"{path}: no .wav files in this directory")
            found.extend((wav, wav.parent.name) for wav in wavs)
        elif path.is_file():
            found.append((path, path.parent.name))
        else:
            raise UserInputError(f"{path}: file not found")
    return found
