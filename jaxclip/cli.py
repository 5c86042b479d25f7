"""The ``steve-audio`` command line: subcommands registered by each package."""

import argparse
import os
import sys
import warnings

from jaxclip.errors import TrainingDivergedError, UserInputError


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse's errors as one ``error:`` line (exit code 2), like every other bad input."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from experiments import commands as experiment_commands
    from jaxclip import commands as clip_commands
    from policy_bridge import commands as bridge_commands
    from prior import commands as prior_commands

    parser = OneLineErrorParser(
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
    import jax

    from jaxclip import enable_fast_cpu_prng

    # Every command's float32 matmuls are full float32, as torch's are, unless a training
    # run records otherwise (--matmul-precision); JAX's GPU default is TF32-like.
    jax.config.update("jax_default_matmul_precision", "highest")
    # Same bits, fewer passes: every run's PRNG draws (the prior's noise each step, the
    # epochs' permutations) take one fused pass on CPU instead of a rolled loop.
    enable_fast_cpu_prng()
    # Library warnings (torch, numpy overflow) are held back: shown after a success, dropped
    # when the command fails, so a failure prints its one error line and nothing else.
    with warnings.catch_warnings(record=True) as caught:
        code = _run(args)
    if code == 0:
        for warning in caught:
            warnings.showwarning(
                warning.message, warning.category, warning.filename, warning.lineno
            )
    return code


def _run(args) -> int:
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
