"""The demo's torch side: export the demo runs, turn audio prompts into STEVE-1 goals, and
report what they ask for against the demo's dataset windows.

The AST here is a small random-init model saved in HF format; its logits mean nothing, so
the goals only show the plumbing. Real prompts need the real AST weights (``--ast``).
"""

import sys
from pathlib import Path

import numpy as np

from jaxclip.fileio import read_json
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
    print(f"\nwhat the goals ask for, before any rollout: {report / 'index.html'}")
    summary = read_json(report / "summary.json")
    stages = (
        stage_cosines(bridge, ast, sorted(prompts.glob("*/*.wav")))
        if summary["collapsed"]
        else None
    )
    for line in collapse_lines(summary, stages):
        print(f"  {line}")


def stage_cosines(bridge: Path, ast: Path, wavs: list[Path]) -> dict[str, float]:
    """{stage: the lowest cosine between the prompts there}: AST's logits, the audio
    mapping's embeddings and the prior's goals (z = 0), so a collapse is placed where it
    happens."""
    from policy_bridge.goal_encoder import AudioGoalEncoder
    from policy_bridge.inspect.neighbours import goal_cosines
    from policy_bridge.media.audio_io import read_wav_16k_mono

    encoder = AudioGoalEncoder(bridge, ast, mode="deterministic")
    waves = [read_wav_16k_mono(wav)[0] for wav in wavs]
    logits = np.concatenate([encoder.logits(wave) for wave in waves])
    embedded = np.concatenate([encoder.embed(wave) for wave in waves])
    goals = np.concatenate([encoder.encode_waveform(wave) for wave in waves])
    return {
        name: float(goal_cosines(values).min())
        for name, values in (("AST logits", logits), ("audio-CLIP", embedded), ("goals", goals))
    }


def collapse_lines(summary: dict, stages: dict[str, float] | None = None) -> list[str]:
    """What the demo's report found of its goals, measured: the goals that collapsed into
    one (with the prompts' lowest cosine at each stage, ``stages``) and how near their
    nearest windows are, or how far apart the goals are."""
    goals = summary["goals"]
    nearest = [goal["neighbours"][0]["cosine"] for goal in goals]
    reach = ", ".join(
        f"{goal['task']} -> {goal['reach']['top_task']}" for goal in goals if goal.get("reach")
    )
    lines = [
        f"nearest window's cosine per goal: {', '.join(f'{c:.3f}' for c in nearest)}"
        + (f"; top task of each goal's windows: {reach}" if reach else "")
    ]
    for group in summary["collapsed"]:
        lines.append(
            f"the goals collapsed: {len(group['goals'])} goals ({', '.join(group['labels'])}) "
            f"are at cosine {group['min_cosine']:.4f} or more to each other, so they ask the "
            "policy for one thing"
        )
    if summary["collapsed"] and stages:
        measured = ", ".join(f"{name} {value:.4f}" for name, value in stages.items())
        lines.append(
            f"why: the prompts' lowest cosine at each stage is {measured}. The AST is "
            "random-init (its real weights cannot be fetched here), so its logits barely tell "
            "the prompts apart, and the AV-CLIP and the prior were trained on synthetic pairs, "
            "not on a random AST's logits; the dataset's windows come from a random-init "
            "MineCLIP, so no goal is near them either"
        )
    if not summary["collapsed"]:
        lowest = min(min(row) for row in summary["goal_cosines"])
        lines.append(f"the goals differ: their lowest cosine to each other is {lowest:.4f}")
    return lines
