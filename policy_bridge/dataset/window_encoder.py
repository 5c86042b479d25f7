"""The torch encoders applied to a video's windows: AST logits and MineCLIP video embeddings.

The frame cache: each tick of the 32 fps timeline that some window uses is decoded and run
through the image encoder once, and every window pools its 16 cached frame embeddings. With
75 % overlap a tick is shared by up to four windows, so the image encoder runs about 8 times
per window (floor sampling) or 4 (stride) instead of 16. ``cache=False`` is the naive
path, for checking and benchmarking: every window re-encodes its own 16 frames.
"""

import contextlib
import dataclasses
import functools

import numpy as np

from policy_bridge.media.video import timeline_frames
from policy_bridge.media.windows import (
    FRAMES_PER_WINDOW,
    WINDOW_SECONDS,
    needed_ticks,
    window_ticks,
)
from policy_bridge.models.ast_model import ast_logits
from policy_bridge.models.fbank import SAMPLE_RATE, ast_features


@dataclasses.dataclass
class EncoderCalls:
    """How often the image encoder ran, per window, for the benchmark and the summary."""

    frames: int = 0
    windows: int = 0

    def per_window(self) -> float:
        return self.frames / max(self.windows, 1)


# What ``autocast`` runs the encoders' matmuls in, by device type: float16 on CUDA (tensor
# cores), bfloat16 on CPU (AMX where the CPU has it; float16 has no fast CPU kernels).
AUTOCAST_DTYPES = {"cuda": "float16", "cpu": "bfloat16"}


def encoder_precision(device: str, autocast: bool) -> str:
    """The name a manifest records for how the rows were computed."""
    return AUTOCAST_DTYPES[str(device).split(":")[0]] if autocast else "float32"


class WindowEncoder:
    """Batched, inference-mode AST and MineCLIP over a video's windows.

    Args:
        video_encoder: a ``MineClipVideoEncoder``.
        ast: an ``ASTForAudioClassification``.
        device: a torch device; ``autocast`` runs the encoders under torch.autocast, in
            float16 on CUDA and bfloat16 on CPU; their outputs are float32 either way.
        batch_size: frames per image-encoder call and windows per AST / pooling call.
    """

    def __init__(self, video_encoder, ast, *, device="cpu", batch_size=64, autocast=False):
        self.video_encoder = video_encoder.to(device).eval()
        self.ast = ast.to(device).eval()
        self.device = device
        self.batch_size = batch_size
        self.autocast = autocast
        self.precision = encoder_precision(device, autocast)
        self.num_frames = int(ast.config.max_length)

    def encoding_context(self):
        import torch

        stack = contextlib.ExitStack()
        stack.enter_context(torch.inference_mode())
        if self.autocast:
            device_type = str(self.device).split(":")[0]
            dtype = getattr(torch, AUTOCAST_DTYPES[device_type])
            stack.enter_context(torch.autocast(device_type, dtype=dtype))
        return stack

    def audio_logits(self, waveform: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """(windows, 527) AST logits of each window's second of 16 kHz audio; ``starts`` are
        seconds from ``waveform[0]``."""
        length = int(WINDOW_SECONDS * SAMPLE_RATE)
        outputs = []
        for begin in range(0, len(starts), self.batch_size):
            features = np.stack(
                [
                    ast_features(waveform[offset : offset + length], self.num_frames)
                    for offset in np.round(starts[begin : begin + self.batch_size] * SAMPLE_RATE)
                    .astype(np.int64)
                    .tolist()
                ]
            )
            with self.encoding_context():
                outputs.append(ast_logits(self.ast, features, self.device))
        return np.concatenate(outputs).astype(np.float32)

    def video_embeddings(
        self,
        path,
        starts: np.ndarray,
        sampling: str,
        calls: EncoderCalls,
        *,
        cache=True,
        resize="linear",
        origin_s=None,
    ) -> np.ndarray:
        """(windows, 512) MineCLIP ``encode_video`` of each window's 16 frames; ``starts`` are
        seconds from ``origin_s`` (default: the container's start)."""
        read_frames = functools.partial(timeline_frames, path, origin_s=origin_s, resize=resize)
        if not cache:
            calls.windows += len(starts)
            return self._naive(read_frames, window_ticks(starts, sampling), calls)
        frames = read_frames(needed_ticks(starts, sampling).tolist())
        return self.embed_frames(frames, starts, sampling, calls)

    def embed_frames(self, frames, starts: np.ndarray, sampling: str, calls: EncoderCalls):
        """``video_embeddings`` of frames decoded elsewhere: ``frames`` yields (tick, frame)
        for ``needed_ticks(starts, sampling)``, in order, as ``timeline_frames`` does."""
        ticks = window_ticks(starts, sampling)
        calls.windows += len(starts)
        needed = np.unique(ticks)
        embeddings = self._encode_ticks(frames, calls)
        return self._pool(embeddings[np.searchsorted(needed, ticks)])

    def _encode_ticks(self, frames, calls: EncoderCalls) -> np.ndarray:
        import torch

        batch, outputs = [], []

        def flush():
            frames = torch.from_numpy(np.stack(batch)).to(self.device)
            with self.encoding_context():
                outputs.append(self.video_encoder.encode_frames(frames).float().cpu().numpy())
            calls.frames += len(batch)
            batch.clear()

        for _, frame in frames:
            batch.append(frame)
            if len(batch) == self.batch_size:
                flush()
        if batch:
            flush()
        return np.concatenate(outputs)

    def _pool(self, frame_embeddings: np.ndarray) -> np.ndarray:
        import torch

        outputs = []
        for begin in range(0, frame_embeddings.shape[0], self.batch_size):
            chunk = torch.from_numpy(frame_embeddings[begin : begin + self.batch_size])
            with self.encoding_context():
                outputs.append(self.video_encoder.pool(chunk.to(self.device)).float().cpu().numpy())
        return np.concatenate(outputs).astype(np.float32)

    def _naive(self, read_frames, ticks: np.ndarray, calls: EncoderCalls) -> np.ndarray:
        """Re-encodes every window's frames, as a per-window pipeline would."""
        import torch

        frames = dict(read_frames(np.unique(ticks).tolist()))
        outputs = []
        for window in ticks:
            clip = torch.from_numpy(np.stack([frames[t] for t in window.tolist()]))[None]
            with self.encoding_context():
                outputs.append(
                    self.video_encoder.encode_video(clip.to(self.device)).float().cpu().numpy()
                )
            calls.frames += FRAMES_PER_WINDOW
        return np.concatenate(outputs).astype(np.float32)
