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
Every bad spec is a one-line error before anything is written.
"""

import itertools
import math
import tomllib
from pathlib import Path

from jaxclip.clip.config import CLIP_SCHEDULE, ClipConfig
from jaxclip.errors import UserInputError
from jaxclip.nn.layers import PRECISIONS
from jaxclip.nn.mapping import LAYER_LIMIT_REASON, MAX_NUM_LAYERS
from jaxclip.train.config import MAX_INT, MAX_SEED, RECIPES, TrainConfig
from prior.config import PRIOR_SCHEDULE, PriorConfig, PriorObjective, default_prior_train_config
from prior.loss import KL_REDUCTIONS

# Name -> (type, default); the types TOML values must have (an int is a fine float). The
# defaults are the config dataclasses' own, as the CLI's are.
_CLIP, _MAPPING, _TRAIN = ClipConfig(), ClipConfig().audio, TrainConfig()
_PRIOR, _OBJECTIVE, _PRIOR_TRAIN = PriorConfig(), PriorObjective(), default_prior_train_config()
CLIP_SETTINGS = {
    "lr": (float, _TRAIN.optim.learning_rate),
    "weight_decay": (float, _TRAIN.optim.weight_decay),
    "b1": (float, _TRAIN.optim.b1),
    "b2": (float, _TRAIN.optim.b2),
    "logit_scale_init": (float, _CLIP.init_logit_scale),
    "clamp_logit_scale": (bool, _CLIP.clamp_logit_scale),
    "lr_multiplier": (float, _MAPPING.lr_multiplier),
    "leaky_slope": (float, _MAPPING.leaky_slope),
    "seed": (int, _TRAIN.seed),
    "epochs": (int, CLIP_SCHEDULE.epochs),
    "batch_size": (int, _TRAIN.batch_size),
    "hidden_dim": (int, _MAPPING.hidden_dim),
    "num_layers": (int, _MAPPING.num_layers),
}
PRIOR_SETTINGS = {
    "beta": (float, _OBJECTIVE.beta),
    "kl_reduction": (str, _OBJECTIVE.kl_reduction),
    "latent_dim": (int, _PRIOR.latent_dim),
    "hidden_dim": (int, _PRIOR.hidden_dim),
    "lr": (float, _PRIOR_TRAIN.optim.learning_rate),
    "weight_decay": (float, _PRIOR_TRAIN.optim.weight_decay),
    "seed": (int, _PRIOR_TRAIN.seed),
    "batch_size": (int, _PRIOR_TRAIN.batch_size),
}
# Settings that are not axes: fixed for the whole sweep.
BASE_ONLY = {
    "clip": {
        "checkpoint_every": (int, CLIP_SCHEDULE.checkpoint_every),
        "recipe": (str, _TRAIN.recipe),
        "precision": (str, _TRAIN.precision),
    },
    "prior": {
        "epochs": (int, PRIOR_SCHEDULE.epochs),
        "checkpoint_every": (int, PRIOR_SCHEDULE.checkpoint_every),
        "recipe": (str, _PRIOR_TRAIN.recipe),
        "precision": (str, _PRIOR_TRAIN.precision),
    },
}
SWEEPABLE = {"clip": CLIP_SETTINGS, "prior": PRIOR_SETTINGS}
# Settings that change array shapes or the traced program (Adam's b1 and b2 are constants of
# it, see jaxclip.clip.run.CLIP_TRACED): trials differing in them train as separate
# groups, one after another.
GROUP_KEYS = {
    "clip": ("batch_size", "hidden_dim", "num_layers", "b1", "b2"),
    "prior": ("batch_size", "hidden_dim", "latent_dim", "kl_reduction"),
}
CHOICES = {"kl_reduction": KL_REDUCTIONS, "recipe": RECIPES, "precision": PRECISIONS}
POSITIVE = {
    "lr",
    "epochs",
    "batch_size",
    "hidden_dim",
    "num_layers",
    "latent_dim",
    "lr_multiplier",
    "checkpoint_every",
}


def _check_value(name: str, value, kind_type, where: str):
    if kind_type is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind_type) or (kind_type is int and isinstance(value, bool)):
        raise UserInputError(
            f"{where}: {name} must be {kind_type.__name__}, got {value!r} ({type(value).__name__})"
        )
    if kind_type is float and not math.isfinite(value):
        raise UserInputError(f"{where}: {name} must be finite, got {value!r}")
    high = MAX_SEED if name == "seed" else MAX_INT
    if kind_type is int and not -high <= value <= high:
        raise UserInputError(f"{where}: {name} {value} is out of range (at most {high})")
    if name == "seed" and value < 0:
        raise UserInputError(f"{where}: seed must be >= 0, got {value!r}")
    if name in POSITIVE and not value > 0:
        raise UserInputError(f"{where}: {name} must be positive, got {value!r}")
    if name == "num_layers" and value > MAX_NUM_LAYERS:
        raise UserInputError(f"{where}: num_layers must be {LAYER_LIMIT_REASON}, got {value}")
    if name in ("weight_decay", "beta") and value < 0:
        raise UserInputError(f"{where}: {name} must be >= 0, got {value!r}")
    if name in ("b1", "b2") and not 0 <= value < 1:
        raise UserInputError(f"{where}: {name} must be in [0, 1), got {value!r}")
    if name in CHOICES and value not in CHOICES[name]:
        raise UserInputError(f"{where}: {name} must be one of {CHOICES[name]}, got {value!r}")
    return value


DEFAULT_MAX_TRIALS = 10_000  # A larger grid is far more often a typo than a plan.


def load_spec(path, max_trials: int = DEFAULT_MAX_TRIALS) -> dict:
    """The validated spec: ``kind``, ``train``, ``val``, ``base`` settings, ``axes`` (names in
    spec order) and ``trials`` (name -> full settings). The trials are counted before any is
    made: more than ``max_trials`` is an error."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserInputError(f"{path}: file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise UserInputError(f"{path}: not valid TOML ({error})") from None
    kind = raw.get("kind")
    if kind not in SWEEPABLE:
        raise UserInputError(f"{path}: kind must be 'clip' or 'prior', got {kind!r}")
    sweepable, base_only = SWEEPABLE[kind], BASE_ONLY[kind]
    known = {"kind", "train", "val", "grid", "zip", *sweepable, *base_only}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise UserInputError(f"{path}: unknown key {unknown[0]!r} for a {kind} sweep")
    for name in ("train", "val"):
        if name in raw and not isinstance(raw[name], str):
            raise UserInputError(f"{path}: {name} must be a file path (a string)")
    if "train" not in raw:
        raise UserInputError(f"{path}: no 'train' data file")
    settings = {**sweepable, **base_only}
    base = {name: default for name, (_, default) in settings.items()}
    for name in settings:
        if name in raw:
            base[name] = _check_value(name, raw[name], settings[name][0], str(path))
    axes = {}
    for table in ("grid", "zip"):
        section = raw.get(table, {})
        if not isinstance(section, dict):
            raise UserInputError(f"{path}: [{table}] must be a table of axes")
        for name, values in section.items():
            if name not in sweepable:
                why = f"not a {kind} setting" if name not in settings else "fixed for a whole sweep"
                raise UserInputError(f"{path}: [{table}] {name} is not sweepable ({why})")
            if name in axes:
                raise UserInputError(f"{path}: {name} is in both [grid] and [zip]")
            if name in raw:
                raise UserInputError(
                    f"{path}: {name} is both a base setting ({name} = {raw[name]!r}) and an "
                    f"axis of [{table}]; keep one"
                )
            if not isinstance(values, list) or not values:
                raise UserInputError(f"{path}: [{table}] {name} must be a non-empty list")
            where = f"{path}: [{table}] {name}"
            axes[name] = (table, [_check_value(name, v, sweepable[name][0], where) for v in values])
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


def group_trials(spec: dict) -> list[list[str]]:
    """Trial names grouped by the settings that fix shapes (in first-seen order)."""
    groups: dict[tuple, list[str]] = {}
    for name, settings in spec["trials"].items():
        key = tuple(settings[k] for k in GROUP_KEYS[spec["kind"]])
        groups.setdefault(key, []).append(name)
    return list(groups.values())
