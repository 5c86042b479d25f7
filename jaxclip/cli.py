"""The ``steve-audio`` command line: subcommands registered by each package."""

import argparse
import os
import sys

from jaxclip.errors import TrainingDivergedError, UserInputError


def build_parser() -> argparse.ArgumentParser:
    from experiments import commands as experiment_commands
    from jaxclip import commands as clip_commands
    from policy_bridge import commands as bridge_commands
    from prior import commands as prior_commands

    parser = argparse.ArgumentParser(
        prog="steve-audio",
        description="Train the STEVE-Audio Audio-Video CLIP and prior in pure JAX.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for package in (clip_commands, prior_commands, bridge_commands, experiment_commands):
        package.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args) or 0
    except UserInputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # An output path we cannot write: a file in the way, no space...
        where = f"{error.filename}: " if error.filename else ""
        print(f"error: {where}{error.strerror or error}", file=sys.stderr)
        return 2
    except TrainingDivergedError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            "interrupted; a run continues from its last checkpoint with --resume", file=sys.stderr
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
