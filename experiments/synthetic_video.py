"""Short synthetic gameplay-like videos, written with PyAV, for the demo, tests and benches.

Frame i shows its own index as a colour (red = 16 * (i mod 16), green = 16 * (i div 16)), so
a decoder's timeline can be checked frame by frame; the audio is a tone plus a little noise,
so resampling can be checked by its frequency.
"""

from pathlib import Path

import numpy as np

COLOUR_STEP = 16


def frame_colour(index: int) -> tuple[int, int]:
    return (index % 16) * COLOUR_STEP, (index // 16) % 16 * COLOUR_STEP


def decode_index(rgb: np.ndarray) -> int:
    """The index a frame of ``write_video`` shows, read back from its mean colour."""
    red, green = rgb[..., 0].mean(), rgb[..., 1].mean()
    return int(round(red / COLOUR_STEP)) + 16 * int(round(green / COLOUR_STEP))


def write_video(
    path,
    seconds: float,
    *,
    fps: int = 30,
    audio_seconds: float | None = None,
    sample_rate: int = 44100,
    tone_hz: float = 1000.0,
    codec: str = "mpeg4",
    audio_codec: str | None = "aac",
    size: tuple[int, int] = (180, 320),
    seed: int = 0,
) -> Path:
    """An MPEG-4 (or H.264) video of ``seconds`` at ``fps`` with a stereo audio track
    (AAC or PCM) of ``audio_seconds`` (default: as long); ``audio_codec=None`` writes none."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    height, width = size
    with av.open(str(path), "w") as container:
        video = container.add_stream(codec, rate=fps)
        video.width, video.height, video.pix_fmt = width, height, "yuv420p"
        video.bit_rate = 4_000_000
        audio = None
        if audio_codec:
            audio = container.add_stream(audio_codec, rate=sample_rate)
            audio.layout = "stereo"
        for index in range(round(seconds * fps)):
            image = np.zeros((height, width, 3), np.uint8)
            image[..., 0], image[..., 1] = frame_colour(index)
            image[..., 2] = rng.integers(0, 64)  # A little per-frame variety for the encoders.
            for packet in video.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in video.encode():
            container.mux(packet)
        if audio is not None:
            _write_audio(container, audio, audio_seconds or seconds, sample_rate, tone_hz, rng)
    return path


def _write_audio(container, stream, seconds, sample_rate, tone_hz, rng) -> None:
    import av

    total = round(seconds * sample_rate)
    time = np.arange(total) / sample_rate
    mono = 0.3 * np.sin(2 * np.pi * tone_hz * time) + rng.normal(0, 0.01, total)
    stereo = np.stack([mono, mono]).astype(np.float32)
    planar = stream.codec_context.name != "pcm_s16le"
    for start in range(0, total, 1024):
        chunk = np.ascontiguousarray(stereo[:, start : start + 1024])
        if planar:
            frame = av.AudioFrame.from_ndarray(chunk, format="fltp", layout="stereo")
        else:
            pcm = (chunk.T.reshape(1, -1) * 32767).astype(np.int16)
            frame = av.AudioFrame.from_ndarray(pcm, format="s16", layout="stereo")
        frame.sample_rate = sample_rate
        for packet in stream.encode(frame):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
