"""Subcommands of the torch side: export, goal, rollout (and the dataset commands)."""

import sys
from pathlib import Path

from experiments.cli.arguments import finite_float, positive_int, seed
from jaxclip.errors import UserInputError


def register(subparsers) -> None:
    export = subparsers.add_parser("export", help="write torch checkpoints in the original layouts")
    export.add_argument("--clip", required=True, help="finished train-clip run")
    export.add_argument("--prior", required=True, help="finished train-prior run (best epoch)")
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument(
        "--base-checkpoint", help="full original AV-CLIP .pth (encoders included) to drop ours into"
    )
    export.add_argument(
        "--bare-state-dict",
        action="store_true",
        help="write audio_prior.pth as a bare state_dict (STEVE-1's form)",
    )
    export.set_defaults(handler=run_export)

    goal = subparsers.add_parser(
        "goal", help="audio prompts (.wav) or video clips -> STEVE-1 goal embeddings"
    )
    goal.add_argument(
        "--wav",
        action="append",
        default=[],
        help="a .wav file or a directory laid out as <task>/*.wav; repeatable",
    )
    goal.add_argument(
        "--video",
        action="append",
        default=[],
        help="a video clip: its first second's MineCLIP embedding is a visual goal, as "
        "STEVE-1's visual prompts; repeatable",
    )
    goal.add_argument("--bridge", help="directory written by `export` (for --wav)")
    goal.add_argument(
        "--ast",
        help="for --wav: HF-format AST directory, the original audioset_10_10_0.4593.pth, or "
        "the original full avclip.pth",
    )
    goal.add_argument(
        "--mineclip", help="for --video: MineCLIP's attn.pth or the original full avclip.pth"
    )
    goal.add_argument(
        "--mode",
        choices=("deterministic", "stochastic"),
        default="stochastic",
        help="stochastic: one z ~ N(0, I) per prompt, as both originals; deterministic: z = 0, "
        "the same goal on every run",
    )
    goal.add_argument("--seed", type=seed, default=0, help="seeds the stochastic draws")
    goal.add_argument("--out", required=True, help="goals.npz: goal (M,512), file, task, modality")
    goal.set_defaults(handler=run_goal)

    rollout = subparsers.add_parser("rollout", help="roll out STEVE-1 on goal embeddings")
    rollout.add_argument("--goals", required=True, help="goals.npz from `goal` (or text/visual)")
    rollout.add_argument("--steve1-weights", required=True, help="STEVE-1 policy .weights")
    rollout.add_argument("--vpt-model", required=True, help="VPT .model file (e.g. 2x.model)")
    rollout.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        help="comma-separated; default: the paper's 10 seeds",
    )
    rollout.add_argument(
        "--steps",
        type=positive_int,
        default=2400,
        help="steps per episode (2400 = 2 min at 20 fps)",
    )
    rollout.add_argument(
        "--cond-scale",
        type=finite_float,
        default=6.0,
        help="classifier-free guidance scale (audio 6.0 in the paper)",
    )
    rollout.add_argument("--out", required=True, help="output directory")
    rollout.set_defaults(handler=run_rollout)


def run_export(args) -> int:
    from experiments.bundle import export_bundle

    out = export_bundle(
        args.clip,
        args.prior,
        args.out,
        base_checkpoint=args.base_checkpoint,
        bare_state_dict=args.bare_state_dict,
    )
    print(
        f"wrote {out}: avclip.pth, audio_prior.pth, their .safetensors, manifest.json",
        file=sys.stderr,
    )
    return 0


def run_goal(args) -> int:
    import numpy as np

    from jaxclip.fileio import save_arrays
    from jaxclip.progress import progress
    from policy_bridge.goal_encoder import AudioGoalEncoder, video_goal
    from policy_bridge.media.audio_io import collect_wavs

    if not args.wav and not args.video:
        raise UserInputError("goal: give --wav prompts, --video clips, or both")
    if args.wav and not (args.bridge and args.ast):
        raise UserInputError("goal --wav needs --bridge (from `export`) and --ast")
    if args.video and not args.mineclip:
        raise UserInputError("goal --video needs --mineclip (attn.pth or an original avclip.pth)")
    wavs = collect_wavs(args.wav) if args.wav else []
    videos = [(Path(v), Path(v).parent.name) for v in args.video]
    for path, _ in videos:
        if not path.is_file():
            raise UserInputError(f"{path}: file not found")
    rows = []  # (goal, file, task, modality)
    if wavs:
        encoder = AudioGoalEncoder(args.bridge, args.ast, mode=args.mode, seed=args.seed)
        for path, task in progress(wavs, desc="goal", unit="wav", file=sys.stderr):
            goal, warnings = encoder.encode_file(path)
            for warning in warnings:
                print(f"warning: {warning}", file=sys.stderr)
            rows.append((goal[0], path, task, "audio"))
    if videos:
        from policy_bridge.models.mineclip_checkpoint import load_mineclip

        mineclip = load_mineclip(args.mineclip)
        for path, task in progress(videos, desc="goal", unit="video", file=sys.stderr):
            goal, warnings = video_goal(mineclip, path)
            for warning in warnings:
                print(f"warning: {warning}", file=sys.stderr)
            rows.append((goal[0], path, task, "visual"))
    save_arrays(
        args.out,
        {
            "goal": np.stack([row[0] for row in rows]).astype(np.float32),
            "file": np.array([str(row[1]) for row in rows]),
            "task": np.array([row[2] for row in rows]),
            "modality": np.array([row[3] for row in rows]),
        },
    )
    print(f"wrote {args.out}: {len(rows)} goals (M, 512)", file=sys.stderr)
    return 0


def _seed_list(text: str) -> list[int]:
    import argparse

    seeds = [seed(part) for part in text.split(",") if part.strip()]
    if not seeds:
        raise argparse.ArgumentTypeError("give at least one seed")
    return seeds


def run_rollout(args, env_and_agent=None) -> int:
    """``env_and_agent`` replaces the STEVE-1 stack in tests; the CLI always loads the real one."""
    from policy_bridge.rollout.run import PAPER_SEEDS, load_goals, load_steve1, run_rollouts
    from policy_bridge.rollout.summary_plot import plot_summary

    goals = load_goals(args.goals)
    env, agent = env_and_agent or load_steve1(args.steve1_weights, args.vpt_model, args.cond_scale)
    rows = run_rollouts(
        goals,
        env,
        agent,
        seeds=args.seeds or list(PAPER_SEEDS),
        steps=args.steps,
        cond_scale=args.cond_scale,
        out=args.out,
    )
    plot_summary(rows, Path(args.out) / "summary.png")
    print(
        f"wrote {args.out}: results.csv ({len(rows)} episodes), videos/, mcap/, summary.png",
        file=sys.stderr,
    )
    return 0
