"""``bench sweep``'s search row: one budget of AV-CLIP trials searched by the ``sweep`` command
with halving and without pruning, beside the same trials trained one after another through
``train-clip``. Each contender is whole commands in fresh folders, timed wall to wall
(start-up, compiles, validation and bookkeeping included); the trial-epochs are counted from the run
directories it wrote. Rounds alternate contenders; min, median and max are printed.
"""

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxclip.data.synth import synthesize
from jaxclip.fileio import save_npz_atomic
from jaxclip.train.rundir import read_metrics

BUDGET, EPOCHS, ROWS, BATCH = 9, 8, 2048, 256
HIDDEN, LAYERS = 256, 4
SPEC = f"""kind = "clip"
train = "train.npz"
val = "val.npz"
batch_size = {BATCH}
hidden_dim = {HIDDEN}
num_layers = {LAYERS}
epochs = {EPOCHS}
checkpoint_every = {EPOCHS}
sampler = "random"
trials = {BUDGET}
batch = {BUDGET}
seed = 0
pruner = "PRUNER"
[search]
lr = {{ log_uniform = [1e-4, 3e-2] }}
"""


def _quietly(argv: list[str]) -> None:
    """One ``steve-audio`` command in a process of its own, as a user runs it."""
    done = subprocess.run(
        [sys.executable, "-m", "experiments.main", *argv], capture_output=True, text=True
    )
    if done.returncode:
        raise RuntimeError(f"steve-audio {' '.join(argv)} exited {done.returncode}: {done.stderr}")


def _trial_epochs(folders) -> int:
    return sum(len(read_metrics(folder)) for folder in folders)


def _search(root: Path, pruner: str) -> tuple[float, int, list[float]]:
    """Wall seconds, trial-epochs and the trials' rates of one search."""
    spec = root / f"{pruner}.toml"
    spec.write_text(SPEC.replace("PRUNER", pruner))
    out = root / f"sweep-{pruner}-{time.monotonic_ns()}"
    started = time.perf_counter()
    _quietly(["sweep", str(spec), "--out", str(out)])
    seconds = time.perf_counter() - started
    import optuna

    study = optuna.load_study(study_name=out.name, storage=f"sqlite:///{out / 'study.db'}")
    rates = [trial.params["lr"] for trial in sorted(study.trials, key=lambda t: t.number)]
    return seconds, _trial_epochs((out / "trials").iterdir()), rates


def _one_after_another(root: Path, rates: list[float]) -> tuple[float, int]:
    """The same trials, each its own ``train-clip`` run of all its epochs."""
    outs = [root / f"single-{index}-{time.monotonic_ns()}" for index in range(len(rates))]
    started = time.perf_counter()
    for rate, out in zip(rates, outs, strict=True):
        _quietly(["train-clip", "--train", str(root / "train.npz"), "--val",
                  str(root / "val.npz"), "--out", str(out), "--epochs", str(EPOCHS),
                  "--batch-size", str(BATCH), "--hidden-dim", str(HIDDEN), "--num-layers",
                  str(LAYERS), "--checkpoint-every", str(EPOCHS), "--lr", repr(rate)])  # fmt: skip
    return time.perf_counter() - started, _trial_epochs(outs)


def run_search_row(rounds: int) -> None:
    print(
        f"search: {BUDGET} trials of {EPOCHS} epochs ({HIDDEN} x {LAYERS}, {ROWS} rows, batch "
        f"{BATCH}, lr log-uniform), random sampler, all {BUDGET} asked at once; whole "
        f"commands timed wall to wall, {rounds} rounds"
    )
    seconds = {"sweep, halving": [], "sweep, no pruning": [], "train-clip one by one": []}
    epochs = {}
    with tempfile.TemporaryDirectory(prefix="bench-search-") as folder:
        root = Path(folder)
        save_npz_atomic(root / "train.npz", synthesize(ROWS, seed=1))
        save_npz_atomic(root / "val.npz", synthesize(ROWS // 4, seed=2))
        for _ in range(rounds):
            wall, epochs["sweep, halving"], _ = _search(root, "halving")
            seconds["sweep, halving"].append(wall)
            wall, epochs["sweep, no pruning"], rates = _search(root, "none")
            seconds["sweep, no pruning"].append(wall)
            wall, epochs["train-clip one by one"] = _one_after_another(root, rates)
            seconds["train-clip one by one"].append(wall)
    baseline = statistics.median(seconds["train-clip one by one"])
    print(f"  {'contender':<24}{'trial-epochs':>13}{'wall s (min-median-max)':>28}{'speed-up':>10}")
    for name, times in seconds.items():
        spread = f"{min(times):.1f}-{statistics.median(times):.1f}-{max(times):.1f}"
        ratio = baseline / statistics.median(times)
        print(f"  {name:<24}{epochs[name]:>13}{spread:>28}{ratio:>9.2f}x")
