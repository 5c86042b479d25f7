"""Settings as data: each kind of run declares its settings in one table.

A ``Setting`` is a name, where it lives in the kind's configs (dotted paths from the kind's
fields, plus ``schedule``), its type, its check, what it is to a compiled program (``role``),
whether a sweep may vary it, and its help. A kind's ``SettingsTable`` gives everything else:
the defaults (read from the config dataclasses), a kind built from settings, ``hyper_of``,
a sweep's group keys. The command line's flags (``experiments/cli/settings_flags.py``) and a
sweep spec's validation (``experiments/sweep/spec.py``) read the same table and the same
checks, so a new setting is one row.
"""

import dataclasses
import math
from collections.abc import Iterator, Mapping
from typing import Any

from jaxclip.nn.layers import PRECISIONS
from jaxclip.train.config import MATMUL_PRECISIONS, MAX_INT, MAX_SEED, RECIPES

# What a setting is to a compiled program:
TRACED = "traced"  # an input of the program: trials differing in it share one program;
STATE = "state"  # the initial state or a trial's schedule: free per trial, not in the program;
STATIC = "static"  # a constant of the program (a shape, a branch): trials differ as groups.
ROLES = (TRACED, STATE, STATIC)


class SettingError(ValueError):
    """A value a setting's check refuses; the message completes ``"<name> <message>"``."""


@dataclasses.dataclass(frozen=True)
class Interval:
    """A number in ``[low, high]`` (either end open or absent); integers also fit a float one.
    ``what`` names the interval in an error (``a positive integer``), ``why`` replaces it
    for a value above ``high`` (a reason, not only a bound)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    what: str = ""
    why: str = ""

    def complaint(self, value) -> str | None:
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be a finite number, got {value!r}"
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return f"must be {self.describe()}, got {value!r}"
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            return f"must be {self.why or self.describe()}, got {value!r}"
        return None

    def describe(self) -> str:
        if self.what:
            return self.what
        low = "(-inf" if self.low is None else f"{'(' if self.low_open else '['}{self.low:g}"
        high = "inf)" if self.high is None else f"{self.high:g}{')' if self.high_open else ']'}"
        return f"in {low}, {high}"


@dataclasses.dataclass(frozen=True)
class Choices:
    """One of a fixed set of values."""

    values: tuple

    def complaint(self, value) -> str | None:
        if value not in self.values:
            return f"must be one of {', '.join(map(str, self.values))}, got {value!r}"
        return None

    def describe(self) -> str:
        return ", ".join(map(str, self.values))


@dataclasses.dataclass(frozen=True)
class AnyValue:
    """Any value of the setting's type (a float: any finite one)."""

    def complaint(self, value) -> str | None:
        return Interval().complaint(value)

    def describe(self) -> str:
        return "any"


@dataclasses.dataclass(frozen=True)
class Setting:
    name: str
    paths: tuple[str, ...]  # "train_config.optim.learning_rate"; several paths move together.
    type: type  # bool, int, float or str.
    check: Interval | Choices | AnyValue
    role: str  # One of ROLES.
    sweepable: bool
    help: str

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"{self.name}: role must be one of {ROLES}, got {self.role!r}")
        if not self.paths:
            raise ValueError(f"{self.name}: a setting needs a place in the configs")

    def checked(self, value):
        """``value`` if the check accepts it (an int made a float for a float setting);
        else ``SettingError``. The value must already have the setting's type (``typed``)."""
        complaint = self.check.complaint(value)
        if complaint:
            raise SettingError(complaint)
        return value

    def typed(self, value):
        """``value`` as the setting's type, where it is that type already (an int is a fine
        float, a bool is not an int); else ``SettingError``."""
        if self.type is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        if not isinstance(value, self.type) or (self.type is not bool and isinstance(value, bool)):
            raise SettingError(
                f"must be {self.type.__name__}, got {value!r} ({type(value).__name__})"
            )
        return value

    def parsed(self, text: str):
        """A command line's ``text`` as a checked value of the setting."""
        try:
            value = self.type(text)
        except ValueError:
            # Only int() and float() refuse a text: bool() and str() take any.
            what = "an integer" if self.type is int else "a number"
            raise SettingError(f"must be {what}, got {text}") from None
        return self.checked(value)


def read_path(root, path: str):
    """The value at a dotted ``path`` of attributes below ``root``."""
    for part in path.split("."):
        root = getattr(root, part)
    return root


def replace_path(root, path: str, value):
    """``root`` with the value at a dotted ``path`` replaced, each dataclass on the way
    replaced in turn (``dataclasses.replace``)."""
    head, _, rest = path.partition(".")
    inner = value if not rest else replace_path(getattr(root, head), rest, value)
    return dataclasses.replace(root, **{head: inner})


@dataclasses.dataclass(frozen=True)
class SettingsTable:
    """A kind's settings (in the order its command's flags show them) and its default
    configs: the kind's own fields by name, and ``schedule`` (``jaxclip.train.config
    .Schedule``)."""

    settings: tuple[Setting, ...]
    defaults: Any  # A frozen dataclass whose fields are the roots the paths start from.

    def __post_init__(self):
        names = [setting.name for setting in self.settings]
        if len(set(names)) != len(names):
            raise ValueError(f"a setting is declared twice: {names}")
        for setting in self.settings:
            for path in setting.paths:
                read_path(self.defaults, path)  # A path that leads nowhere fails here.

    def __iter__(self) -> Iterator[Setting]:
        return iter(self.settings)

    def __getitem__(self, name: str) -> Setting:
        for setting in self.settings:
            if setting.name == name:
                return setting
        raise KeyError(name)

    def __contains__(self, name: str) -> bool:
        return any(setting.name == name for setting in self.settings)

    def names(self) -> tuple[str, ...]:
        return tuple(setting.name for setting in self.settings)

    def default_values(self) -> dict:
        """Every setting's default: the value at its first path in the default configs."""
        return {s.name: read_path(self.defaults, s.paths[0]) for s in self.settings}

    def configs(self, values: Mapping[str, Any]):
        """The default configs with each of ``values`` (settings by name) put at its paths."""
        configs = self.defaults
        for name, value in values.items():
            for path in self[name].paths:
                configs = replace_path(configs, path, value)
        return configs

    def hyper_of(self, configs) -> dict:
        """The traced settings' values in ``configs`` (or in a kind, whose fields are the
        same roots): what a program takes as its inputs."""
        return {s.name: read_path(configs, s.paths[0]) for s in self.settings if s.role == TRACED}

    def group_names(self) -> tuple[str, ...]:
        """The settings that trials of one compiled program must share: the static ones a
        sweep may vary (the others are equal for a whole sweep)."""
        return tuple(s.name for s in self.settings if s.role == STATIC and s.sweepable)

    def sweepable(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.settings if s.sweepable)


def kind_fields(configs) -> dict:
    """A kind's constructor arguments from a table's configs: every root but ``schedule``."""
    return {
        f.name: getattr(configs, f.name)
        for f in dataclasses.fields(configs)
        if f.name != "schedule"
    }


class DeclaredSettings:
    """What a kind of run (a frozen dataclass of its table's roots) takes from its
    ``settings`` table: its traced settings' values, the program's inputs."""

    settings: SettingsTable

    def hyper_of(self) -> dict:
        return self.settings.hyper_of(self)


def config_roots(**configs):
    """The default configs of a table: a frozen dataclass with one field per root."""
    fields = [(name, type(config)) for name, config in configs.items()]
    return dataclasses.make_dataclass("Configs", fields, frozen=True)(**configs)


def kind_of(kind_type, table: SettingsTable, values: Mapping[str, Any]):
    """A kind (``kind_type``, a dataclass of the table's roots but ``schedule``) with
    ``values`` (settings by name) in place of the defaults."""
    return kind_type(**kind_fields(table.configs(values)))


# Checks more than one setting takes.
POSITIVE_INT = Interval(1, MAX_INT, what=f"a positive integer in [1, {MAX_INT}]")
POSITIVE = Interval(0, low_open=True, what="a positive number")
NON_NEGATIVE = Interval(0, what=">= 0")
DECAY_RATE = Interval(0, 1, high_open=True)  # Adam's b1 and b2.


def schedule_settings(rows: str, sweep_epochs: bool) -> tuple[Setting, ...]:
    """How long and on what batches every kind trains, and AdamW's rate and decay."""
    return (
        Setting(
            "epochs",
            ("schedule.epochs",),
            int,
            POSITIVE_INT,
            STATE,
            sweep_epochs,
            "passes over the training set",
        ),
        Setting(
            "batch_size",
            ("train_config.batch_size",),
            int,
            POSITIVE_INT,
            STATIC,
            True,
            f"{rows} per step",
        ),
        Setting(
            "lr",
            ("train_config.optim.learning_rate",),
            float,
            POSITIVE,
            TRACED,
            True,
            "AdamW learning rate",
        ),
        Setting(
            "weight_decay",
            ("train_config.optim.weight_decay",),
            float,
            NON_NEGATIVE,
            TRACED,
            True,
            "AdamW decoupled weight decay, on every parameter",
        ),
    )


def seed_setting(helptext: str) -> Setting:
    check = Interval(0, MAX_SEED, what=f"an integer seed in [0, {MAX_SEED}]")
    return Setting("seed", ("train_config.seed",), int, check, STATE, True, helptext)


def run_settings() -> tuple[Setting, ...]:
    """What every kind's run fixes for a whole sweep: its recipe, its matmuls, its
    checkpoints."""
    return (
        Setting(
            "recipe",
            ("train_config.recipe",),
            str,
            Choices(RECIPES),
            STATIC,
            False,
            "default: ours (see README); original: what the released training code did",
        ),
        Setting(
            "precision",
            ("train_config.precision",),
            str,
            Choices(PRECISIONS),
            STATIC,
            False,
            "what the training matmuls read: float32 (the recipe, default) or bf16 (bf16 "
            "operands, float32 accumulation and master weights; reaches AMX on CPU)",
        ),
        Setting(
            "matmul_precision",
            ("train_config.matmul_precision",),
            str,
            Choices(MATMUL_PRECISIONS),
            STATIC,
            False,
            "precision of the training step's float32 matmuls: highest (default, full float32 "
            "as torch), high or default (TF32-like on GPUs)",
        ),
        Setting(
            "checkpoint_every",
            ("schedule.checkpoint_every",),
            int,
            POSITIVE_INT,
            STATE,
            False,
            "write checkpoints/last.npz every N epochs, and at the end",
        ),
    )


def adam_settings() -> tuple[Setting, ...]:
    """Adam's decay rates: constants of the program, since their bias corrections take
    log(b) in double, as torch does, which a float32 traced b would round (1e-5 relative)."""
    return tuple(
        Setting(
            name,
            (f"train_config.optim.{name}",),
            float,
            DECAY_RATE,
            STATIC,
            True,
            f"AdamW's {which}-moment decay rate (torch's betas[{index}])",
        )
        for index, (name, which) in enumerate((("b1", "first"), ("b2", "second")))
    )


def kind_settings(
    rows: str, seed_help: str, roots, *, sweep_epochs: bool, model_first=(), model_last=()
) -> SettingsTable:
    """A kind's table: the settings every kind has, with its model's own (``model_first``
    before its seed, ``model_last`` after its run's), in its command's order."""
    return SettingsTable(
        (
            *schedule_settings(rows, sweep_epochs),
            *model_first,
            seed_setting(seed_help),
            *run_settings(),
            *model_last,
            *adam_settings(),
        ),
        roots,
    )
