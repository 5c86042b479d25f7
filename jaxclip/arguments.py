"""Argument types shared by the subcommands: each rejects bad values with a one-line error."""

import argparse
import math


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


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


def add_precision_argument(parser, default: str | None = "float32") -> None:
    from jaxclip.layers import PRECISIONS

    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=default,
        help="what the training matmuls read: float32 (the recipe, default) or bf16 (bf16 "
        "operands, float32 accumulation and master weights; reaches AMX on CPU)",
    )


def add_matmul_precision_argument(parser) -> None:
    from jaxclip.config import MATMUL_PRECISIONS

    parser.add_argument(
        "--matmul-precision",
        choices=MATMUL_PRECISIONS,
        default="highest",
        help="precision of the training step's float32 matmuls: highest (default, full float32 "
        "as torch), high or default (TF32-like on GPUs)",
    )


def add_devices_argument(parser) -> None:
    parser.add_argument(
        "--devices",
        type=positive_int,
        default=None,
        help="data parallel over this many local devices (default: all); the batch is split "
        "over them and the math is that of one device",
    )


def add_recipe_argument(parser) -> None:
    from jaxclip.config import RECIPES

    parser.add_argument(
        "--recipe",
        choices=RECIPES,
        default="default",
        help="default: ours (see README); original: what the released training code did",
    )
