"""Labelled test doubles for MineCLIP and AST that report what they were shown.

They stand in for the real encoders inside ``WindowEncoder``, so a dataset row says which
source frames its video came from and which moment its audio came from:

* ``FrameIndexVideoEncoder``: a frame's embedding holds the index that ``write_video`` drew
  into its pixels; a window's embedding holds its 16 frames' indices in columns 0-15.
* ``ToneReportingAST``: from the AST features of a window it reports the mel bin of the
  loudest pitch over the first 0.2 s (column 0: which 0.25 s slot of the stepped tone), the
  frame of those with the most energy (column 1: where the slot's click fell) and the mean log-mel
  energy (column 2: the level).
"""

import types

import numpy as np
import torch

from experiments.synthetic_video import decode_index
from policy_bridge.models.fbank import AST_MEAN, AST_STD

STUB_AST_FRAMES = 98  # One second of 16 kHz audio in 25 ms frames every 10 ms.
TONE_FRAMES = 20  # The first 0.2 s of a window lie inside its first 0.25 s slot.


class FrameIndexVideoEncoder(torch.nn.Module):
    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        indices = [decode_index(frame.numpy()) for frame in frames]
        embeddings = torch.zeros(len(indices), 512)
        embeddings[:, 0] = torch.tensor(indices, dtype=torch.float32)
        return embeddings

    def pool(self, frame_embeddings: torch.Tensor) -> torch.Tensor:
        pooled = torch.zeros(frame_embeddings.shape[0], 512)
        pooled[:, : frame_embeddings.shape[1]] = frame_embeddings[:, :, 0]
        return pooled

    def encode_video(self, frames: torch.Tensor) -> torch.Tensor:
        return self.pool(self.encode_frames(frames.flatten(0, 1)).unflatten(0, frames.shape[:2]))


class ToneReportingAST(torch.nn.Module):
    config = types.SimpleNamespace(max_length=STUB_AST_FRAMES)

    def forward(self, input_values: torch.Tensor):
        log_mel = input_values.double() * (2 * AST_STD) + AST_MEAN
        energy = torch.exp(log_mel)
        logits = torch.zeros(input_values.shape[0], 527)
        logits[:, 0] = energy[:, :TONE_FRAMES].mean(dim=1).argmax(dim=1).float()
        logits[:, 1] = energy[:, :TONE_FRAMES].sum(dim=2).argmax(dim=1).float()
        logits[:, 2] = log_mel.mean(dim=(1, 2)).float()
        return types.SimpleNamespace(logits=logits)


def reported_frames(rows) -> np.ndarray:
    """(windows, 16) source-frame indices a stub-built shard's video rows report."""
    return np.rint(rows["video"][:, :16]).astype(np.int64)
