"""A window as a clip the page plays without a server or a script: its 16 frames over its
second (16 fps) and its second of audio, in a WebM (VP8 video, Opus audio), which every
browser's plain ``<video>`` element plays from disk."""

import numpy as np

from jaxclip.fileio import atomic_path
from policy_bridge.media.windows import FRAMES_PER_WINDOW, WINDOW_SECONDS
from policy_bridge.models.fbank import SAMPLE_RATE

CLIP_SUFFIX = ".webm"
# VP8's fastest real-time settings: a report draws hundreds of clips, and at 300 kbit/s a
# 256x160 second stays clear. No look-ahead frames: a one-second clip has nothing to gain.
VIDEO_OPTIONS = {
    "deadline": "realtime",
    "cpu-used": "16",
    "b": "300k",
    "lag-in-frames": "0",
    "auto-alt-ref": "0",
}
CLIP_FPS = round(FRAMES_PER_WINDOW / WINDOW_SECONDS)
AUDIO_BIT_RATE = 32_000


def write_clip(path, frames: list[np.ndarray], audio: np.ndarray | None) -> None:
    """Writes ``frames`` ((H, W, 3) uint8 RGB, shown at ``CLIP_FPS``) and ``audio`` ((samples,)
    float32, 16 kHz mono; None: a clip without sound) to ``path``, atomically."""
    import av

    height, width = frames[0].shape[:2]
    # The container's format follows the file's suffix, the temporary file's too.
    with atomic_path(path, suffix=CLIP_SUFFIX) as tmp:
        with av.open(str(tmp), "w") as container:
            video = container.add_stream("libvpx", rate=CLIP_FPS, options=VIDEO_OPTIONS)
            video.width, video.height, video.pix_fmt = width, height, "yuv420p"
            sound = None
            if audio is not None:
                sound = container.add_stream("libopus", rate=SAMPLE_RATE, layout="mono")
                sound.bit_rate = AUDIO_BIT_RATE
            for number, frame in enumerate(frames):
                picture = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
                picture.pts = number
                container.mux(video.encode(picture))
            container.mux(video.encode())
            if sound is not None:
                # Opus takes 16-bit samples: the conversion saturates a louder second at full
                # scale (it does not wrap).
                samples = audio.astype(np.float32)[None, :]
                chunk = av.AudioFrame.from_ndarray(samples, format="flt", layout="mono")
                chunk.sample_rate, chunk.pts = SAMPLE_RATE, 0
                container.mux(sound.encode(chunk))
                container.mux(sound.encode())
