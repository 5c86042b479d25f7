"""A window as a clip the page plays without a server or a script: its second of frames at
32 fps and its second of audio, in a WebM (VP8 video, Opus audio), which every browser's
plain ``<video>`` element plays from disk."""

import numpy as np

from jaxclip.fileio import atomic_path
from policy_bridge.media.windows import TIMELINE_FPS
from policy_bridge.models.fbank import SAMPLE_RATE

CLIP_SUFFIX = ".webm"
# VP8 at these settings keeps a 256x160 second near 40-100 kB and encodes in milliseconds.
VIDEO_OPTIONS = {"deadline": "realtime", "cpu-used": "8", "crf": "10", "b": "600k"}
AUDIO_BIT_RATE = 32_000


def write_clip(path, frames: list[np.ndarray], audio: np.ndarray | None) -> None:
    """Writes ``frames`` ((H, W, 3) uint8 RGB, shown at 32 fps) and ``audio`` ((samples,)
    float32, 16 kHz mono; None: a clip without sound) to ``path``, atomically."""
    import av

    height, width = frames[0].shape[:2]
    with atomic_path(path, suffix=CLIP_SUFFIX) as tmp:
        with av.open(str(tmp), "w", format="webm") as container:
            video = container.add_stream("libvpx", rate=TIMELINE_FPS, options=VIDEO_OPTIONS)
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
                samples = np.clip(audio, -1.0, 1.0).astype(np.float32)[None, :]
                chunk = av.AudioFrame.from_ndarray(samples, format="flt", layout="mono")
                chunk.sample_rate, chunk.pts = SAMPLE_RATE, 0
                container.mux(sound.encode(chunk))
                container.mux(sound.encode())
