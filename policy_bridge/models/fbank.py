"""AST input features: Kaldi-compatible log-mel filterbanks (REFERENCE §5), in NumPy.

Matches ``torchaudio.compliance.kaldi.fbank(htk_compat=True, window_type='hanning',
num_mel_bins=128, frame_shift=10, frame_length=25, dither=0, use_energy=False)`` at 16 kHz,
then AST's padding to 1024 frames and normalisation.
"""

import numpy as np

SAMPLE_RATE = 16_000
FRAME_LENGTH = 400  # 25 ms at 16 kHz.
FRAME_SHIFT = 160  # 10 ms at 16 kHz.
FFT_SIZE = 512  # Kaldi rounds the frame up to a power of two.
PREEMPHASIS = 0.97
LOW_FREQUENCY = 20.0  # Kaldi's default lowest mel edge.
LOG_FLOOR = np.finfo(np.float32).eps  # Kaldi floors energies at float epsilon before the log.
AST_MEAN, AST_STD = -4.2677393, 4.5689974  # AudioSet statistics of the AST checkpoint.
AST_FRAMES = 1024


def _mel(frequency):
    return 1127.0 * np.log1p(np.asarray(frequency, np.float64) / 700.0)


def kaldi_mel_banks(num_bins: int, sample_rate: int = SAMPLE_RATE) -> np.ndarray:
    """(num_bins, FFT_SIZE // 2 + 1) triangular filters, triangular in mel space as Kaldi's.

    The Nyquist column is zero, as in Kaldi, which builds FFT_SIZE // 2 columns and pads one.
    """
    low, high = _mel(LOW_FREQUENCY), _mel(sample_rate / 2)
    delta = (high - low) / (num_bins + 1)
    left = low + np.arange(num_bins)[:, None] * delta
    center, right = left + delta, left + 2 * delta
    bin_mels = _mel(np.arange(FFT_SIZE // 2) * sample_rate / FFT_SIZE)[None, :]
    up = (bin_mels - left) / (center - left)
    down = (right - bin_mels) / (right - center)
    banks = np.maximum(0.0, np.minimum(up, down))
    return np.pad(banks, ((0, 0), (0, 1)))


def kaldi_fbank(waveform: np.ndarray, num_mel_bins: int = 128) -> np.ndarray:
    """(samples,) float waveform at 16 kHz in [-1, 1] -> (frames, num_mel_bins) log-mel.

    Frames are 25 ms every 10 ms with Kaldi's snip-edges rule; each frame has its DC offset
    removed, is pre-emphasised (0.97), Hann-windowed (symmetric), zero-padded to 512 and turned
    into a power spectrum. Fewer than 400 samples give zero frames.
    """
    waveform = np.asarray(waveform, np.float64)
    if waveform.shape[0] < FRAME_LENGTH:
        return np.zeros((0, num_mel_bins), np.float32)
    num_frames = 1 + (waveform.shape[0] - FRAME_LENGTH) // FRAME_SHIFT
    starts = np.arange(num_frames)[:, None] * FRAME_SHIFT
    frames = waveform[starts + np.arange(FRAME_LENGTH)[None, :]]
    frames = frames - frames.mean(axis=1, keepdims=True)
    previous = np.concatenate([frames[:, :1], frames[:, :-1]], axis=1)
    frames = frames - PREEMPHASIS * previous
    frames = frames * np.hanning(FRAME_LENGTH)[None, :]
    power = np.abs(np.fft.rfft(frames, n=FFT_SIZE, axis=1)) ** 2
    energies = power @ kaldi_mel_banks(num_mel_bins).T
    return np.log(np.maximum(energies, LOG_FLOOR)).astype(np.float32)


def fbank_input_samples(num_frames: int = AST_FRAMES) -> int:
    """Samples at 16 kHz that make exactly ``num_frames`` frames; later ones are cut off."""
    return (num_frames - 1) * FRAME_SHIFT + FRAME_LENGTH


def ast_features(waveform: np.ndarray, num_frames: int = AST_FRAMES) -> np.ndarray:
    """(samples,) 16 kHz waveform -> (num_frames, 128) normalised AST input.

    As the AST repository's training loader (``_wav2fbank``), which the AudioSet checkpoint was
    trained with: the waveform mean is removed (its inference helper ``make_features`` skips
    this), the fbank is zero-padded or truncated to ``num_frames``, then
    ``(x - mean) / (2 * std)``.
    """
    waveform = np.asarray(waveform, np.float64)
    fbank = kaldi_fbank(waveform - waveform.mean() if waveform.size else waveform)
    fbank = fbank[:num_frames]
    fbank = np.pad(fbank, ((0, num_frames - fbank.shape[0]), (0, 0)))
    return ((fbank - AST_MEAN) / (AST_STD * 2)).astype(np.float32)
