"""The demo's sweep: six small AV-CLIP configs on the demo data, two groups' worth of
learning rates and weight decays, printed as a ranked table."""

from pathlib import Path

from experiments.cli.arguments import parse_command
from experiments.cli.sweep import register as register_sweep
from experiments.sweep.run import SWEEP_FILE, run_sweep

DEMO_SPEC = """# The demo's sweep: small nets, a few epochs; see the README's Sweeps section.
kind = "clip"
train = "train.npz"
val = "val.npz"
epochs = 3
batch_size = 1024
hidden_dim = 256
num_layers = 4
checkpoint_every = 3
[grid]
lr = [3e-4, 1e-3, 3e-3]
weight_decay = [0.0, 0.01]
"""


def run_sweep_demo(out: Path) -> None:
    spec = out / "sweep_spec.toml"
    spec.write_text(DEMO_SPEC)
    sweep_dir = out / "sweep"
    resume = ["--resume"] if (sweep_dir / SWEEP_FILE).is_file() else []
    run_sweep(parse_command(register_sweep, ["sweep", spec, "--out", sweep_dir, *resume]))
