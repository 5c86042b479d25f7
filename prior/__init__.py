"""The CVAE prior: from audio-CLIP embeddings to MineCLIP visual goals, in pure JAX.

The names a script uses::

    from prior import PriorConfig, PriorObjective, init_cvae, cvae_loss, sample_goal
    from prior import PriorRun, init_prior_train_state, prior_train_step, train_prior_run
    from jaxclip.train.runners import make_epoch  # make_epoch(PriorRun(config, objective, train))
"""

from prior.config import PriorConfig, PriorObjective, default_prior_train_config
from prior.evaluate import evaluate_prior, predict_goals
from prior.loss import cvae_loss, gaussian_kl
from prior.model import decode, encode, init_cvae, sample_goal
from prior.training import (
    PriorRun,
    init_prior_train_state,
    load_prior_run,
    prior_train_step,
    train_prior_run,
)

__all__ = [
    "PriorConfig",
    "PriorObjective",
    "PriorRun",
    "cvae_loss",
    "decode",
    "default_prior_train_config",
    "encode",
    "evaluate_prior",
    "gaussian_kl",
    "init_cvae",
    "init_prior_train_state",
    "load_prior_run",
    "predict_goals",
    "prior_train_step",
    "sample_goal",
    "train_prior_run",
]
