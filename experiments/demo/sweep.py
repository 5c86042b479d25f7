"""The demo's sweep: six small AV-CLIP configs on the demo data, two groups' worth of
learning rates and weight decays, printed as a ranked table."""

from pathlib import Path

from experiments.sweep.run import SWEEP_FILE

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


def run_sweep_demo(out: Path, run_command) -> None:
    spec = out / "sweep_spec.toml"
    spec.write_text(DEMO_SPEC)
    sweep_dir = out / "sweep"
    resume = ["--resume"] if (sweep_dir / SWEEP_FILE).is_file() else []
    run_command(["sweep", spec, "--out", sweep_dir, *resume])
