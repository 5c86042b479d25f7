"""What a sweep trial of each kind is: the kind of its equivalent single run, built from the
trial's settings (``jaxclip.train.kind.RunKind``); everything else a trial needs, its record,
its host-loop spec and its epoch, comes from the kind."""

import functools
import math

import jax
import jax.numpy as jnp

from jaxclip.clip.run import ClipRun
from jaxclip.data.pairs import AST_LOGITS_DIM, load_pairs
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
)
from prior.data import load_prior_pairs
from prior.training import PriorRun

# The kinds a sweep trains, by the name a spec gives; each declares its settings.
KINDS = {"clip": ClipRun, "prior": PriorRun}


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
