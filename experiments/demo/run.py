"""``steve-audio demo``: the whole pipeline on synthetic data, in a few CPU minutes.

Builds a small dataset from generated videos with random-init encoders (the plumbing of the
first stage), synthesises train/val/test splits with disjoint episodes, trains the AV-CLIP,
evaluates it on the held-out split, sweeps six small configs as grouped programs, trains the
prior on its embeddings, exports both to
torch, turns demo audio prompts into STEVE-1 goals, prints tables and writes ``curves.png``.
"""

import math
import sys
import time
from pathlib import Path

from experiments.demo.bridge import run_bridge_demo
from experiments.demo.dataset import run_dataset_demo
from experiments.demo.plots import Panel, plot_curves
from experiments.demo.sweep import run_sweep_demo
from jaxclip.clip.config import ClipConfig
from jaxclip.clip.run import ClipRun
from jaxclip.clip.training import embed_dataset, evaluate_clip
from jaxclip.data.synth import synthesize
from jaxclip.fileio import read_json, save_npz_atomic, write_json_atomic
from jaxclip.train.config import TrainConfig
from jaxclip.train.run import train_run
from jaxclip.train.rundir import read_metrics
from prior.config import PriorConfig, PriorObjective, default_prior_train_config
from prior.evaluate import evaluate_prior
from prior.training import PriorRun, load_prior_run

TRAIN_ROWS, HELD_OUT_ROWS = 12_288, 3_072
MIN_CLIP_EPOCHS = 3
CLIP_RUN = "clip_run"
PLAN_FILE = "demo_plan.json"  # The AV-CLIP's epochs, fixed by the first run's calibration.
PRIOR_EPOCHS = 150  # About a minute of CPU at the demo's size.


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


def clip_epochs(out: Path, minutes: float, train_one_epoch) -> int:
    """How many epochs the AV-CLIP trains: ``minutes`` of training over the first epoch's
    time on this machine (``train_one_epoch`` trains it and returns its seconds), at least
    three. The count is kept in ``PLAN_FILE``, so a rerun trains to the same epoch and prints
    the same numbers."""
    plan_path = out / PLAN_FILE
    if plan_path.is_file():
        return int(read_json(plan_path)["clip_epochs"])
    run_record = out / CLIP_RUN / "run.json"
    if run_record.is_file() and read_json(run_record)["epochs"] > 1:
        return int(read_json(run_record)["epochs"])  # A run planned before the plan file.
    seconds = train_one_epoch()
    epochs = max(MIN_CLIP_EPOCHS, round(minutes * 60 / seconds))
    print(
        f"demo: the first epoch trained in {seconds:.1f} s, so --minutes {minutes:g} is "
        f"{epochs} epochs",
        file=sys.stderr,
    )
    write_json_atomic(plan_path, {"clip_epochs": epochs, "first_epoch_seconds": seconds})
    return epochs


def run_demo(out: Path, minutes: float, run_command) -> int:
    """The demo in ``out``; ``run_command(argv)`` runs a steve-audio command as typed (the
    dataset build, the sweep, the export, the goals and the report are the CLI's own)."""
    started = time.perf_counter()
    if out.exists() and any(out.iterdir()):
        print(f"demo: reusing {out}; delete it for a fresh run", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    run_dataset_demo(out, run_command)
    splits = _splits(out)
    config, train_config = ClipConfig(), TrainConfig()
    clip_dir = out / CLIP_RUN

    def train_clip(epochs: int) -> dict:
        return _train(ClipRun(config, train_config), clip_dir, splits, epochs, checkpoint_every=5)

    def train_one_epoch() -> float:
        print(f"demo: AV-CLIP, timing its first epoch on {TRAIN_ROWS} pairs", file=sys.stderr)
        train_clip(1)
        return read_metrics(clip_dir)[0]["epoch_seconds"]

    epochs = clip_epochs(out, minutes, train_one_epoch)
    print(
        f"demo: AV-CLIP, paper architecture, {TRAIN_ROWS} pairs, {epochs} epochs", file=sys.stderr
    )
    state = train_clip(epochs)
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
    run_sweep_demo(out, run_command)
    prior_dir, prior_metrics = _train_and_evaluate_prior(out, state, splits, config)
    run_bridge_demo(out, clip_dir, prior_dir, run_command)
    plot_curves(
        demo_panels(
            read_metrics(clip_dir),
            read_metrics(prior_dir),
            batch_size=train_config.batch_size,
            val_rows=HELD_OUT_ROWS,
            baseline_mse=prior_metrics["baseline_mse"],
        ),
        out / "curves.png",
    )
    print(f"\nwrote {out / 'curves.png'}, the runs {clip_dir} and {prior_dir}")
    print(f"demo: done in {(time.perf_counter() - started) / 60:.1f} min", file=sys.stderr)
    return 0


def demo_panels(clip_records, prior_records, *, batch_size, val_rows, baseline_mse) -> list:
    """curves.png: the AV-CLIP's loss and retrieval, and the prior's two terms per sample
    (its summed-KL loss is not comparable between a full training batch and a partial one)."""
    return [
        Panel(
            "AV-CLIP loss",
            clip_records,
            ["train_loss", "val_loss"],
            "symmetric InfoNCE (nats)",
            references={f"chance: ln {batch_size}": math.log(batch_size)},
        ),
        Panel(
            f"AV-CLIP validation retrieval ({val_rows:,} pairs)",
            clip_records,
            ["val_a2v_r1", "val_a2v_r5", "val_a2v_r10", "val_v2a_r1"],
            "recall@k (fraction of queries)",
            references={f"chance R@10 = 10/{val_rows:,}": 10 / val_rows},
        ),
        Panel(
            "prior reconstruction",
            prior_records,
            ["train_mse", "val_mse"],
            "MSE per goal dimension",
            log_y=True,
            references={"predict the training mean (test)": baseline_mse},
        ),
        Panel(
            "prior KL per sample",
            prior_records,
            ["train_kl_per_sample", "val_kl_per_sample"],
            "KL(q(z|x,c) || N(0, I)) (nats)",
            log_y=True,
        ),
    ]


def _train(kind, run_dir: Path, splits: dict, epochs: int, checkpoint_every: int) -> dict:
    """A run of ``kind`` on the train and val splits to ``epochs``, resumed where an earlier
    demo left it."""
    resume = (run_dir / "run.json").is_file()
    options = {"epochs": epochs, "checkpoint_every": checkpoint_every, "resume": resume}
    return train_run(kind, run_dir, splits["train"], splits["val"], **options)


def _train_and_evaluate_prior(out: Path, clip_state, splits, config):
    """prior-data for each split, the prior's training, and its table against the baseline."""
    prior_splits = {}
    for name, data in splits.items():
        audio, _ = embed_dataset(clip_state, data, config)
        prior_splits[name] = {"audio": audio, "video": data["video"], "task": data["task"]}
        save_npz_atomic(out / f"prior_{name}.npz", prior_splits[name])
    prior_config, objective = PriorConfig(), PriorObjective()
    train_config = default_prior_train_config()
    print(f"demo: prior 512/256/256, {PRIOR_EPOCHS} epochs", file=sys.stderr)
    prior_dir = out / "prior_run"
    kind = PriorRun(prior_config, objective, train_config)
    _train(kind, prior_dir, prior_splits, PRIOR_EPOCHS, checkpoint_every=50)
    _, _, best_params, record = load_prior_run(prior_dir)
    metrics = evaluate_prior(
        best_params, prior_splits["test"], prior_config, record["train_video_mean"]
    )
    print_table(
        f"prior on {metrics['n']} held-out pairs, best epoch (reference: predict the training "
        "mean)",
        [
            (key, f"{metrics[key]:.4f}", f"{metrics['baseline_' + key]:.4f}")
            for key in ("mse", "cosine_mean", "r1", "r5", "r10")
        ]
        + [("task_accuracy", f"{metrics['task_accuracy']:.3f}", f"{1 / 12:.3f} (chance)")],
    )
    return prior_dir, metrics
