"""What a sweep trial of each kind is: the configs of its equivalent single run, its record,
its host-loop spec, and the epoch whose hyperparameters are traced arrays."""

import dataclasses

import jax.numpy as jnp

from jaxclip.clip_run import clip_fit_spec, clip_step_estimate, run_record, small_variant
from jaxclip.clip_training import init_clip_train_state, make_clip_epoch_fn
from jaxclip.config import ClipConfig, OptimConfig, TrainConfig
from jaxclip.data import AST_LOGITS_DIM, load_pairs
from jaxclip.sweep import Trial, place_group, stack_trials
from prior.commands import load_prior_pairs
from prior.config import PriorConfig, PriorObjective
from prior.training import (
    init_prior_train_state,
    make_prior_epoch_fn,
    prior_fit_spec,
    prior_step_estimate,
)
from prior.training import run_record as prior_run_record

# The settings a group's one program takes as traced arrays, one value per trial; the others
# either fix shapes (they form the groups) or only set up a trial's initial state.
CLIP_TRACED = (
    "lr",
    "weight_decay",
    "b1",
    "b2",
    "clamp_logit_scale",
    "lr_multiplier",
    "leaky_slope",
)
PRIOR_TRACED = ("lr", "weight_decay", "beta")


def clip_configs(settings: dict) -> tuple[ClipConfig, TrainConfig]:
    config = small_variant(
        ClipConfig(
            init_logit_scale=settings["logit_scale_init"],
            clamp_logit_scale=settings["clamp_logit_scale"],
        ),
        hidden_dim=settings["hidden_dim"],
        num_layers=settings["num_layers"],
        lr_multiplier=settings["lr_multiplier"],
        leaky_slope=settings["leaky_slope"],
    )
    optim = OptimConfig(
        learning_rate=settings["lr"],
        b1=settings["b1"],
        b2=settings["b2"],
        weight_decay=settings["weight_decay"],
    )
    train_config = TrainConfig(
        batch_size=settings["batch_size"],
        seed=settings["seed"],
        optim=optim,
        recipe=settings["recipe"],
        precision=settings["precision"],
    )
    return config, train_config


def clip_group_inputs(trials: list[dict], data: dict, mesh, limit: int):
    """``(states, hyper, limits, data)`` of a group of ``trials`` (settings) at their initial
    states, every trial allowed ``limit`` epochs, placed over ``mesh`` (their count a multiple
    of its devices; a sweep pads its groups): what the group's program takes, for the benches
    and tests that run a group without run directories."""
    return place_group(
        stack_trials([init_clip_train_state(*clip_configs(s)) for s in trials]),
        {key: jnp.asarray([s[key] for s in trials]) for key in CLIP_TRACED},
        jnp.full((len(trials),), limit, jnp.int32),
        data,
        mesh,
    )


def clip_trial(name, run_dir, settings, train, val, train_fingerprint=None) -> Trial:
    config, train_config = clip_configs(settings)
    record = run_record(config, train_config, train, train_fingerprint)
    return Trial(
        name=name,
        spec=clip_fit_spec(
            run_dir,
            record,
            config,
            train_config,
            train,
            val,
            epochs=settings["epochs"],
            checkpoint_every=settings["checkpoint_every"],
        ),
        record=record,
        init_state=lambda: init_clip_train_state(config, train_config),
        hyper={key: settings[key] for key in CLIP_TRACED},
        epochs=settings["epochs"],
    )


def clip_group_body(settings: dict):
    """``make_body(hyper)``: the CLIP epoch with the group's shapes and traced hyperparameters."""
    config, train_config = clip_configs(settings)

    def make_body(hyper):
        mapping = {"lr_multiplier": hyper["lr_multiplier"], "leaky_slope": hyper["leaky_slope"]}
        traced = dataclasses.replace(
            config,
            audio=dataclasses.replace(config.audio, **mapping),
            video=dataclasses.replace(config.video, **mapping),
            clamp_logit_scale=hyper["clamp_logit_scale"],
        )
        optim = dataclasses.replace(
            train_config.optim,
            learning_rate=hyper["lr"],
            weight_decay=hyper["weight_decay"],
            b1=hyper["b1"],
            b2=hyper["b2"],
        )
        return make_clip_epoch_fn(
            traced, dataclasses.replace(train_config, optim=optim), jitted=False
        )

    return make_body


def prior_configs(settings: dict):
    config = PriorConfig(hidden_dim=settings["hidden_dim"], latent_dim=settings["latent_dim"])
    objective = PriorObjective(beta=settings["beta"], kl_reduction=settings["kl_reduction"])
    train_config = TrainConfig(
        batch_size=settings["batch_size"],
        seed=settings["seed"],
        optim=OptimConfig(learning_rate=settings["lr"], weight_decay=settings["weight_decay"]),
        recipe=settings["recipe"],
        precision=settings["precision"],
    )
    return config, objective, train_config


def prior_trial(name, run_dir, settings, train, val, train_fingerprint=None) -> Trial:
    config, objective, train_config = prior_configs(settings)
    record = prior_run_record(config, objective, train_config, train, train_fingerprint)
    return Trial(
        name=name,
        spec=prior_fit_spec(
            run_dir,
            record,
            config,
            objective,
            train_config,
            train,
            val,
            epochs=settings["epochs"],
            checkpoint_every=settings["checkpoint_every"],
        ),
        record=record,
        init_state=lambda: init_prior_train_state(config, train_config),
        hyper={key: settings[key] for key in PRIOR_TRACED},
        epochs=settings["epochs"],
    )


def prior_group_body(settings: dict):
    config, objective, train_config = prior_configs(settings)

    def make_body(hyper):
        traced_objective = dataclasses.replace(objective, beta=hyper["beta"])
        optim = dataclasses.replace(
            train_config.optim, learning_rate=hyper["lr"], weight_decay=hyper["weight_decay"]
        )
        return make_prior_epoch_fn(
            config, traced_objective, dataclasses.replace(train_config, optim=optim), jitted=False
        )

    return make_body


def load_kind_data(kind: str, path):
    if kind == "clip":
        return load_pairs(path, audio_dim=AST_LOGITS_DIM)
    return load_prior_pairs(path, drop_nonfinite=False)


def clip_trial_estimate(settings: dict) -> dict[str, int]:
    config, train_config = clip_configs(settings)
    return clip_step_estimate(config, train_config.batch_size)


def prior_trial_estimate(settings: dict) -> dict[str, int]:
    config, _, train_config = prior_configs(settings)
    return prior_step_estimate(config, train_config.batch_size)


KINDS = {
    "clip": {"trial": clip_trial, "body": clip_group_body, "estimate": clip_trial_estimate},
    "prior": {"trial": prior_trial, "body": prior_group_body, "estimate": prior_trial_estimate},
}
