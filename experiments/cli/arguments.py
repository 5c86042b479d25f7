"""Argument types shared by the subcommands: each rejects bad values with a one-line error."""

import argparse
import math
import re
import sys

from jaxclip.parallel.distributed import DistributedOptions
from jaxclip.train.config import MAX_INT, MAX_SEED

# Every form jaxclip.data.pairs.load_arrays reads, named once for each command's help.
ARRAY_INPUTS = (
    "an .npz, a torch .pt/.pth dict of tensors, a build-dataset DS/ directory, "
    "or a directory of .npy files (audio.npy, video.npy, ...)"
)


def array_input_help(contents: str) -> str:
    """One line of help for a dataset argument: what it must hold and every form it may take."""
    return f"{contents}; given as {ARRAY_INPUTS}"


def bounded_int(text: str, low: int, high: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text}") from None
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"must be {what} in [{low}, {high}], got {text}")
    return value


def positive_int(text: str) -> int:
    return bounded_int(text, 1, MAX_INT, "a positive integer")


def non_negative_int(text: str) -> int:
    return bounded_int(text, 0, MAX_INT, "an integer >= 0")


def seed(text: str) -> int:
    return bounded_int(text, 0, MAX_SEED, "an integer seed")


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def flag_of(field: str) -> str:
    """The flag that sets a config field: ``batch_size`` is ``--batch-size``."""
    return "--" + field.replace("_", "-")


def typed_command(name: str) -> str:
    """A command as a user types it: ``merge_dataset`` is ``steve-audio merge-dataset``."""
    return "steve-audio " + name.replace("_", "-")


def positive_float(text: str) -> float:
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def non_negative_float(text: str) -> float:
    value = finite_float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def add_tensorboard_argument(parser) -> None:
    parser.add_argument(
        "--tensorboard",
        metavar="DIR",
        help="also write each epoch's metrics as TensorBoard scalars under DIR (needs the "
        "tensorboard extra: pip install 'steve-audio[tensorboard]')",
    )


SIZE_UNITS = {"": 1, "B": 1, "KB": 1024, "MB": 1024**2, "GB": 1024**3, "TB": 1024**4}


def byte_size(text: str) -> int:
    """``1MB``, ``256MB``, ``4GB``, ``1.5GB``, or a plain byte count; units are powers of 1024
    (``MiB`` and friends are accepted too)."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?i?B?)\s*", text, flags=re.IGNORECASE)
    unit = match[2].upper().replace("I", "") if match else None
    if not match or unit not in SIZE_UNITS or float(match[1]) <= 0:
        raise argparse.ArgumentTypeError(f"expected a size such as 256MB or 4GB, got {text!r}")
    return int(float(match[1]) * SIZE_UNITS[unit])


def add_data_placement_arguments(parser) -> None:
    from jaxclip.train.host_epoch import DATA_ON, DEFAULT_DATA_ON

    parser.add_argument(
        "--data-on",
        choices=DATA_ON,
        default=DEFAULT_DATA_ON,
        help="device: the dataset lives on the devices; host: it stays in host memory (or "
        "memory-mapped from a directory of .npy files) and is streamed in chunks of steps; "
        "auto (default): host when it exceeds --device-data-budget",
    )
    parser.add_argument(
        "--device-data-budget",
        type=byte_size,
        default=None,
        help="device memory the dataset may use, e.g. 256MB or 4GB (default: half of an "
        "accelerator's memory; 2GB on CPU); host streaming sizes its chunks to fit",
    )


def add_devices_argument(parser) -> None:
    parser.add_argument(
        "--devices",
        type=positive_int,
        default=None,
        help="data parallel over this many local devices (default: all); the batch is split "
        "over them and the math is that of one device",
    )


def add_distributed_arguments(parser) -> None:
    parser.add_argument(
        "--coordinator",
        help="HOST:PORT of process 0: start the multi-process runtime (default: only when a "
        "cluster environment such as SLURM's names more than one task)",
    )
    parser.add_argument("--num-processes", type=positive_int, help="with --coordinator")
    parser.add_argument("--process-id", type=non_negative_int, help="with --coordinator: 0 .. N-1")
    parser.add_argument(
        "--coordinator-timeout",
        type=positive_int,
        default=DistributedOptions.coordinator_timeout,
        help="seconds to wait for every process to join before giving up",
    )


def add_training_command(subparsers, name: str, helptext: str, train: str, val: str):
    """A training command's parser with its data and its run directory: ``--train`` and
    ``--val`` (``train`` and ``val`` describe them) and ``--out``."""
    parser = subparsers.add_parser(name, help=helptext)
    parser.add_argument("--train", required=True, help=array_input_help(train))
    parser.add_argument("--val", help=array_input_help(val))
    parser.add_argument("--out", required=True, help="run directory")
    return parser


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse's errors as one ``error:`` line (exit code 2), like every other bad input.

    ``old_spellings``: ``(command, option, new command)`` rows; ``command ... option ...`` is
    parsed as ``new command ...`` without the option, with ``old_spelling`` set, so the new
    command's own parser refuses what it does not take."""

    def __init__(self, *args, old_spellings=(), **kwargs):
        super().__init__(*args, **kwargs)
        self.old_spellings = tuple(old_spellings)

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an option no command takes is named by the deepest command
        parsed (``steve-audio bench stream``), whose ``--help`` lists what it does take."""
        args = [str(arg) for arg in (sys.argv[1:] if args is None else args)]
        args, old = self._new_spelling(args)
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            self._deepest(parsed).error(f"unrecognized arguments: {' '.join(extras)}")
        if old:
            parsed.old_spelling = True
        return parsed

    def _new_spelling(self, args: list[str]) -> tuple[list[str], bool]:
        for command, option, new in self.old_spellings:
            if args[:1] == [command] and option in args:
                rest = args[1:]
                rest.remove(option)
                return [new, *rest], True
        return args, False

    def _deepest(self, parsed):
        parser = self
        while True:
            chosen = [
                action.choices[getattr(parsed, action.dest)]
                for action in parser._actions
                if isinstance(action, argparse._SubParsersAction)
                and getattr(parsed, action.dest, None) in action.choices
            ]
            if not chosen:
                return parser
            parser = chosen[0]


def parse_command(register, argv) -> argparse.Namespace:
    """``argv`` parsed as the command that ``register`` adds, with every default filled in as
    for a user who types it: how the demo runs the other commands."""
    parser = OneLineErrorParser(prog="steve-audio")
    register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args([str(arg) for arg in argv])
