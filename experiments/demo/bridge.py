"""The demo's torch side: export the demo runs, turn audio prompts into STEVE-1 goals, and
report what they ask for against the demo's dataset windows.

The AST here is a small random-init model saved in HF format; its logits mean nothing, so
the goals only show the plumbing. Real prompts need the real AST weights (``--ast``).
"""

import sys
from pathlib import Path

import numpy as np

from policy_bridge.models.ast_model import save_random_ast
from policy_bridge.models.fbank import SAMPLE_RATE

DEMO_PROMPTS = {"get_dirt": (180.0, 0.30), "get_wood": (520.0, 0.15), "go_swim": (0.0, 0.05)}


def write_demo_prompts(root: Path) -> Path:
    """One second per task, laid out like the original's ``audio_prompts/<task>/*.wav``: a
    thud-like low tone, a knock-like mid tone, and noise for water."""
    import soundfile

    rng = np.random.default_rng(0)
    t = np.arange(SAMPLE_RATE) / SAMPLE_RATE
    for task, (frequency, amplitude) in DEMO_PROMPTS.items():
        if frequency:
            clip = amplitude * np.sin(2 * np.pi * frequency * t) * np.exp(-4 * t)
        else:
            clip = amplitude * rng.normal(size=t.shape)
        (root / task).mkdir(parents=True, exist_ok=True)
        soundfile.write(root / task / f"{task}_demo.wav", clip.astype(np.float32), SAMPLE_RATE)
    return root


def run_bridge_demo(out: Path, clip_dir: Path, prior_dir: Path, run_command) -> None:
    bridge = out / "bridge"
    run_command(["export", "--clip", clip_dir, "--prior", prior_dir, "--out", bridge])
    ast = save_random_ast(out / "ast_random")
    prompts = write_demo_prompts(out / "prompts")
    goals_path = out / "goals.npz"
    goal = [
        "goal", "--wav", prompts, "--bridge", bridge, "--ast", ast, "--mode", "deterministic",
        "--out", goals_path,
    ]  # fmt: skip
    run_command(goal)
    with np.load(goals_path) as goals:
        print(
            "\nSTEVE-1 goals from audio prompts (random-init AST: plumbing only; real "
            "prompts need the real AST weights, audioset_10_10_0.4593.pth)"
        )
        for task, goal in zip(goals["task"], goals["goal"], strict=True):
            print(
                f"  {task:<10} goal (1, {goal.shape[0]}) float32, norm {np.linalg.norm(goal):.3f}"
            )
    print(
        f"wrote {bridge} (avclip.pth, audio_prior.pth, safetensors, manifest.json) and "
        f"{goals_path}",
        file=sys.stderr,
    )
    report = out / "inspect"
    inspect = ["inspect", "--goals", goals_path, "--data", out / "dataset", "--out", report]
    run_command(inspect)
    print(
        f"\nwhat the goals ask for, before any rollout: {report / 'index.html'} (the random "
        "encoders' goals collapse to one, and the report shows it)"
    )
