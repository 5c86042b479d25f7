"""The stages of ``build-dataset`` one at a time, on a sample of a video, for the bench.

Each stage is a function of no arguments over inputs cut from the video beforehand, and the
number of windows its work stands for: the image encoder's frames count for frames / (calls
per window) windows, so that adding up the stages' seconds per window gives the pipeline.
"""

import numpy as np

from policy_bridge.dataset.decode import prepare_video, video_frames
from policy_bridge.media.windows import FRAMES_PER_WINDOW, WINDOW_SECONDS
from policy_bridge.models.ast_model import ast_logits
from policy_bridge.models.fbank import SAMPLE_RATE, ast_features

TEMPORAL_WIDTH = 512  # MineCLIP's frame embeddings, what the pooling reads.


def builder_stages(video, encoder, settings, samples: dict, frames_per_window: float):
    """[(stage, function, windows it stands for)]: decode, image encoder, pooling, fbank,
    AST; ``samples`` holds how many frames, windows and AST windows each times."""
    import torch

    prepared = prepare_video(video, settings)
    frames = np.stack([frame for _, frame in video_frames(video, prepared, settings)])
    frames = frames[: samples["frames"]]
    length = int(WINDOW_SECONDS * SAMPLE_RATE)
    offsets = np.round(prepared.starts * SAMPLE_RATE).astype(np.int64)[: samples["windows"]]
    clips = [prepared.waveform[offset : offset + length] for offset in offsets.tolist()]
    rng = np.random.default_rng(0)
    shape = (samples["windows"], FRAMES_PER_WINDOW, TEMPORAL_WIDTH)
    frame_embeddings = rng.standard_normal(shape).astype(np.float32)

    def decode():
        again = prepare_video(video, settings)
        return sum(1 for _ in video_frames(video, again, settings))

    def image():
        with encoder.encoding_context():
            tensor = torch.from_numpy(frames).to(encoder.device)
            return encoder.video_encoder.encode_frames(tensor).float().cpu().numpy()

    def pool():
        with encoder.encoding_context():
            tensor = torch.from_numpy(frame_embeddings).to(encoder.device)
            return encoder.video_encoder.pool(tensor).float().cpu().numpy()

    def fbank():
        return np.stack([ast_features(clip, encoder.num_frames) for clip in clips])

    features = fbank()[: samples["ast"]]

    def ast():
        with encoder.encoding_context():
            return ast_logits(encoder.ast, features, encoder.device)

    return [
        ("decode", decode, prepared.starts.size),
        ("image encoder", image, len(frames) / frames_per_window),
        ("pooling", pool, len(frame_embeddings)),
        ("fbank", fbank, len(clips)),
        ("AST", ast, len(features)),
    ]
