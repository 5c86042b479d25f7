"""The prior's train step, its validation loss, and the prior as a kind of run
(``jaxclip.train.kind.RunKind``) on jaxclip's training engine."""

import dataclasses
import functools

import jax
import jax.numpy as jnp

from jaxclip.data.pairs import column_mean
from jaxclip.errors import field
from jaxclip.memory import step_estimate
from jaxclip.nn.optim import apply_updates, make_optimizer
from jaxclip.train.chunked import mean_over_batches
from jaxclip.train.config import TrainConfig, config_to_dict, train_config_from_dict
from jaxclip.train.cpu_layout import row_groups_for, row_slices
from jaxclip.train.kind import bind_step
from jaxclip.train.run import load_run, train_run
from jaxclip.train.settings import (
    NON_NEGATIVE,
    POSITIVE_INT,
    STATIC,
    TRACED,
    Choices,
    DeclaredSettings,
    Setting,
    config_roots,
    kind_settings,
)
from jaxclip.train.work import DenseLayer, tower_layers
from prior.config import PRIOR_SCHEDULE, PriorConfig, PriorObjective, default_prior_train_config
from prior.loss import KL_REDUCTIONS, cvae_loss, cvae_objective, cvae_rows, latent_noise
from prior.model import init_cvae

KIND = "prior"
VALIDATION_KEY_SEED = 12345  # One fixed key, so validation losses compare across epochs.


def init_prior_train_state(config: PriorConfig, train_config: TrainConfig) -> dict:
    init_key, run_key = jax.random.split(jax.random.PRNGKey(train_config.seed))
    params = init_cvae(init_key, config)
    return {
        "params": params,
        "opt_state": make_optimizer(train_config.optim).init(params),
        "key": run_key,
        "epoch": jnp.zeros((), jnp.int32),
    }


def split_cvae_loss(
    params, batch, key, config, objective, mask=None, precision="float32", groups=1, beta=None
):
    """``cvae_loss`` with the networks run on ``groups`` slices of the batch's rows side by
    side (``jaxclip.train.cpu_layout``): the same draw of z and the same math, row for row;
    XLA's CPU runtime runs the slices' products concurrently."""
    noise = latent_noise(key, batch["video"].shape[0], config)
    parts = [
        cvae_rows(
            params,
            {name: batch[name][start:stop] for name in ("audio", "video")},
            noise[start:stop],
            config,
            precision,
        )
        for start, stop in row_slices(batch["video"].shape[0], groups)
    ]
    kl_rows, error_rows = (jnp.concatenate(terms) for terms in zip(*parts, strict=True))
    return cvae_objective(kl_rows, error_rows, objective, mask, beta)


def prior_train_step(
    state,
    batch,
    key,
    *,
    config,
    objective,
    optimizer,
    mask=None,
    precision="float32",
    groups=1,
    traced=None,
):
    """One AdamW step on ``beta * KL + MSE`` with a reparameterised z drawn from ``key``.

    ``mask`` (B,) marks the real rows of a padded partial batch (``--recipe original``);
    ``precision`` is what the matmuls read (``TrainConfig.precision``); ``groups``: the row
    slices the networks run on side by side (``split_cvae_loss``); ``traced``: a program's inputs,
    of which ``beta`` is read in place of the objective's (the others are the optimizer's).
    """
    beta = (traced or {}).get("beta")
    grads, metrics = jax.grad(
        lambda params: split_cvae_loss(
            params, batch, key, config, objective, mask, precision, groups, beta
        ),
        has_aux=True,
    )(state["params"])
    updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
    params = apply_updates(state["params"], updates)
    return {**state, "params": params, "opt_state": opt_state}, metrics


@functools.partial(jax.jit, static_argnames=("config", "objective"))
def _batch_metrics(params, batch, key, config, objective):
    return cvae_loss(params, batch, key, config, objective)[1]


def validation_loss(
    params, data: dict, config, objective, batch_size: int, epoch: int | None = None
) -> float:
    """The training objective on held-out pairs, averaged over batches (all rows)."""
    return validation_metrics(params, data, config, objective, batch_size, epoch)["loss"]


def validation_metrics(
    params, data: dict, config, objective, batch_size: int, epoch: int | None = None
) -> dict[str, float]:
    """The objective and its terms (``cvae_loss``'s metrics) on held-out pairs, each averaged
    over batches (all rows).

    ``epoch=None``: one fixed key for every batch, so validation losses compare across epochs.
    With an epoch, each batch of each epoch draws its own z, as train_audio_prior.py's
    validation does (``--recipe original``).
    """
    key = jax.random.PRNGKey(VALIDATION_KEY_SEED)
    arrays = {"audio": data["audio"], "video": data["video"]}
    if epoch is None:
        return mean_over_batches(
            lambda batch, _: _batch_metrics(params, batch, key, config, objective),
            arrays,
            batch_size,
        )
    epoch_key = jax.random.fold_in(key, epoch)
    return mean_over_batches(
        lambda batch, index: _batch_metrics(
            params, batch, jax.random.fold_in(epoch_key, index), config, objective
        ),
        arrays,
        batch_size,
    )


def prior_step_estimate(config: PriorConfig, batch_size: int) -> dict[str, int]:
    """``jaxclip.memory.step_estimate`` of the encoder and decoder MLPs."""
    hidden, condition = config.hidden_dim, config.condition_dim
    matrices = [
        (config.input_dim + condition, hidden),
        (hidden, hidden),
        (hidden, 2 * config.latent_dim),
        (config.latent_dim + condition, hidden),
        (hidden, hidden),
        (hidden, config.input_dim),
    ]
    layer_norms = 2 * 2 * 2 * hidden  # Two per MLP, each a scale and a shift.
    return step_estimate(matrices, layer_norms, batch_size)


PRIOR_SETTINGS = kind_settings(
    "rows",
    "seeds the init, the permutations and z",
    config_roots(
        config=PriorConfig(),
        objective=PriorObjective(),
        train_config=default_prior_train_config(),
        schedule=PRIOR_SCHEDULE,
    ),
    sweep_epochs=False,
    model_first=(
        Setting(
            "beta",
            ("objective.beta",),
            float,
            NON_NEGATIVE,
            TRACED,
            True,
            "weight of the KL term (>= 0)",
        ),
        Setting(
            "kl_reduction",
            ("objective.kl_reduction",),
            str,
            Choices(KL_REDUCTIONS),
            STATIC,
            True,
            "sum over batch and latent (the original) or mean per sample",
        ),
        Setting(
            "latent_dim",
            ("config.latent_dim",),
            int,
            POSITIVE_INT,
            STATIC,
            True,
            "width of z (STEVE-1's prior: 512)",
        ),
        Setting(
            "hidden_dim",
            ("config.hidden_dim",),
            int,
            POSITIVE_INT,
            STATIC,
            True,
            "MLP width (STEVE-1's prior: 512)",
        ),
    ),
)


@dataclasses.dataclass(frozen=True)
class PriorRun(DeclaredSettings):
    """A prior run's configs, and what the training engine asks of them
    (``jaxclip.train.kind.RunKind``)."""

    config: PriorConfig
    objective: PriorObjective
    train_config: TrainConfig
    name = KIND
    settings = PRIOR_SETTINGS
    min_partial_rows = 1
    advice = f"lower {field('hidden_dim')}, {field('latent_dim')} or {field('batch_size')}"

    def init_state(self) -> dict:
        return init_prior_train_state(self.config, self.train_config)

    def make_step(self, hyper: dict, batch_sharding=None):
        groups = row_groups_for(batch_sharding)
        fixed = {"config": self.config, "objective": self.objective, "groups": groups}
        return bind_step(prior_train_step, self.train_config, hyper, **fixed)

    def evaluate(self, state: dict, val_data: dict) -> dict:
        """The validation objective and its terms, ``val_``; with the original's recipe, a
        fresh z each epoch (``validation_metrics``)."""
        fresh_z = self.train_config.rules().prior_fresh_validation_z
        metrics = validation_metrics(
            state["params"],
            val_data,
            self.config,
            self.objective,
            self.train_config.batch_size,
            int(state["epoch"]) if fresh_z else None,
        )
        return {f"val_{key}": value for key, value in metrics.items()}

    def describe(self, state: dict) -> dict:
        return {}

    def record(self, train_data: dict) -> dict:
        return {
            "config": {
                "model": config_to_dict(self.config),
                "objective": config_to_dict(self.objective),
                "train": config_to_dict(self.train_config),
            },
            # The "always predict the training mean" baseline of eval-prior needs it.
            "train_video_mean": column_mean(train_data["video"]).tolist(),
        }

    def select_best(self, has_validation: bool) -> str:
        """The lowest validation loss, or without validation data the lowest training loss."""
        return "val_loss" if has_validation else "train_loss"

    def check(self, train_data: dict, devices: int) -> tuple[str, ...]:
        return ()

    def step_estimate(self) -> dict[str, int]:
        return prior_step_estimate(self.config, self.train_config.batch_size)

    def step_flops(self) -> int:
        return prior_step_flops(self.config, self.train_config.batch_size)


def prior_run_of(configs: dict) -> PriorRun:
    """The kind of a run record's ``config``."""
    return PriorRun(
        PriorConfig(**configs["model"]),
        PriorObjective(**configs["objective"]),
        train_config_from_dict(configs["train"]),
    )


def train_prior_run(run_dir, config, objective, train_config, train_data, val_data, **options):
    """``jaxclip.train.run.train_run`` of a prior run; returns the final train state. With
    validation data, ``best`` keeps the epoch of the lowest validation loss; without it, the
    lowest training loss."""
    kind = PriorRun(config, objective, train_config)
    return train_run(kind, run_dir, train_data, val_data, **options)


def load_prior_run(run_dir, which: str = "best"):
    """(config, objective, params, record) of a finished prior run's ``best`` (or ``last``)."""
    kind, state, record = load_run(run_dir, KIND, prior_run_of, which)
    return kind.config, kind.objective, state["params"], record


def prior_layers(config) -> list[DenseLayer]:
    """The CVAE's layers. Encoder [visual ‖ condition] -> hidden -> hidden -> (mu, logvar): its
    input is data. Decoder [z ‖ condition] -> hidden -> hidden -> visual: the gradient reaches
    z through its first layer, never the condition."""
    hidden, latent = config.hidden_dim, config.latent_dim
    encoder = tower_layers([config.input_dim + config.condition_dim, hidden, hidden, 2 * latent])
    first = DenseLayer(latent + config.condition_dim, hidden, latent)
    rest = tower_layers([hidden, hidden, config.input_dim], input_needs_gradient=True)
    return [*encoder, first, *rest]


def prior_step_flops(config, batch_size: int) -> int:
    """One CVAE step: ``prior_layers`` on the batch."""
    return batch_size * sum(layer.flops() for layer in prior_layers(config))
