"""Sweep specs: a TOML file naming the kind, the data, base settings and the axes.

```toml
kind = "clip"            # or "prior"
train = "train.npz"
val = "val.npz"          # optional
epochs = 20
lr = 1e-3                # base settings, under the axes' names
[grid]                   # the full Cartesian product
lr = [3e-4, 1e-3, 3e-3]
seed = [0, 1]
[zip]                    # optional: axes that vary together, equal lengths
weight_decay = [0.0, 0.01]
b2 = [0.99, 0.999]
```
Or a search: Optuna asks ``trials`` trials, ``batch`` at a time, from ``[search]``'s
distributions (``experiments/sweep/search.py``), and ``pruner`` may stop the poor ones early:
```toml
sampler = "random"       # random | tpe (a [grid] spec needs none: it is "grid")
trials = 27              # the budget
batch = 9                # trials asked at once and trained together
seed = 0                 # every trial's seed, and the sampler's
pruner = "halving"       # halving | hyperband | median | none (default none)
[search]
lr = { log_uniform = [1e-5, 1e-2] }
hidden_dim = { choice = [512, 1024] }
```
Every bad spec is a one-line error before anything is written.
"""

import itertools
import math
import tomllib
from pathlib import Path

from experiments.sweep.kinds import KINDS
from experiments.sweep.search import read_search
from jaxclip.errors import UserInputError
from jaxclip.train.settings import SettingError, SettingsTable

# Each kind's settings: its run kind's table (``jaxclip.train.settings``), as its command's.
TABLES = {name: kind.settings for name, kind in KINDS.items()}


def checked_value(table: SettingsTable, name: str, value, where: str):
    """``value`` of the setting ``name`` from a spec, typed and checked as the command line
    checks it (the same ``Setting`` functions), or one line that starts with ``where``."""
    setting = table[name]
    try:
        return setting.checked(setting.typed(value))
    except SettingError as error:
        raise UserInputError(f"{where} {name} {error}") from None


# The top-level keys of a search (``experiments/sweep/search.py``); ``seed`` is a setting.
SEARCH_KEYS = ("sampler", "trials", "batch", "pruner")
DEFAULT_MAX_TRIALS = 10_000  # A larger grid is far more often a typo than a plan.


def load_spec(path, max_trials: int = DEFAULT_MAX_TRIALS, tables=None) -> dict:
    """The validated spec: ``kind``, ``train``, ``val``, ``base`` settings, ``axes`` (names in
    spec order) and ``trials`` (name -> full settings). The trials are counted before any is
    made: more than ``max_trials`` is an error. ``tables``: the settings of each kind by
    name (default ``TABLES``)."""
    tables = TABLES if tables is None else tables
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserInputError(f"{path}: file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise UserInputError(f"{path}: not valid TOML ({error})") from None
    kind = raw.get("kind")
    if kind not in tables:
        kinds = " or ".join(repr(name) for name in tables)
        raise UserInputError(f"{path}: kind must be {kinds}, got {kind!r}")
    table = tables[kind]
    sweepable = table.sweepable()
    known = {"kind", "train", "val", "grid", "zip", "search", *SEARCH_KEYS, *table.names()}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise UserInputError(f"{path}: unknown key {unknown[0]!r} for a {kind} sweep")
    search = read_search(raw, table, path)
    for name in ("train", "val"):
        if name in raw and not isinstance(raw[name], str):
            raise UserInputError(f"{path}: {name} must be a file path (a string)")
    if "train" not in raw:
        raise UserInputError(f"{path}: no 'train' data file")
    base = table.default_values()
    for name in base:
        if name in raw:
            base[name] = checked_value(table, name, raw[name], f"{path}:")
    if search:
        return {
            "kind": kind,
            "train": raw["train"],
            "val": raw.get("val"),
            "base": base,
            "axes": list(search["space"]),
            "search": search,
            "trials": {},
        }
    axes = {}
    for section_name in ("grid", "zip"):
        section = raw.get(section_name, {})
        if not isinstance(section, dict):
            raise UserInputError(f"{path}: [{section_name}] must be a table of axes")
        for name, values in section.items():
            if name not in sweepable:
                why = f"not a {kind} setting" if name not in table else "fixed for a whole sweep"
                raise UserInputError(f"{path}: [{section_name}] {name} is not sweepable ({why})")
            if name in axes:
                raise UserInputError(f"{path}: {name} is in both [grid] and [zip]")
            if name in raw:
                raise UserInputError(
                    f"{path}: {name} is both a base setting ({name} = {raw[name]!r}) and an "
                    f"axis of [{section_name}]; keep one"
                )
            if not isinstance(values, list) or not values:
                raise UserInputError(f"{path}: [{section_name}] {name} must be a non-empty list")
            where = f"{path}: [{section_name}]"
            axes[name] = (section_name, [checked_value(table, name, v, where) for v in values])
    if not axes:
        raise UserInputError(f"{path}: the grid is empty; give at least one axis in [grid]")
    zipped = {name: values for name, (table, values) in axes.items() if table == "zip"}
    if len({len(values) for values in zipped.values()}) > 1:
        lengths = ", ".join(f"{name} {len(values)}" for name, values in zipped.items())
        raise UserInputError(f"{path}: [zip] axes have different lengths ({lengths})")
    gridded = {name: values for name, (table, values) in axes.items() if table == "grid"}
    zip_rows = list(zip(*zipped.values(), strict=True)) if zipped else [()]
    count = math.prod(len(values) for values in gridded.values()) * len(zip_rows)
    if count > max_trials:
        raise UserInputError(
            f"{path}: the spec makes {count:,} trials, more than the limit of {max_trials:,}; "
            "shrink the grid, or raise the limit with --max-trials"
        )
    trials = {}
    for grid_values in itertools.product(*gridded.values()):
        for zip_values in zip_rows:
            point = dict(zip(gridded, grid_values, strict=True))
            point.update(zip(zipped, zip_values, strict=True))
            trials[trial_name(len(trials))] = {**base, **point}
    _refuse_repeated_trials(trials, list(axes), path)
    return {
        "kind": kind,
        "train": raw["train"],
        "val": raw.get("val"),
        "base": base,
        "axes": list(axes),
        "axis_values": {name: [table, values] for name, (table, values) in axes.items()},
        "trials": trials,
    }


def trial_name(number: int) -> str:
    return f"t{number:03d}"


def spec_record(spec: dict) -> dict:
    """What ``sweep.json`` keeps of a spec: everything but the trials, which the axes and the
    base settings make again; its size follows the spec, not the trial count."""
    return {key: value for key, value in spec.items() if key != "trials"}


def _refuse_repeated_trials(trials: dict, axes: list[str], path: Path) -> None:
    """Two trials with the same settings would train the same run twice: a repeated axis
    value is a typo, not a replicate (replicates differ in ``seed``)."""
    seen = {}
    for name, settings in trials.items():
        key = tuple(settings[axis] for axis in axes)
        if key in seen:
            point = ", ".join(f"{axis} {value!r}" for axis, value in zip(axes, key, strict=True))
            raise UserInputError(
                f"{path}: trials {seen[key]} and {name} have the same settings ({point}); "
                "an axis repeats a value"
            )
        seen[key] = name


def with_base_setting(spec: dict, name: str, value) -> dict:
    """The spec with a base-only setting replaced in it and in every trial (a CLI override)."""
    return {
        **spec,
        "base": {**spec["base"], name: value},
        "trials": {trial: {**s, name: value} for trial, s in spec["trials"].items()},
    }


def group_trials(spec: dict, tables=None, trials: dict | None = None) -> list[list[str]]:
    """Trial names grouped by the settings that fix their program (in first-seen order);
    ``trials`` (name -> settings) defaults to the spec's."""
    groups: dict[tuple, list[str]] = {}
    keys = (TABLES if tables is None else tables)[spec["kind"]].group_names()
    for name, settings in (spec["trials"] if trials is None else trials).items():
        key = tuple(settings[k] for k in keys)
        groups.setdefault(key, []).append(name)
    return list(groups.values())
