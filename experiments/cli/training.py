"""What train-clip and train-prior do alike: the
checks before any device is touched, and the run of their kind."""

import sys

from experiments.cli.arguments import flag_of
from jaxclip.data.pairs import fingerprint
from jaxclip.parallel.distributed import DistributedOptions, start_distributed
from jaxclip.train.epoch import require_min_rows
from jaxclip.train.kind import RunKind
from jaxclip.train.scalars import check_scalar_dir


def train_from_args(args, kind: RunKind, load) -> None:
    """Loads ``--train`` (``load(path, mapped)``; memory-mapped where it can be), checks it and
    starts the processes (``start_training``), loads ``--val`` and trains the run of ``kind``
    in ``--out``."""
    from jaxclip.train.run import train_run

    train = load(args.train, True)
    train_fingerprint = start_training(
        args, train, kind.train_config.batch_size, kind.min_partial_rows
    )
    val = load(args.val, False) if args.val else None
    train_run(kind, args.out, train, val, **run_options(args, train_fingerprint))


def start_training(args, train: dict, batch_size: int, min_partial_rows: int = 1) -> str:
    """Checks the training set against the recipe, and starts the multi-process runtime once
    every process agrees on the flags and the data; returns the data's fingerprint. Called
    before anything touches a device: the loading before it is numpy's alone."""
    require_min_rows(train, batch_size, args.train, args.recipe, min_partial_rows)
    check_scalar_dir(args.tensorboard)
    train_fingerprint = fingerprint(train)
    start_distributed(distributed_options(args), run_agreement(args, train_fingerprint))
    warning = bf16_warning(args.precision)
    if warning:
        print(warning, file=sys.stderr)
    return train_fingerprint


# Flags that differ between the processes of one run by design, or name files that may sit
# at other paths on other hosts (the data's content is compared instead).
PER_PROCESS_FLAGS = ("process_id", "coordinator", "coordinator_timeout", "handler", "out")
PATH_FLAGS = ("train", "val")


def distributed_options(args) -> DistributedOptions:
    return DistributedOptions(
        coordinator=args.coordinator,
        num_processes=args.num_processes,
        process_id=args.process_id,
        coordinator_timeout=args.coordinator_timeout,
    )


def run_agreement(args, data_fingerprint: str) -> dict:
    """What every process of a run must share, by the names a difference is told by: its
    flags (the per-process ones aside), its training data's fingerprint and whether it has
    validation data."""
    flags = {
        flag_of(name): value
        for name, value in vars(args).items()
        if name not in PER_PROCESS_FLAGS + PATH_FLAGS
    }
    return {**flags, "data fingerprint": data_fingerprint, "--val": args.val is not None}


def bf16_warning(precision: str, probe=None) -> str | None:
    """The line that warns, at the start of a run, of ``--precision bf16`` training slower
    than float32 on this host, or None. A CPU without native bf16 products (AVX2, no AMX)
    multiplies bf16 no faster than float32, so a bf16 run only adds the conversions of every
    layer; a short product of each (``probe``: ``xla_bf16_probe``) tells."""
    import jax

    if precision != "bf16" or jax.default_backend() != "cpu":
        return None
    from jaxclip.parallel.product_rate import xla_bf16_probe

    faster, bf16, float32 = (probe or xla_bf16_probe)()
    if faster:
        return None
    return (
        f"warning: --precision bf16 will train slower than float32 here: XLA's bf16 products "
        f"run at {bf16 / 1e9:.0f} GFLOP/s on this CPU against {float32 / 1e9:.0f} in float32 "
        "(measured just now), so the conversions of every layer are not repaid; --precision "
        "float32 is the faster choice on this host"
    )


def run_options(args, data_fingerprint: str) -> dict:
    """The keyword arguments of ``jaxclip.train.run.train_run`` that come from the shared
    flags."""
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
