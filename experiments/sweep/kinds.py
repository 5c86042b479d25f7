"""What a sweep trial of each kind is: the kind of its equivalent single run, built from the
trial's settings (``jaxclip.train.kind.RunKind``); everything else a trial needs, its record,
its host-loop spec and its epoch, comes from the kind."""

import functools
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxclip.clip.run import ClipRun
from jaxclip.data.pairs import AST_LOGITS_DIM, load_pairs
from jaxclip.progress import progress
from jaxclip.train.epoch import epoch_body
from jaxclip.train.run import TRAINING_SET, preflight
from jaxclip.train.settings import kind_of
from jaxclip.train.trials import (
    Trial,
    group_devices,
    hyper_arrays,
    make_trial,
    place_group,
    stack_trials,
    train_trials,
    trial_dir,
)
from prior.data import load_prior_pairs
from prior.training import PriorRun

# The kinds a sweep trains, by the name a spec gives; each declares its settings.
KINDS = {"clip": ClipRun, "prior": PriorRun}
PREPARE_BAR_FROM = 100  # Trials in a program from which preparing them shows a bar.


def kind_from_settings(kind: str, settings: dict):
    """The kind of a trial's single run, built from its settings (``jaxclip.train.settings``)."""
    kind_type = KINDS[kind]
    return kind_of(kind_type, kind_type.settings, settings)


def sweep_trial(
    kind: str,
    name,
    run_dir,
    settings,
    train,
    val,
    train_fingerprint=None,
    val_fingerprint=None,
    tensorboard_dir=None,
) -> Trial:
    return make_trial(
        name,
        kind_from_settings(kind, settings),
        run_dir,
        train,
        val,
        epochs=settings["epochs"],
        checkpoint_every=settings["checkpoint_every"],
        train_fingerprint=train_fingerprint,
        val_fingerprint=val_fingerprint,
        tensorboard_dir=tensorboard_dir,
    )


def program_size(groups: list, max_parallel) -> int:
    """Trials a program holds at most: ``--max-parallel``, or else the largest group whole."""
    return max_parallel or max(len(names) for names in groups)


def check_groups(kind: str, groups: list, settings: dict, train, max_parallel, source) -> None:
    """Refuses, before anything is written, a group whose program would not fit
    (``check_group``), at ``max_parallel`` trials a program at most."""
    chunk = program_size(groups, max_parallel)
    for names in groups:
        first = kind_from_settings(kind, settings[names[0]])
        check_group(first, train, min(len(names), chunk), source)


def train_groups(kind: str, groups, settings, data, out, args, label, *, resume, judge=None):
    """Trains each group of equal shapes (``group_trials``) as one program, ``--max-parallel``
    trials a program at most, each trial in its run directory under ``out``. ``settings``: by
    trial name; ``data``: the training set, the validation set and their fingerprints;
    ``judge``: the host loop's (a search's pruner)."""
    train, val, fingerprints = data
    chunk_size = program_size(groups, args.max_parallel)
    for number, names in enumerate(groups, start=1):
        where = f"{label} group {number}/{len(groups)}"
        for start in range(0, len(names), chunk_size):
            chunk = names[start : start + chunk_size]
            trials = [
                sweep_trial(
                    kind,
                    name,
                    trial_dir(out, name),
                    settings[name],
                    train,
                    val,
                    *fingerprints,
                    Path(args.tensorboard) / name if args.tensorboard else None,
                )
                for name in progress(
                    chunk,
                    desc=f"{where}: preparing",
                    unit="trial",
                    file=sys.stderr,
                    leave=False,
                    disable=len(chunk) < PREPARE_BAR_FROM,
                )
            ]
            train_trials(trials, train, resume=resume, label=where, judge=judge)


def group_body(kind: str, settings: dict):
    """``make_body(hyper)``: the epoch of a group whose shapes are those of ``settings``, its
    hyperparameters traced: the body a single run of that kind traces."""
    return functools.partial(epoch_body, kind_from_settings(kind, settings))


def group_inputs(kind: str, trials: list[dict], data: dict, mesh, limit: int):
    """``(states, hyper, limits, data)`` of a group of ``trials`` (settings) at their initial
    states, every trial allowed ``limit`` epochs, placed over ``mesh`` (their count a multiple
    of its devices; a sweep pads its groups): what the group's program takes, for the benches
    and tests that run a group without run directories."""
    kinds = [kind_from_settings(kind, settings) for settings in trials]
    return place_group(
        stack_trials([k.init_state() for k in kinds]),
        hyper_arrays(kinds),
        jnp.full((len(trials),), limit, jnp.int32),
        data,
        mesh,
    )


def load_kind_data(kind: str, path):
    if kind == "clip":
        return load_pairs(path, audio_dim=AST_LOGITS_DIM)
    return load_prior_pairs(path, drop_nonfinite=False)


def check_group(kind, train: dict, trials: int, source: str = TRAINING_SET) -> None:
    """Refuses, before anything is built, a group (its first trial's ``kind``) whose
    ``trials`` trained at once cannot train or fit its devices, as a single run is refused
    (``jaxclip.train.run.preflight``): each trial trains whole on one device, and CPU devices
    share the host's memory."""
    devices = group_devices(jax.local_devices(), trials)
    on_cpu = devices[0].platform == "cpu"
    preflight(
        kind,
        train,
        devices[:1],
        copies=trials if on_cpu else math.ceil(trials / len(devices)),
        source=source,
        advice="shrink the trials' sizes, or train fewer at once with --max-parallel",
    )
