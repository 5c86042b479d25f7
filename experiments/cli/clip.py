"""Subcommands of the Audio-Video CLIP: synth, train-clip, eval-clip, embed."""

import json
import sys

import numpy as np

from experiments.cli.arguments import (
    add_data_placement_arguments,
    add_devices_argument,
    add_distributed_arguments,
    add_matmul_precision_argument,
    add_precision_argument,
    add_recipe_argument,
    add_schedule_arguments,
    add_tensorboard_argument,
    array_input_help,
    layer_count,
    non_negative_float,
    positive_int,
    seed,
)
from experiments.cli.training import run_options, start_training
from jaxclip.clip.config import CLIP_SCHEDULE, ClipConfig
from jaxclip.clip.training import MIN_PARTIAL_CLIP_ROWS
from jaxclip.data.pairs import AST_LOGITS_DIM, load_pairs
from jaxclip.fileio import save_arrays
from jaxclip.nn.optim import OptimConfig
from jaxclip.train.config import TrainConfig

TRAIN_DEFAULTS = TrainConfig()  # The paper's AV-CLIP recipe: what every flag defaults to.
MAPPING_DEFAULTS = ClipConfig().audio  # Both towers share these sizes.


def register(subparsers) -> None:
    synth = subparsers.add_parser("synth", help="write synthetic paired embeddings")
    synth.add_argument("--n", type=positive_int, required=True, help="number of samples")
    synth.add_argument("--seed", type=seed, default=0, help="draws the episodes and the noise")
    synth.add_argument(
        "--world-seed",
        type=seed,
        default=0,
        help="fixes the tasks and the audio/video maps; keep it for a held-out split",
    )
    synth.add_argument("--out", required=True, help="output .npz")
    synth.set_defaults(handler=run_synth)

    train = subparsers.add_parser("train-clip", help="train the Audio-Video CLIP")
    train.add_argument(
        "--train",
        required=True,
        help=array_input_help("paired training set: audio (N,527) AST logits, video (N,512)"),
    )
    train.add_argument("--val", help=array_input_help("validation set with the same keys"))
    train.add_argument("--out", required=True, help="run directory")
    add_schedule_arguments(train, CLIP_SCHEDULE, TRAIN_DEFAULTS, rows="pairs")
    train.add_argument(
        "--seed",
        type=seed,
        default=TRAIN_DEFAULTS.seed,
        help="seeds the init and the epochs' permutations",
    )
    add_recipe_argument(train)
    add_precision_argument(train)
    add_devices_argument(train)
    add_data_placement_arguments(train)
    add_distributed_arguments(train)
    add_tensorboard_argument(train)
    add_matmul_precision_argument(train)
    train.add_argument(
        "--checkpoint-every",
        type=positive_int,
        default=CLIP_SCHEDULE.checkpoint_every,
        help="write checkpoints/last.npz every N epochs, and at the end",
    )
    train.add_argument("--resume", action="store_true", help="continue the run in --out")
    train.add_argument("--drop-nonfinite", action="store_true", help="skip rows with NaN/Inf")
    train.add_argument(
        "--clamp-logit-scale",
        action="store_true",
        help="clamp the logit scale at ln(100) after each step (open_clip)",
    )
    train.add_argument(
        "--hidden-dim",
        type=positive_int,
        default=MAPPING_DEFAULTS.hidden_dim,
        help="mapping-net width (the paper: 1024)",
    )
    train.add_argument(
        "--num-layers",
        type=layer_count,
        default=MAPPING_DEFAULTS.num_layers,
        help="equalized-LR layers per mapping net (the paper: 10)",
    )
    train.set_defaults(handler=run_train_clip)

    evaluate = subparsers.add_parser("eval-clip", help="retrieval metrics of a CLIP run, as JSON")
    evaluate.add_argument("--run", required=True, help="finished train-clip run directory")
    evaluate.add_argument(
        "--data",
        required=True,
        help=array_input_help("paired dataset: audio (N,527), video (N,512)"),
    )
    evaluate.add_argument("--drop-nonfinite", action="store_true", help="skip rows with NaN/Inf")
    evaluate.set_defaults(handler=run_eval_clip)

    embed = subparsers.add_parser("embed", help="project a dataset with a CLIP run")
    embed.add_argument("--run", required=True, help="finished train-clip run directory")
    embed.add_argument(
        "--data",
        required=True,
        help=array_input_help("paired dataset: audio (N,527), video (N,512)"),
    )
    embed.add_argument(
        "--out", required=True, help="output .npz (or .pt): audio and video (N, 512) embeddings"
    )
    embed.add_argument("--drop-nonfinite", action="store_true", help="skip rows with NaN/Inf")
    embed.set_defaults(handler=run_embed)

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


def clip_config_from_args(args) -> tuple[ClipConfig, TrainConfig]:
    from jaxclip.clip.run import small_variant

    config = small_variant(
        ClipConfig(clamp_logit_scale=args.clamp_logit_scale),
        hidden_dim=args.hidden_dim,
        num_layers=args.num_layers,
    )
    optim = OptimConfig(learning_rate=args.lr, weight_decay=args.weight_decay)
    return config, TrainConfig(
        batch_size=args.batch_size,
        seed=args.seed,
        optim=optim,
        recipe=args.recipe,
        precision=args.precision,
        matmul_precision=args.matmul_precision,
    )


def run_train_clip(args) -> int:
    from jaxclip.clip.run import train_clip_run

    config, train_config = clip_config_from_args(args)
    train = load_pairs(
        args.train, audio_dim=AST_LOGITS_DIM, drop_nonfinite=args.drop_nonfinite, mapped=True
    )
    train_fingerprint = start_training(args, train, train_config.batch_size, MIN_PARTIAL_CLIP_ROWS)
    val = None
    if args.val:
        val = load_pairs(args.val, audio_dim=AST_LOGITS_DIM, drop_nonfinite=args.drop_nonfinite)
    train_clip_run(
        args.out, config, train_config, train, val, **run_options(args, train_fingerprint)
    )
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
    from pathlib import Path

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
    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        raise UserInputError(f"{out}: exists and is not a directory")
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
