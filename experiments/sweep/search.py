"""A sweep that searches: a spec's ``[search]`` distributions, its sampler and its pruner, read
and checked against the kind's settings table, and made into Optuna's objects.

Each distribution is checked as the command line checks a value: its ends (or choices) are
values of the setting (``Setting.typed`` and ``checked``), and its type is the setting's, so
a spec cannot search where a run could not be trained.
"""

from pathlib import Path

from jaxclip.errors import UserInputError
from jaxclip.train.settings import SettingError, SettingsTable

SAMPLERS = ("random", "tpe", "grid")
PRUNERS = ("halving", "hyperband", "median", "none")
# name -> (the setting types it draws, what its list holds).
DISTRIBUTIONS = {
    "uniform": ((float,), "[low, high]"),
    "log_uniform": ((float,), "[low, high]"),
    "int": ((int,), "[low, high]"),
    "choice": ((bool, int, float, str), "the values"),
}
DEFAULT_BATCH = 8  # Trials asked at once, when a spec names no batch (at most its budget).


def read_search(raw: dict, table: SettingsTable, path: Path) -> dict | None:
    """A spec's search: ``sampler``, ``trials`` (the budget), ``batch``, ``pruner`` and
    ``space`` (setting -> {distribution: [arguments]}), checked; None for a grid's spec,
    which may only say ``sampler = "grid"``."""
    sampler = raw.get("sampler")
    if sampler is not None and sampler not in SAMPLERS:
        raise UserInputError(
            f"{path}: sampler must be one of {', '.join(SAMPLERS)}, got {sampler!r}"
        )
    searching = "search" in raw
    if not searching:
        if sampler not in (None, "grid"):
            raise UserInputError(
                f"{path}: sampler {sampler!r} needs a [search] table of distributions"
            )
        listed = [key for key in ("trials", "batch", "pruner") if key in raw]
        if listed:
            raise UserInputError(
                f"{path}: {listed[0]} belongs to a search ([search] with sampler random or tpe); "
                "a grid trains every point of its axes"
            )
        return None
    if sampler == "grid":
        raise UserInputError(f"{path}: sampler 'grid' lists its points in [grid], not [search]")
    for section in ("grid", "zip"):
        if section in raw:
            raise UserInputError(
                f"{path}: a spec searches ([search]) or lists [{section}], not both"
            )
    budget = _positive(raw, "trials", path, None)
    batch = min(_positive(raw, "batch", path, DEFAULT_BATCH), budget)
    if raw.get("batch", 0) > budget:
        raise UserInputError(f"{path}: batch {raw['batch']} is above the budget of {budget} trials")
    pruner = raw.get("pruner", "none")
    if pruner not in PRUNERS:
        raise UserInputError(f"{path}: pruner must be one of {', '.join(PRUNERS)}, got {pruner!r}")
    if pruner != "none" and "val" not in raw:
        raise UserInputError(
            f"{path}: pruner {pruner!r} compares validation losses; give a 'val' data file"
        )
    section = raw["search"]
    if not isinstance(section, dict) or not section:
        raise UserInputError(f"{path}: [search] must name at least one setting's distribution")
    space = {name: _distribution(name, spec, table, raw, path) for name, spec in section.items()}
    return {"sampler": sampler or "random", "trials": budget, "batch": batch, "pruner": pruner,
            "space": space}  # fmt: skip


def _positive(raw: dict, key: str, path: Path, default):
    value = raw.get(key, default)
    if value is None:
        raise UserInputError(f"{path}: a search needs its budget: trials = N")
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise UserInputError(f"{path}: {key} must be a positive integer, got {value!r}")
    return value


def _distribution(name: str, spec, table: SettingsTable, raw: dict, path: Path) -> dict:
    where = f"{path}: [search] {name}"
    if name not in table.sweepable():
        why = "not a setting of this kind" if name not in table else "fixed for a whole sweep"
        raise UserInputError(f"{where} cannot be searched ({why})")
    if name in raw:
        raise UserInputError(
            f"{path}: {name} is both a base setting ({name} = {raw[name]!r}) and searched in "
            "[search]; keep one"
        )
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        kinds = ", ".join(f"{{ {k} = {what} }}" for k, (_, what) in DISTRIBUTIONS.items())
        raise UserInputError(f"{where} must be one of {kinds}")
    (kind, values), setting = next(iter(spec.items())), table[name]
    types, what = DISTRIBUTIONS[kind]
    if setting.type not in types:
        raise UserInputError(
            f"{where}: {kind} draws {'/'.join(t.__name__ for t in types)}, but {name} is a "
            f"{setting.type.__name__} setting"
        )
    if not isinstance(values, list) or not values or (kind != "choice" and len(values) != 2):
        raise UserInputError(f"{where}: {kind} takes {what}, got {values!r}")
    try:
        checked = [setting.checked(setting.typed(value)) for value in values]
    except SettingError as error:
        raise UserInputError(f"{where}: {name} {error}") from None
    if kind == "choice":
        if len(set(checked)) != len(checked):
            raise UserInputError(f"{where}: choice repeats a value")
        return {kind: checked}
    low, high = checked
    if not low < high:
        raise UserInputError(f"{where}: {kind} needs low < high, got {values!r}")
    if kind == "log_uniform" and low <= 0:
        raise UserInputError(f"{where}: log_uniform needs a positive low end, got {low!r}")
    return {kind: [low, high]}


def optuna_distribution(spec: dict):
    """The Optuna distribution of one checked ``space`` entry."""
    from optuna.distributions import (
        CategoricalDistribution,
        FloatDistribution,
        IntDistribution,
    )

    ((kind, values),) = spec.items()
    if kind == "choice":
        return CategoricalDistribution(values)
    if kind == "int":
        return IntDistribution(*values)
    return FloatDistribution(*values, log=kind == "log_uniform")


def make_sampler(search: dict, seed: int):
    import optuna

    if search["sampler"] == "tpe":
        # A batch is asked before any of it is told: the liar keeps its trials apart.
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True)
    return optuna.samplers.RandomSampler(seed=seed)


def make_pruner(search: dict, epochs: int):
    """``halving`` and ``hyperband`` count resources in epochs, from one: Optuna's "auto"
    waits for a trial to finish, which in a batch trained together is the whole first batch.
    ``median`` waits for five finished trials, Optuna's default, before it prunes."""
    import optuna

    name = search["pruner"]
    if name == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=1)
    if name == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=1, max_resource=max(1, epochs))
    if name == "median":
        return optuna.pruners.MedianPruner()
    return optuna.pruners.NopPruner()


def space_of(search: dict) -> dict:
    """The search's Optuna distributions by setting."""
    return {name: optuna_distribution(spec) for name, spec in search["space"].items()}


def largest_settings(spec: dict) -> dict:
    """The settings of the search's largest trial: each searched number at its top (its
    memory and work grow with the widths, depths and batch sizes a search varies)."""
    top = {}
    for name, distribution in spec["search"]["space"].items():
        ((kind, values),) = distribution.items()
        numbers = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
        if numbers:
            top[name] = max(numbers)
        else:
            top[name] = values[0]
    return {**spec["base"], **top}
