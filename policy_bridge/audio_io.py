"""Reading audio prompts: decode, mix to mono, resample to 16 kHz."""

import math
from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError
from policy_bridge.fbank import FRAME_LENGTH, SAMPLE_RATE

SILENCE_RMS = 1e-4  # Below about -80 dBFS a clip carries no usable sound.


def read_wav_16k_mono(path) -> tuple[np.ndarray, list[str]]:
    """(samples,) float32 at 16 kHz, mono, and warnings about the clip (short, silent).

    Other rates are resampled with a polyphase filter (scipy.signal.resample_poly).
    """
    import soundfile
    from scipy.signal import resample_poly

    try:
        audio, rate = soundfile.read(str(path), dtype="float32", always_2d=True)
    except (soundfile.LibsndfileError, RuntimeError, TypeError) as error:
        raise UserInputError(f"{path}: not a readable audio file ({error})") from None
    waveform = audio.mean(axis=1)
    if rate != SAMPLE_RATE:
        divisor = math.gcd(int(rate), SAMPLE_RATE)
        waveform = resample_poly(waveform, SAMPLE_RATE // divisor, int(rate) // divisor)
        waveform = waveform.astype(np.float32)
    warnings = []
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
