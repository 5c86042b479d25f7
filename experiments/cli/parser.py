"""The ``steve-audio`` parser: one subcommand per command, registered by each group's module."""

import argparse

from experiments.cli.arguments import OneLineErrorParser


def build_parser() -> argparse.ArgumentParser:
    from experiments.cli import bench, bridge, clip, dataset, demo, prior, sweep

    parser = OneLineErrorParser(
        prog="steve-audio",
        description="Train the STEVE-Audio Audio-Video CLIP and prior in pure JAX.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (clip, prior, bridge, dataset, demo, sweep, bench):
        group.register(subparsers)
    return parser
