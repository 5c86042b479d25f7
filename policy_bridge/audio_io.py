"""Reading audio prompts: decode, mix to mono, resample to 16 kHz."""

import math
from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError
from policy_bridge.fbank import FRAME_LENGTH, SAMPLE_RATE

SILENCE_RMS = 1e-4  # Below about -80 dBFS a clip carries no usable sound.
RESAMPLE_MARGIN = 1600  # 0.1 s read past a cut, so its last samples resample cleanly.


def read_wav_16k_mono(path, max_samples: int | None = None) -> tuple[np.ndarray, list[str]]:
    """(samples,) float32 at 16 kHz, mono, and warnings about the clip (short, silent, cut).

    Other rates are resampled with a polyphase filter (scipy.signal.resample_poly). With
    ``max_samples`` (the encoder's input length at 16 kHz), only that much of a longer file
    is read, and a warning says the clip was cut. Non-finite samples are an error.
    """
    import soundfile
    from scipy.signal import resample_poly

    try:
        info = soundfile.info(str(path))
        rate = int(info.samplerate)
        frames = -1
        if max_samples is not None:
            # A little past the cut, so the resampling filter sees real samples at the end.
            frames = math.ceil((max_samples + RESAMPLE_MARGIN) * rate / SAMPLE_RATE)
        audio, rate = soundfile.read(str(path), frames=frames, dtype="float32", always_2d=True)
    except (soundfile.LibsndfileError, RuntimeError, TypeError) as error:
        raise UserInputError(f"{path}: not a readable audio file ({error})") from None
    bad = int(np.sum(~np.isfinite(audio)))
    if bad:
        raise UserInputError(f"{path}: {bad} audio samples are NaN or Inf")
    waveform = audio.mean(axis=1)
    if rate != SAMPLE_RATE:
        divisor = math.gcd(int(rate), SAMPLE_RATE)
        waveform = resample_poly(waveform, SAMPLE_RATE // divisor, int(rate) // divisor)
        waveform = waveform.astype(np.float32)
    warnings = []
    total_seconds = info.frames / rate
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
