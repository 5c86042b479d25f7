"""Subcommands of the Audio-Video CLIP: synth, train-clip, eval-clip, embed."""

import json
import sys

import numpy as np

from experiments.cli.arguments import (
    add_training_command,
    array_input_help,
    non_negative_float,
    positive_int,
    seed,
)
from experiments.cli.settings_flags import add_run_arguments, settings_of
from experiments.cli.training import train_from_args
from jaxclip.clip.run import CLIP_SETTINGS, ClipRun
from jaxclip.data.pairs import AST_LOGITS_DIM, load_pairs
from jaxclip.fileio import check_out_dir, save_arrays
from jaxclip.train.settings import kind_of

TRAIN_CLIP_HELP = "train the Audio-Video CLIP"
TRAIN_HELP = "paired training set: audio (N,527) AST logits, video (N,512)"
VAL_HELP = "validation set with the same keys"
WORLD_SEED_HELP = "fixes the tasks and the audio/video maps; keep it for a held-out split"
EMBED_OUT_HELP = "output .npz (or .pt): audio and video (N, 512) embeddings"


def register(subparsers) -> None:
    synth = subparsers.add_parser("synth", help="write synthetic paired embeddings")
    synth.add_argument("--n", type=positive_int, required=True, help="number of samples")
    synth.add_argument("--seed", type=seed, default=0, help="draws the episodes and the noise")
    synth.add_argument("--world-seed", type=seed, default=0, help=WORLD_SEED_HELP)
    synth.add_argument("--out", required=True, help="output .npz")
    synth.set_defaults(handler=run_synth)

    train = add_training_command(subparsers, "train-clip", TRAIN_CLIP_HELP, TRAIN_HELP, VAL_HELP)
    add_run_arguments(train, CLIP_SETTINGS)
    train.set_defaults(handler=run_train_clip)

    for name, helptext, handler in (
        ("eval-clip", "retrieval metrics of a CLIP run, as JSON", run_eval_clip),
        ("embed", "project a dataset with a CLIP run", run_embed),
    ):
        command = subparsers.add_parser(name, help=helptext)
        command.add_argument("--run", required=True, help="finished train-clip run directory")
        command.add_argument(
            "--data",
            required=True,
            help=array_input_help("paired dataset: audio (N,527), video (N,512)"),
        )
        if name == "embed":
            command.add_argument("--out", required=True, help=EMBED_OUT_HELP)
        command.add_argument("--drop-nonfinite", action="store_true", help="skip rows with NaN/Inf")
        command.set_defaults(handler=handler)

    split = subparsers.add_parser("split", help="train/val/test splits by episode")
    split.add_argument(
        "--data", required=True, help=array_input_help("a dataset with an episode (N,) key")
    )
    for side in ("val", "test"):
        split.add_argument(
            f"--{side}", type=_share, default=0.1, help="share of the rows, made of whole episodes"
        )
    split.add_argument(
        "--tolerance",
        type=_share,
        default=0.1,
        help="refuse a split whose share of the rows on any side is further than this from "
        "the asked one",
    )
    split.add_argument("--seed", type=seed, default=0, help="seeds which episodes go where")
    split.add_argument("--out-dir", required=True, help="gets train.npz val.npz test.npz")
    split.set_defaults(handler=run_split)


def run_synth(args) -> int:
    from jaxclip.data.synth import check_fits_in_memory, synthesize

    check_fits_in_memory(args.n)
    data = synthesize(args.n, args.seed, args.world_seed)
    save_arrays(args.out, data)
    print(
        f"wrote {args.out}: audio {data['audio'].shape}, video {data['video'].shape}, "
        f"{len(set(data['task'].tolist()))} tasks, {data['episode'].max() + 1} episodes",
        file=sys.stderr,
    )
    return 0


def clip_run_from_args(args) -> ClipRun:
    return kind_of(ClipRun, CLIP_SETTINGS, settings_of(args, CLIP_SETTINGS))


def run_train_clip(args) -> int:
    def load(path, mapped):
        return load_pairs(
            path, audio_dim=AST_LOGITS_DIM, drop_nonfinite=args.drop_nonfinite, mapped=mapped
        )

    train_from_args(args, clip_run_from_args(args), load)
    print(f"finished: {args.out}", file=sys.stderr)
    return 0


def _load_run_and_data(args):
    from jaxclip.clip.run import load_clip_run

    config, train_config, state, _ = load_clip_run(args.run)
    data = load_pairs(args.data, audio_dim=config.audio.in_dim, drop_nonfinite=args.drop_nonfinite)
    return config, train_config, state, data


def run_eval_clip(args) -> int:
    from jaxclip.clip.training import evaluate_clip

    config, train_config, state, data = _load_run_and_data(args)
    metrics = evaluate_clip(state, data, config, train_config.batch_size)
    print(json.dumps(metrics, sort_keys=True))
    return 0


def run_embed(args) -> int:
    from jaxclip.clip.training import embed_dataset

    config, _, state, data = _load_run_and_data(args)
    audio, video = embed_dataset(state, data, config)
    save_arrays(args.out, {"audio": audio, "video": video})
    print(f"wrote {args.out}: audio {audio.shape}, video {video.shape}", file=sys.stderr)
    return 0


def _share(text: str) -> float:
    import argparse

    value = non_negative_float(text)
    if value >= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {text}")
    return value


def run_split(args) -> int:

    from jaxclip.data.split import check_shares, content_of_rows, split_episodes
    from jaxclip.errors import UserInputError
    from jaxclip.fileio import write_json_atomic

    if args.val + args.test >= 1:
        raise UserInputError("--val plus --test must leave a share for training")
    arrays = load_pairs(args.data, audio_dim=AST_LOGITS_DIM)
    if "episode" not in arrays:
        raise UserInputError(f"{args.data}: no 'episode' column; splits are made by episode")
    content = content_of_rows(args.data, arrays["episode"])
    sides = split_episodes(content, args.val, args.test, args.seed)
    out = check_out_dir(args.out_dir)
    keeps = {name: np.isin(content, sides[name]) for name in ("train", "val", "test")}
    counts = {name: int(keep.sum()) for name, keep in keeps.items()}
    asked = {"train": 1 - args.val - args.test, "val": args.val, "test": args.test}
    print(f"split: {check_shares(counts, asked, args.tolerance)}", file=sys.stderr)
    episodes = {}
    for name, keep in keeps.items():
        part = {key: value[keep] for key, value in arrays.items()}
        episodes[name] = sorted(int(e) for e in np.unique(part["episode"]))
        save_arrays(out / f"{name}.npz", part)
    write_json_atomic(
        out / "split.json",
        {"source": str(args.data), "seed": args.seed, "episodes": episodes, "rows": counts},
    )
    written = (
        f"{name}.npz ({counts[name]} rows, {len(episodes[name])} episodes)" for name in keeps
    )
    print(f"wrote {', '.join(written)} to {out}", file=sys.stderr)
    return 0
