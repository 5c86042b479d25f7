"""``--help`` says what every command and option does and shows each default; ``--version``."""

import argparse
import re
import tomllib

import pytest

from experiments.cli.parser import DefaultsHelpFormatter, build_parser
from tests.import_rules import ROOT


def subcommands() -> dict[str, argparse.ArgumentParser]:
    (action,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def options(parser):
    quiet = (argparse._HelpAction, argparse._VersionAction)
    return [action for action in parser._actions if not isinstance(action, quiet)]


def shown_help(action) -> str:
    """An option's help as ``--help`` prints it, its %-placeholders filled."""
    text = DefaultsHelpFormatter("steve-audio")._get_help_string(action)
    return text % {"default": action.default, "choices": action.choices}


def test_every_command_and_option_says_what_it_does():
    commands = subcommands()
    assert len(commands) == 17
    for name, parser in commands.items():
        assert parser.description, name
        for action in options(parser):
            assert action.help and action.help.strip(), (name, action.dest)


def test_every_default_is_shown_once():
    checked = 0
    for name, parser in subcommands().items():
        for action in options(parser):
            text = shown_help(action)
            assert text.count("(default") <= 1, (name, action.dest, text)
            default = action.default
            if action.required or default is None or default is False or default == []:
                continue
            assert str(default) in text or "default" in text, (name, action.dest, text)
            checked += 1
    assert checked > 60


@pytest.mark.parametrize(
    ("command", "shown"),
    [
        # The paper's AV-CLIP recipe and the original prior script's (REFERENCE §1, §2).
        (
            "train-clip",
            ["(default: 100)", "(default: 1024)", "(default: 0.001)", "(default: 0.01)"],
        ),
        ("train-prior", ["(default: 500)", "(default: 2048)", "(default: 0.0001)"]),
        ("build-dataset", ["(default: 64)", "(default: auto)"]),
    ],
)
def test_help_prints_the_recipe_defaults(cli, command, shown):
    result = cli(command, "--help")
    assert result.code == 0
    text = re.sub(r"\s+", " ", result.out)
    for fragment in shown:
        assert fragment in text, fragment


def test_the_top_level_help_lists_each_command_with_its_description(cli):
    listed = cli("--help").out
    for name, parser in subcommands().items():
        assert re.search(rf"^    {re.escape(name)}\b", listed, re.M), name
        assert parser.description.split()[0] in listed


def test_version_is_the_package_version(cli):
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    result = cli("--version")
    assert result.code == 0
    assert result.out.strip() == f"steve-audio {version}"
