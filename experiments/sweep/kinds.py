"""What a sweep trial of each kind is: the configs of its equivalent single run, its record,
its host-loop spec, and the epoch whose hyperparameters are traced arrays."""

import jax.numpy as jnp

from jaxclip.clip.config import ClipConfig
from jaxclip.clip.run import clip_fit_spec, clip_step_estimate, run_record, small_variant
from jaxclip.clip.training import CLIP_TRACED, clip_epoch_body, init_clip_train_state
from jaxclip.data.pairs import AST_LOGITS_DIM, load_pairs
from jaxclip.nn.optim import OptimConfig
from jaxclip.train.config import TrainConfig
from jaxclip.train.trials import Trial, place_group, stack_trials
from jaxclip.train.work import clip_step_flops, prior_step_flops
from prior.config import PriorConfig, PriorObjective
from prior.data import load_prior_pairs
from prior.training import (
    PRIOR_TRACED,
    init_prior_train_state,
    prior_epoch_body,
    prior_fit_spec,
    prior_step_estimate,
)
from prior.training import run_record as prior_run_record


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
    """``make_body(hyper)``: the CLIP epoch with the group's shapes and traced hyperparameters,
    the same body a single run traces (``jaxclip.clip.training.clip_epoch_body``)."""
    return clip_epoch_body(*clip_configs(settings))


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
    """As ``clip_group_body``, for the prior (``prior.training.prior_epoch_body``)."""
    return prior_epoch_body(*prior_configs(settings))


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


def clip_trial_flops(settings: dict) -> int:
    config, train_config = clip_configs(settings)
    return clip_step_flops(config.audio, config.video, train_config.batch_size)


def prior_trial_flops(settings: dict) -> int:
    config, _, train_config = prior_configs(settings)
    return prior_step_flops(config, train_config.batch_size)


KINDS = {
    "clip": {
        "trial": clip_trial,
        "body": clip_group_body,
        "estimate": clip_trial_estimate,
        "flops": clip_trial_flops,
    },
    "prior": {
        "trial": prior_trial,
        "body": prior_group_body,
        "estimate": prior_trial_estimate,
        "flops": prior_trial_flops,
    },
}
