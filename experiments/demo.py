"""``steve-audio demo``: the whole pipeline on synthetic data, in a few CPU minutes.

Synthesises train/val/test splits with disjoint episodes, trains the paper-sized AV-CLIP,
evaluates it on the held-out split, prints a table and writes ``curves.png``.
"""

import sys
from pathlib import Path

from experiments.plots import plot_curves
from jaxclip.clip_run import train_clip_run
from jaxclip.clip_training import evaluate_clip
from jaxclip.config import ClipConfig, TrainConfig
from jaxclip.fileio import save_npz_atomic
from jaxclip.rundir import read_metrics
from jaxclip.synth import synthesize

TRAIN_ROWS, HELD_OUT_ROWS = 12_288, 3_072
# Measured on a 2-core CPU: the paper architecture trains ~1,800 samples/s at batch 1024.
SAMPLES_PER_SECOND_ESTIMATE = 1_800


def _splits(out: Path) -> dict[str, dict]:
    splits = {
        "train": synthesize(TRAIN_ROWS, seed=1),
        "val": synthesize(HELD_OUT_ROWS, seed=2),
        "test": synthesize(HELD_OUT_ROWS, seed=3),
    }
    for name, data in splits.items():
        save_npz_atomic(out / f"{name}.npz", data)
    return splits


def print_table(title: str, rows: list[tuple[str, str, str]]) -> None:
    width = max(len(name) for name, _, _ in rows)
    print(f"\n{title}")
    print(f"  {'metric':<{width}}  {'model':>10}  {'reference':>10}")
    for name, value, reference in rows:
        print(f"  {name:<{width}}  {value:>10}  {reference:>10}")


def run_demo(args) -> int:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        print(f"demo: reusing {out}; delete it for a fresh run", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    splits = _splits(out)
    epochs = max(3, round(args.minutes * 60 * SAMPLES_PER_SECOND_ESTIMATE / TRAIN_ROWS))
    config, train_config = ClipConfig(), TrainConfig()
    print(
        f"demo: AV-CLIP, paper architecture, {TRAIN_ROWS} pairs, {epochs} epochs", file=sys.stderr
    )
    clip_dir = out / "clip_run"
    resume = (clip_dir / "run.json").is_file()
    state = train_clip_run(
        clip_dir,
        config,
        train_config,
        splits["train"],
        splits["val"],
        epochs=epochs,
        checkpoint_every=5,
        resume=resume,
    )
    metrics = evaluate_clip(state, splits["test"], config, train_config.batch_size)
    n = metrics["n"]
    print_table(
        f"AV-CLIP on {n} held-out pairs (reference: chance)",
        [
            (f"{d}_{k}", f"{metrics[f'{d}_{k}']:.3f}", f"{int(k[1:]) / n:.3f}")
            for d in ("a2v", "v2a")
            for k in ("r1", "r5", "r10")
        ]
        + [
            (f"{d}_median_rank", f"{metrics[f'{d}_median_rank']:.0f}", f"{(n + 1) / 2:.0f}")
            for d in ("a2v", "v2a")
        ]
        + [
            (f"top1_1200_{d}", f"{metrics[f'top1_1200_{d}']:.3f}", f"{1 / 1200:.4f}")
            for d in ("a2v", "v2a")
        ],
    )
    records = read_metrics(clip_dir)
    plot_curves(
        [
            ("AV-CLIP loss", records, ["train_loss", "val_loss"]),
            (
                "AV-CLIP validation retrieval",
                records,
                ["val_a2v_r1", "val_a2v_r5", "val_a2v_r10", "val_v2a_r1"],
            ),
        ],
        out / "curves.png",
    )
    print(f"\nwrote {out / 'curves.png'} and the run in {clip_dir}")
    return 0
