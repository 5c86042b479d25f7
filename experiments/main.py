"""The ``steve-audio`` entry point: parse, run the command, turn bad input into one line."""

import os
import sys
import warnings

from experiments.cli.arguments import flag_of, typed_command
from experiments.cli.parser import build_parser
from jaxclip.errors import TrainingDivergedError, UserInputError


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
    except UserInputError as error:  # The settings it names, as the flags that set them.
        print(f"error: {error.render(flag_of, typed_command)}", file=sys.stderr)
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
