"""The ``steve-audio`` parser: one subcommand per command, registered by each group's module."""

import argparse

from experiments.cli.arguments import OneLineErrorParser
from jaxclip import __version__


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, unless the help already gives it in
    brackets; flags (off by default), required options and those without a default have none
    to show."""

    def _get_help_string(self, action):
        help_text = action.help or ""
        default = action.default
        shown = not (default is None or default is False or default in ([], argparse.SUPPRESS))
        if action.option_strings and shown and not action.required and "(default" not in help_text:
            help_text += " (default: %(default)s)"
        return help_text


def build_parser() -> argparse.ArgumentParser:
    from experiments.cli import bench, bridge, clip, dataset, demo, inspect, prior, sweep

    parser = OneLineErrorParser(
        prog="steve-audio",
        description="Train the STEVE-Audio Audio-Video CLIP and prior in pure JAX.",
        formatter_class=DefaultsHelpFormatter,
        old_spellings=[dataset.OLD_MERGE],
    )
    parser.add_argument("--version", action="version", version=f"steve-audio {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (clip, prior, bridge, inspect, dataset, demo, sweep, bench):
        group.register(subparsers)
    _describe_commands(subparsers)
    return parser


def _describe_commands(subparsers) -> None:
    """Each subcommand's --help (a sub-command's too: ``bench clip``) opens with the line its
    parent's --help lists for it, and shows every default."""
    for listed in subparsers._choices_actions:
        command = subparsers.choices[listed.dest]
        command.description = command.description or listed.help
        command.formatter_class = DefaultsHelpFormatter
        for action in command._actions:
            if isinstance(action, argparse._SubParsersAction):
                _describe_commands(action)
