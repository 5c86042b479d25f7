"""``steve-audio bench dataset``: the frame cache against re-encoding every window's frames.

On a synthetic 30 fps video (``--seconds``, default 60) with random-init encoders in the
official layouts (``--size small`` by default; ``full`` is the real ViT-B/16 and AST, slow on a
CPU), it prints the image-encoder calls per window of the naive path (16: every window
encodes its own frames, as a per-window pipeline does; STEVE-1's stride-1 windows encode each
frame 16 times) and of ours, for both frame samplings (floor and stride), and windows/s for
the video side and for the whole pipeline (AST included).
"""

import tempfile
import time
from pathlib import Path

from experiments.synthetic_video import write_video


def run_bench_dataset(args) -> int:
    from policy_bridge.dataset.build import BuildSettings, video_rows
    from policy_bridge.dataset.encoders import write_random_encoders
    from policy_bridge.dataset.window_encoder import EncoderCalls, WindowEncoder
    from policy_bridge.media.windows import FRAME_SAMPLINGS, window_starts
    from policy_bridge.models.ast_model import load_ast
    from policy_bridge.models.mineclip_checkpoint import load_mineclip

    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        video = write_video(scratch / "gameplay.mp4", args.seconds)
        paths = write_random_encoders(scratch / "encoders", args.size)
        encoder = WindowEncoder(load_mineclip(paths["mineclip"]), load_ast(paths["ast"]))
        starts = window_starts(args.seconds, 0.0, 0.75)
        print(
            f"bench dataset: {args.seconds:g} s video, {starts.size} windows, {args.size} encoders"
        )
        print(f"  {'sampling':<9} {'path':<6} {'calls/window':>12} {'video windows/s':>16}")
        for sampling in FRAME_SAMPLINGS:
            for name, cache in (("naive", False), ("cached", True)):
                calls = EncoderCalls()
                started = time.perf_counter()
                encoder.video_embeddings(video, starts, sampling, calls, cache=cache)
                rate = starts.size / (time.perf_counter() - started)
                print(f"  {sampling:<9} {name:<6} {calls.per_window():>12.3f} {rate:>16.1f}")
        calls = EncoderCalls()
        started = time.perf_counter()
        rows, _ = video_rows(encoder, video, 0, None, BuildSettings(skip_seconds=0.0), calls)
        seconds = time.perf_counter() - started
        rate = rows["audio"].shape[0] / seconds
        print(f"  whole pipeline (decode, AST, cached MineCLIP): {rate:.1f} windows/s")
    return 0
