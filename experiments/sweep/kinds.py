"""What a sweep trial of each kind is: the kind of its equivalent single run, built from the
trial's settings (``jaxclip.train.kind.RunKind``); everything else a trial needs, its record,
its host-loop spec and its epoch, comes from the kind."""

import functools

import jax.numpy as jnp

from jaxclip.clip.config import ClipConfig
from jaxclip.clip.run import ClipRun, small_variant
from jaxclip.data.pairs import AST_LOGITS_DIM, load_pairs
from jaxclip.nn.optim import OptimConfig
from jaxclip.train.config import TrainConfig
from jaxclip.train.recipe import epoch_body
from jaxclip.train.trials import Trial, hyper_arrays, make_trial, place_group, stack_trials
from prior.config import PriorConfig, PriorObjective
from prior.data import load_prior_pairs
from prior.training import PriorRun

# The settings of both mapping networks alike (``jaxclip.nn.mapping.MappingConfig``).
MAPPING_SETTINGS = ("hidden_dim", "num_layers", "lr_multiplier", "leaky_slope")


def clip_configs(settings: dict) -> tuple[ClipConfig, TrainConfig]:
    towers = ClipConfig(
        init_logit_scale=settings["logit_scale_init"],
        clamp_logit_scale=settings["clamp_logit_scale"],
    )
    config = small_variant(towers, **{name: settings[name] for name in MAPPING_SETTINGS})
    optim = OptimConfig(
        learning_rate=settings["lr"],
        b1=settings["b1"],
        b2=settings["b2"],
        weight_decay=settings["weight_decay"],
    )
    return config, _train_config(settings, optim)


def prior_configs(settings: dict):
    config = PriorConfig(hidden_dim=settings["hidden_dim"], latent_dim=settings["latent_dim"])
    objective = PriorObjective(beta=settings["beta"], kl_reduction=settings["kl_reduction"])
    optim = OptimConfig(learning_rate=settings["lr"], weight_decay=settings["weight_decay"])
    return config, objective, _train_config(settings, optim)


def _train_config(settings: dict, optim: OptimConfig) -> TrainConfig:
    return TrainConfig(
        batch_size=settings["batch_size"],
        seed=settings["seed"],
        optim=optim,
        recipe=settings["recipe"],
        precision=settings["precision"],
    )


# A trial's settings -> the kind of its single run.
KINDS = {
    "clip": lambda settings: ClipRun(*clip_configs(settings)),
    "prior": lambda settings: PriorRun(*prior_configs(settings)),
}


def sweep_trial(
    kind: str, name, run_dir, settings, train, val, train_fingerprint=None, val_fingerprint=None
) -> Trial:
    return make_trial(
        name,
        KINDS[kind](settings),
        run_dir,
        train,
        val,
        epochs=settings["epochs"],
        checkpoint_every=settings["checkpoint_every"],
        train_fingerprint=train_fingerprint,
        val_fingerprint=val_fingerprint,
    )


def group_body(kind: str, settings: dict):
    """``make_body(hyper)``: the epoch of a group whose shapes are those of ``settings``, its
    hyperparameters traced: the body a single run of that kind traces."""
    return functools.partial(epoch_body, KINDS[kind](settings))


def group_inputs(kind: str, trials: list[dict], data: dict, mesh, limit: int):
    """``(states, hyper, limits, data)`` of a group of ``trials`` (settings) at their initial
    states, every trial allowed ``limit`` epochs, placed over ``mesh`` (their count a multiple
    of its devices; a sweep pads its groups): what the group's program takes, for the benches
    and tests that run a group without run directories."""
    kinds = [KINDS[kind](settings) for settings in trials]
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
