"""``steve-audio bench dataset``: what building the paper's dataset costs, stage by stage.

On a synthetic 30 fps video (``--seconds``) with random-init encoders in the official layouts
(``--size small`` by default; ``full`` is the real ViT-B/16 and AST), it prints:

* the frame cache: image-encoder calls per window, naive (every window encodes its own 16
  frames) against cached, for both frame samplings;
* each stage's windows/s (decode, image encoder, temporal pooling, fbank, AST) in float32 and
  under bf16 autocast, each over ``--rounds`` rounds (min-median-max), the pipeline they make
  and its projected hours for the paper's 600 hours of video at 75 % overlap;
* how close bf16 rows are to float32 rows (cosine, per row) on the same windows;
* the whole build (``build_dataset`` on three such videos) with 0 decode workers against
  ``--decode-workers`` (default: the usable cores minus one, at least 1), rounds alternating;
* the retrieval a small AV-CLIP reaches on the build's rows, float32 against autocast.

``--device cuda`` runs the encoders on a GPU (autocast there is float16).
"""

import contextlib
import io
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.bench.timing import spread as timing_spread
from experiments.synthetic_video import write_video

PAPER_HOURS = 600
PAPER_HOP_SECONDS = 0.25  # 1 s windows at 75 % overlap.
# Items timed per stage and round: the full-size encoders cost seconds per item on a CPU.
SAMPLES = {
    "small": {"frames": 64, "windows": 64, "ast": 16},
    "full": {"frames": 8, "windows": 8, "ast": 2},
}
BUILD_VIDEOS = 3
RETRIEVAL_NET = {"hidden_dim": 64, "num_layers": 3}
RETRIEVAL_BATCH, RETRIEVAL_EPOCHS = 64, 30


def spread(values) -> str:
    """min–median–max to two places: the dataset's rates are a few windows a second."""
    return timing_spread(values, ".2f")


def paper_hours(windows_per_s: float) -> float:
    return PAPER_HOURS * 3600 / PAPER_HOP_SECONDS / windows_per_s / 3600


def _timed(function, rounds: int) -> tuple[list[float], object]:
    seconds, result = [], None
    for _ in range(rounds):
        started = time.perf_counter()
        result = function()
        seconds.append(time.perf_counter() - started)
    return seconds, result


def measure_stages(video, encoder, settings, samples, rounds, frames_per_window):
    """({stage: seconds per window, each round}, {stage: its last output}), the encoders in
    the encoder's precision."""
    from policy_bridge.dataset.stages import builder_stages

    per_window, outputs = {}, {}
    for name, function, windows in builder_stages(
        video, encoder, settings, samples, frames_per_window
    ):
        seconds, outputs[name] = _timed(function, rounds)
        per_window[name] = [s / windows for s in seconds]
    return per_window, outputs


def print_stages(per_window: dict, workers: int) -> list[float]:
    """One line per stage in windows/s, and the pipelines they make: every stage in turn (0
    decode workers), and decoding beside encoding on ``workers`` other cores (the slower of
    the two sets the pace); returns the first's rates."""
    for name, seconds in per_window.items():
        print(f"    {name:<14} {spread([1 / s for s in seconds]):>22} windows/s")
    rounds = list(zip(*per_window.values(), strict=True))
    decode = list(per_window).index("decode")
    pipelines = {
        "0 decode workers": [1 / sum(r) for r in rounds],
        f"{workers} decode workers": [
            1 / max(r[decode] / workers, sum(r) - r[decode]) for r in rounds
        ],
    }
    for name, rates in pipelines.items():
        hours = spread([paper_hours(rate) for rate in rates])
        print(f"    pipeline, {name}: {spread(rates)} windows/s, {PAPER_HOURS} h in {hours} h")
    return pipelines["0 decode workers"]


def cosines(ours: np.ndarray, theirs: np.ndarray) -> np.ndarray:
    ours, theirs = ours.reshape(len(ours), -1), theirs.reshape(len(theirs), -1)
    return np.sum(ours * theirs, 1) / (
        np.linalg.norm(ours, axis=1) * np.linalg.norm(theirs, axis=1)
    )


def quiet_build(videos, encoder, out, settings, workers: int) -> tuple[float, Path]:
    """Windows/s of one build_dataset, its progress lines held back."""
    from policy_bridge.dataset.build import build_dataset

    identity = {"bench": "random encoders"}
    with contextlib.redirect_stderr(io.StringIO()):
        started = time.perf_counter()
        report = build_dataset(videos, encoder, out, settings, identity, workers)
        seconds = time.perf_counter() - started
    return report.manifest["rows"] / seconds, out


def whole_builds(videos, encoder, settings, workers: int, rounds: int, scratch: Path) -> dict:
    """Windows/s of build_dataset over ``videos``, 0 workers and ``workers``, alternating."""
    rates = {0: [], workers: []}
    for number in range(rounds):
        for count in rates:
            out = scratch / f"DS{number}-{count}"
            rates[count].append(quiet_build(videos, encoder, out, settings, count)[0])
            if number < rounds - 1 or count:
                shutil.rmtree(out)
    return rates


def in_sample_retrieval(dataset: Path, seed: int = 0) -> dict:
    """R@1 and R@10 (audio to video) of a small AV-CLIP trained on the DS/ and scored on its
    own rows: how well the rows pair, for comparing two builds of the same windows."""
    from jaxclip.clip.config import ClipConfig
    from jaxclip.clip.run import small_variant, train_clip_run
    from jaxclip.clip.training import evaluate_clip
    from jaxclip.data.pairs import AST_LOGITS_DIM, load_pairs
    from jaxclip.train.config import TrainConfig

    data = load_pairs(dataset, audio_dim=AST_LOGITS_DIM)
    config = small_variant(ClipConfig(), **RETRIEVAL_NET)
    batch = min(RETRIEVAL_BATCH, data["audio"].shape[0] // 2)  # Short bench videos: 2 steps.
    train_config = TrainConfig(batch_size=batch, seed=seed)
    with tempfile.TemporaryDirectory() as run, contextlib.redirect_stderr(io.StringIO()):
        state = train_clip_run(
            Path(run) / "clip", config, train_config, data, None,
            epochs=RETRIEVAL_EPOCHS, checkpoint_every=RETRIEVAL_EPOCHS, resume=False,
        )  # fmt: skip
    metrics = evaluate_clip(state, data, config, batch)
    return {"r1": metrics["a2v_r1"], "r10": metrics["a2v_r10"], "n": metrics["n"]}


def run_bench_dataset(args) -> int:
    from jaxclip.data.dataset_dir import load_dataset_dir
    from policy_bridge.dataset.build import BuildSettings
    from policy_bridge.dataset.decode import default_decode_workers
    from policy_bridge.dataset.encoders import pick_device, write_random_encoders
    from policy_bridge.dataset.window_encoder import EncoderCalls, WindowEncoder
    from policy_bridge.media.windows import FRAME_SAMPLINGS, window_starts
    from policy_bridge.models.ast_model import load_ast
    from policy_bridge.models.mineclip_checkpoint import load_mineclip

    device = pick_device("cuda" if args.device in ("gpu", "cuda") else "cpu")
    workers = args.decode_workers or max(default_decode_workers("cuda"), 1)
    samples = SAMPLES[args.size]
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        videos = [
            write_video(scratch / f"gameplay{n}.mp4", args.seconds, seed=n)
            for n in range(BUILD_VIDEOS)
        ]
        paths = write_random_encoders(scratch / "encoders", args.size)
        encoders = (load_mineclip(paths["mineclip"]), load_ast(paths["ast"]))
        float32 = WindowEncoder(*encoders, device=device)
        starts = window_starts(args.seconds, 0.0, 0.75)
        print(
            f"bench dataset: {args.seconds:g} s videos ({starts.size} windows each), "
            f"{args.size} encoders on {device}, {args.rounds} rounds (min-median-max)"
        )
        print(f"  frame cache: {'sampling':<9} {'path':<6} {'calls/window':>12} video windows/s")
        per_window_calls = {}
        for sampling in FRAME_SAMPLINGS:
            for name, cache in (("naive", False), ("cached", True)):
                calls = EncoderCalls()
                started = time.perf_counter()
                float32.video_embeddings(videos[0], starts, sampling, calls, cache=cache)
                rate = starts.size / (time.perf_counter() - started)
                per_window_calls[sampling, cache] = calls.per_window()
                line = f"{sampling:<9} {name:<6} {calls.per_window():>12.3f} {rate:.1f}"
                print(f"               {line}")
        settings = BuildSettings(skip_seconds=0.0)
        frames_per_window = per_window_calls["floor", True]
        pipeline, outputs = {}, {}
        for autocast in (False, True):
            encoder = WindowEncoder(*encoders, device=device, autocast=autocast)
            print(f"  stages, {encoder.precision} (floor sampling, the frame cache):")
            per_window, outputs[autocast] = measure_stages(
                videos[0], encoder, settings, samples, args.rounds, frames_per_window
            )
            pipeline[autocast] = print_stages(per_window, workers)
        speedup = [a / b for a, b in zip(pipeline[True], pipeline[False], strict=True)]
        print(f"  autocast / float32, pipeline: {spread(speedup)}x")
        print("  autocast outputs against float32, same inputs, cosine per item (min, median):")
        for name in ("image encoder", "AST"):
            values = cosines(outputs[True][name], outputs[False][name])
            print(f"    {name:<14} {values.min():.6f}  {np.median(values):.6f}")
        if args.size == "full":
            print("  whole builds: --size small (at full size on a CPU they take hours)")
            return 0
        rates = whole_builds(videos, float32, settings, workers, args.rounds, scratch)
        print(f"  whole build, {BUILD_VIDEOS} videos, float32:")
        for count, values in rates.items():
            print(f"    {count} decode workers {spread(values):>22} windows/s")
        gain = [a / b for a, b in zip(rates[workers], rates[0], strict=True)]
        print(f"    {workers} workers / 0: {spread(gain)}x")
        autocast = WindowEncoder(*encoders, device=device, autocast=True)
        builds = {
            "float32": scratch / f"DS{args.rounds - 1}-0",
            autocast.precision: quiet_build(videos, autocast, scratch / "DS-autocast", settings, 0)[
                1
            ],
        }
        print(f"  {autocast.precision} rows against float32 rows, cosine per row (min, median):")
        rows = {name: load_dataset_dir(path) for name, path in builds.items()}
        for key in ("audio", "video"):
            values = cosines(rows[autocast.precision][key], rows["float32"][key])
            print(f"    {key:<6} {values.min():.6f}  {np.median(values):.6f}  ({values.size} rows)")
        print(
            f"  a small AV-CLIP ({RETRIEVAL_NET}, {RETRIEVAL_EPOCHS} epochs) trained on each "
            "build's rows, a2v retrieval on those rows:"
        )
        scores = {name: in_sample_retrieval(path) for name, path in builds.items()}
        for name, score in scores.items():
            print(
                f"    {name:<9} R@1 {score['r1']:.3f}  R@10 {score['r10']:.3f}  ({score['n']} rows)"
            )
        ratio = scores[autocast.precision]["r10"] / max(scores["float32"]["r10"], 1e-9)
        print(f"    {autocast.precision} / float32, R@10: {ratio:.3f}")
    return 0
