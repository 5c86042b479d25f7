"""A kind's settings table (``jaxclip.train.settings``) as a command's flags: each flag's type
is the setting's own check, its default the config's, its help the table's."""

import argparse

from experiments.cli.arguments import (
    add_data_placement_arguments,
    add_devices_argument,
    add_distributed_arguments,
    add_tensorboard_argument,
    flag_of,
)
from jaxclip.train.settings import Setting, SettingError, SettingsTable


def setting_type(setting: Setting):
    """argparse's ``type`` of a setting: its parse and check, a refusal as argparse's."""

    def parse(text: str):
        try:
            return setting.parsed(text)
        except SettingError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    parse.__name__ = setting.name  # What argparse names in "invalid NAME value".
    return parse


def add_setting_flag(parser, setting: Setting, default) -> None:
    """The flag of ``setting``: a bool is a switch (``--no-...`` too where it defaults on),
    a setting with choices lists them."""
    flag = flag_of(setting.name)
    if setting.type is bool:
        action = "store_true" if default is False else argparse.BooleanOptionalAction
        parser.add_argument(flag, action=action, default=default, help=setting.help)
        return
    choices = getattr(setting.check, "values", None)
    options = {"choices": choices} if choices else {"type": setting_type(setting)}
    parser.add_argument(flag, **options, default=default, help=setting.help)


class SettingFlags:
    """Adds a table's flags to ``parser`` in the table's order, in runs: ``through(name)``
    adds them up to ``name``, so a command can place its own flags between; ``rest()`` adds
    the others. A new setting is a new flag without an edit here."""

    def __init__(self, parser, table: SettingsTable):
        self.parser, self.table = parser, table
        self.defaults = table.default_values()
        self.added = 0

    def through(self, name: str) -> None:
        stop = self.table.names().index(name) + 1
        for setting in self.table.settings[self.added : stop]:
            add_setting_flag(self.parser, setting, self.defaults[setting.name])
        self.added = max(self.added, stop)

    def rest(self) -> None:
        self.through(self.table.names()[-1])


def add_run_arguments(parser, table) -> None:
    """Every flag of train-clip and train-prior after ``--out``: the settings of their kind
    (``table``, a ``jaxclip.train.settings.SettingsTable``, in its order) with how and where
    the run trains placed after ``precision`` and its resume after ``checkpoint_every``."""
    flags = SettingFlags(parser, table)
    flags.through("precision")
    add_devices_argument(parser)
    add_data_placement_arguments(parser)
    add_distributed_arguments(parser)
    add_tensorboard_argument(parser)
    flags.through("checkpoint_every")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--drop-nonfinite", action="store_true", help="skip rows with NaN/Inf")
    flags.rest()


def settings_of(args, table: SettingsTable) -> dict:
    """The table's settings as parsed from the command line, by name."""
    return {name: getattr(args, name) for name in table.names()}


ROLE_WORDS = {
    "traced": "a program input",
    "state": "per trial (initial state, schedule)",
    "static": "fixes the program (a sweep group)",
}


def settings_markdown(table: SettingsTable) -> str:
    """The table of ``table``'s settings that docs/reference.md shows, one row per setting:
    the flag and spec key, its default, its check, what it is to the program, whether a sweep
    may vary it. A test compares the page with this."""
    defaults = table.default_values()
    lines = [
        "| flag | spec key | default | values | in the program | sweep axis |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for setting in table:
        values = "true, false" if setting.type is bool else setting.check.describe()
        if values == "any":
            values = f"any {setting.type.__name__}"
        lines.append(
            f"| `{flag_of(setting.name)}` | `{setting.name}` | `{_shown(defaults[setting.name])}` "
            f"| {values} | {ROLE_WORDS[setting.role]} | {'yes' if setting.sweepable else 'no'} |"
        )
    return "\n".join(lines)


def _shown(value) -> str:
    """A default as a spec writes it: TOML's ``true``/``false`` for a switch."""
    return str(value).lower() if isinstance(value, bool) else str(value)
