"""Synthetic gameplay-like videos, written with PyAV, for the demo, tests and benches.

They are made so that a decoder's timeline can be checked frame by frame and sample by sample:

* Frame i carries its index in its pixels: the left half's red and green hold i mod 256 and
  the right half's i div 256 (16 levels each), over a fixed blue texture, so that a change of
  resize filter changes the output.
* The audio is a function of time on the container's clock, the same whatever the stream's
  start or holes: by default a tone that steps every 0.25 s slot through mel-spaced pitches
  (``slot_mel_bin``), with a click 50 ms into each slot.
"""

import fractions
from pathlib import Path

import numpy as np

COLOUR_STEP = 16
SLOT_SECONDS = 0.25
CLICK_DELAY_SECONDS = 0.05  # The click sits 50 ms into its slot.
CLICK_SECONDS = 0.002
SLOT_BINS = 30  # Pitches cycle through 30 mel bins, 3 apart.
FIRST_SLOT_BIN = 12
LAYOUT_CHANNELS = {"mono": 1, "stereo": 2, "5.1": 6}


def frame_image(index: int, size: tuple[int, int], texture: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: frame ``index`` of a video whose blue channel is ``texture``."""
    height, width = size
    image = np.empty((height, width, 3), np.uint8)
    low, high = index % 256, index // 256
    half = width // 2
    image[:, :half, 0], image[:, :half, 1] = (low % 16) * COLOUR_STEP, (low // 16) * COLOUR_STEP
    image[:, half:, 0], image[:, half:, 1] = (high % 16) * COLOUR_STEP, (high // 16) * COLOUR_STEP
    image[..., 2] = texture
    return image


def decode_index(rgb: np.ndarray) -> int:
    """The index a frame of ``write_video`` shows, read back from its halves' mean colours
    (away from the seam, so a resize filter's blur does not reach them)."""
    width = rgb.shape[1]
    margin = width // 8

    def digit(region):
        red, green = region[..., 0].mean(), region[..., 1].mean()
        return int(round(red / COLOUR_STEP)) + 16 * int(round(green / COLOUR_STEP))

    low = digit(rgb[:, margin : width // 2 - margin])
    high = digit(rgb[:, width // 2 + margin : width - margin])
    return low + 256 * high


def texture_for(seed: int, size: tuple[int, int]) -> np.ndarray:
    """A fixed high-frequency pattern in 0..127: stripes of two periods plus noise."""
    rng = np.random.default_rng(seed)
    height, width = size
    rows, columns = np.mgrid[0:height, 0:width]
    stripes = 48 * ((columns // 2) % 2) + 32 * ((rows // 3) % 2)
    return (stripes + rng.integers(0, 48, size)).astype(np.uint8)


def slot_mel_bin(slot: int) -> int:
    """The Kaldi mel bin (of 128, 20-8000 Hz) whose centre is slot ``slot``'s pitch."""
    return FIRST_SLOT_BIN + 3 * (slot % SLOT_BINS)


def mel_bin_centre_hz(mel_bin: int, bins: int = 128) -> float:
    low, high = 1127 * np.log1p(20 / 700), 1127 * np.log1p(8000 / 700)
    centre = low + (mel_bin + 1) * (high - low) / (bins + 1)
    return float(700 * np.expm1(centre / 1127))


SLOT_PITCHES_HZ = np.array([mel_bin_centre_hz(slot_mel_bin(slot)) for slot in range(SLOT_BINS)])


def gameplay_audio(times: np.ndarray, tone_hz: float | None = None) -> np.ndarray:
    """The mono signal at ``times`` (s on the container's clock): a constant ``tone_hz``, or
    the stepped tone with a click 50 ms into every slot."""
    if tone_hz is not None:
        return 0.3 * np.sin(2 * np.pi * tone_hz * times)
    slots = np.floor(times / SLOT_SECONDS + 1e-9).astype(np.int64)
    # Phase from the slot's own start, so each slot's tone is the same wherever it is cut.
    local = times - slots * SLOT_SECONDS
    signal = 0.2 * np.sin(2 * np.pi * SLOT_PITCHES_HZ[slots % SLOT_BINS] * local)
    click = (local >= CLICK_DELAY_SECONDS) & (local < CLICK_DELAY_SECONDS + CLICK_SECONDS)
    return np.where(click, 0.9, signal)


def write_video(
    path,
    seconds: float,
    *,
    fps: int = 30,
    frame_times: np.ndarray | None = None,
    audio_seconds: float | None = None,
    audio_start_s: float = 0.0,
    audio_holes: tuple[tuple[float, float], ...] = (),
    sample_rate: int = 44100,
    tone_hz: float | None = None,
    layout: str = "stereo",
    channel_gains: tuple[float, ...] | None = None,
    codec: str = "mpeg4",
    audio_codec: str | None = "aac",
    size: tuple[int, int] = (180, 320),
    seed: int = 0,
    shown: np.ndarray | None = None,
    rotation: int = 0,
) -> Path:
    """A video of ``seconds`` with an audio track of ``audio_seconds`` (default: as long).

    Args:
        fps: the frame rate; ``frame_times`` (seconds, increasing) overrides it with
            variable frame rate timestamps (on a 1/1000 s time base).
        audio_start_s: the audio stream starts this late (on the source-rate sample grid).
        audio_holes: (from_s, to_s) spans whose audio packets are left out.
        layout: ``mono``, ``stereo`` or ``5.1``; ``channel_gains`` scales each channel.
        codec: ``mpeg4``, ``h264`` or ``ffv1`` (lossless RGB); ``audio_codec``: ``aac``,
            ``pcm_s16le`` or None (no audio).
        shown: the index each written frame shows (default: its own), so that one video
            can show another's frames on its own timeline.
        rotation: a display matrix turning the picture this many degrees counterclockwise.
    """
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = size
    texture = texture_for(seed, size)
    # MP4 keeps edit lists in its movie time scale; at the sample rate a late start is exact.
    options = {"movie_timescale": str(sample_rate)} if path.suffix in (".mp4", ".mov") else {}
    with av.open(str(path), "w", options=options) as container:
        video = container.add_stream(codec, rate=fps)
        video.width, video.height = width, height
        video.pix_fmt = "bgr0" if codec == "ffv1" else "yuv420p"
        video.bit_rate = 4_000_000
        if frame_times is not None:
            video.time_base = video.codec_context.time_base = fractions.Fraction(1, 1000)
        if rotation:
            video.set_display_rotation(rotation)
        audio = None
        if audio_codec:
            audio = container.add_stream(audio_codec, rate=sample_rate)
            audio.layout = layout
        count = len(frame_times) if frame_times is not None else round(seconds * fps)
        for index in range(count):
            image = frame_image(index if shown is None else int(shown[index]), size, texture)
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            if frame_times is not None:
                frame.pts = round(frame_times[index] * 1000)
                frame.time_base = video.time_base
            for packet in video.encode(frame):
                container.mux(packet)
        for packet in video.encode():
            container.mux(packet)
        if audio is not None:
            end = audio_seconds if audio_seconds is not None else seconds
            _write_audio(
                container,
                audio,
                (audio_start_s, end),
                audio_holes,
                tone_hz,
                channel_gains or (1.0,) * LAYOUT_CHANNELS[layout],
            )
    return path


def _write_audio(container, stream, span, holes, tone_hz, gains) -> None:
    import av

    rate = stream.codec_context.sample_rate
    layout = stream.layout.name
    first, last = round(span[0] * rate), round(span[1] * rate)
    # The codec's own frame size (AAC: 1024), so PyAV passes each frame's timestamp through;
    # otherwise 10 ms frames, so every timestamp is a whole millisecond (MKV's unit).
    chunk = stream.codec_context.frame_size or rate // 100
    planar = stream.codec_context.name != "pcm_s16le"
    for start in range(first, last, chunk):
        stop = min(start + chunk, last)
        if any(a * rate <= start < b * rate for a, b in holes):
            continue
        mono = gameplay_audio(np.arange(start, stop) / rate, tone_hz)
        channels = np.stack([gain * mono for gain in gains]).astype(np.float32)
        if planar:
            frame = av.AudioFrame.from_ndarray(channels, format="fltp", layout=layout)
        else:
            pcm = np.round(channels.T.reshape(1, -1) * 32767).astype(np.int16)
            frame = av.AudioFrame.from_ndarray(pcm, format="s16", layout=layout)
        frame.sample_rate = rate
        frame.pts = start
        frame.time_base = fractions.Fraction(1, rate)
        for packet in stream.encode(frame):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
