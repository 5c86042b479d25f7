"""Subcommands of the prior: prior-data, train-prior, eval-prior, predict-goal."""

import json
import sys

import numpy as np

from experiments.cli.arguments import (
    add_training_command,
    array_input_help,
    positive_int,
    seed,
)
from experiments.cli.settings_flags import add_run_arguments, settings_of
from experiments.cli.training import train_from_args
from jaxclip.data.pairs import (
    AST_LOGITS_DIM,
    load_conditions,
    load_pairs,
)
from jaxclip.fileio import save_arrays
from jaxclip.train.settings import kind_of
from prior.data import PRIOR_AUDIO_HINT, load_prior_pairs
from prior.evaluate import MODES
from prior.training import PRIOR_SETTINGS, PriorRun

# The help of --train and --val.
DATA_HELP = (
    "prior dataset from prior-data: audio (N,512), video (N,512)",
    "held-out prior dataset; picks the best epoch",
)


def register(subparsers) -> None:
    data = subparsers.add_parser("prior-data", help="build the prior's dataset with a CLIP run")
    data.add_argument("--clip", required=True, help="finished train-clip run directory")
    data.add_argument(
        "--data", required=True, help=array_input_help("AV-CLIP dataset: audio (N,527), video")
    )
    data.add_argument("--out", required=True, help="prior dataset: audio (N,512), video (N,512)")
    data.add_argument("--drop-nonfinite", action="store_true", help="skip rows with NaN/Inf")
    data.set_defaults(handler=run_prior_data)

    train = add_training_command(subparsers, "train-prior", "train the CVAE prior", *DATA_HELP)
    add_run_arguments(train, PRIOR_SETTINGS)
    train.set_defaults(handler=run_train_prior)

    for name, helptext in (
        ("eval-prior", "metrics of a prior run, as JSON"),
        ("predict-goal", "visual goals for audio-CLIP embeddings"),
    ):
        command = subparsers.add_parser(name, help=helptext)
        command.add_argument("--run", required=True, help="finished train-prior run directory")
        command.add_argument(
            "--data", required=True, help=array_input_help("prior dataset: audio (N,512)")
        )
        command.add_argument(
            "--mode",
            choices=MODES,
            default="stochastic" if name == "predict-goal" else "deterministic",
            help="z = 0, or z ~ N(0, I) (seeded by --seed), as the originals sample it",
        )
        command.add_argument(
            "--samples",
            type=positive_int,
            default=1,
            help="stochastic mode: average the decodings of K draws",
        )
        command.add_argument("--seed", type=seed, default=0, help="seeds z where it is drawn")
        command.add_argument("--drop-nonfinite", action="store_true", help="skip rows with NaN/Inf")
        if name == "predict-goal":
            command.add_argument("--out", required=True, help="G.npz with goal (N,512)")
    subparsers.choices["eval-prior"].set_defaults(handler=run_eval_prior)
    subparsers.choices["predict-goal"].set_defaults(handler=run_predict_goal)


def run_prior_data(args) -> int:
    from jaxclip.clip.run import load_clip_run
    from jaxclip.clip.training import embed_dataset

    config, _, state, _ = load_clip_run(args.clip)
    data = load_pairs(args.data, audio_dim=AST_LOGITS_DIM, drop_nonfinite=args.drop_nonfinite)
    audio, _ = embed_dataset(state, data, config)
    extras = {key: value for key, value in data.items() if key not in ("audio", "video")}
    save_arrays(args.out, {"audio": audio, "video": data["video"], **extras})
    print(
        f"wrote {args.out}: audio {audio.shape} (audio-CLIP), video {data['video'].shape}"
        + (f", carried {', '.join(sorted(extras))}" if extras else ""),
        file=sys.stderr,
    )
    return 0


def run_train_prior(args) -> int:
    kind = kind_of(PriorRun, PRIOR_SETTINGS, settings_of(args, PRIOR_SETTINGS))
    train_from_args(args, kind, lambda path, mapped: load_prior_pairs(path, args.drop_nonfinite))
    print(f"finished: {args.out} (best epoch in checkpoints/best.npz)", file=sys.stderr)
    return 0


def _load_prior(args):
    from prior.training import load_prior_run

    config, _, params, record = load_prior_run(args.run)
    return config, params, record


def run_eval_prior(args) -> int:
    from prior.evaluate import evaluate_prior

    config, params, record = _load_prior(args)
    data = load_prior_pairs(args.data, args.drop_nonfinite)
    metrics = evaluate_prior(
        params,
        data,
        config,
        record["train_video_mean"],
        mode=args.mode,
        samples=args.samples,
        seed=args.seed,
    )
    print(json.dumps(metrics, sort_keys=True))
    return 0


def run_predict_goal(args) -> int:
    from prior.evaluate import predict_goals

    config, params, _ = _load_prior(args)
    # Goals need only the conditions: a file of audio-CLIP embeddings without video will do.
    data = load_conditions(
        args.data,
        dim=config.condition_dim,
        drop_nonfinite=args.drop_nonfinite,
        hint=PRIOR_AUDIO_HINT,
    )
    goal = predict_goals(
        params, data["audio"], config, mode=args.mode, samples=args.samples, seed=args.seed
    )
    save_arrays(args.out, {"goal": goal.astype(np.float32)})
    print(f"wrote {args.out}: goal {goal.shape}", file=sys.stderr)
    return 0
