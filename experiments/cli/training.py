"""What train-clip and train-prior do alike between loading their data and training."""

from jaxclip.data.pairs import fingerprint
from jaxclip.parallel.distributed import run_agreement, start_distributed
from jaxclip.train.recipe import require_min_rows
from jaxclip.train.scalars import check_scalar_dir


def start_training(args, train: dict, batch_size: int, min_partial_rows: int = 1) -> str:
    """Checks the training set against the recipe, and starts the multi-process runtime once
    every process agrees on the flags and the data; returns the data's fingerprint. Called
    before anything touches a device: the loading before it is numpy's alone."""
    require_min_rows(train, batch_size, args.train, args.recipe, min_partial_rows)
    check_scalar_dir(args.tensorboard)
    train_fingerprint = fingerprint(train)
    start_distributed(args, run_agreement(args, train_fingerprint))
    return train_fingerprint


def run_options(args, data_fingerprint: str) -> dict:
    """The keyword arguments of ``train_clip_run`` and ``train_prior_run`` that come from the
    shared flags."""
    return {
        "epochs": args.epochs,
        "checkpoint_every": args.checkpoint_every,
        "resume": args.resume,
        "devices": args.devices,
        "data_on": args.data_on,
        "device_data_budget": args.device_data_budget,
        "data_fingerprint": data_fingerprint,
        "tensorboard_dir": args.tensorboard,
    }
