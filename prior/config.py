"""Frozen configs of the CVAE prior (REFERENCE §2)."""

import dataclasses

from jaxclip.nn.optim import OptimConfig
from jaxclip.train.config import Schedule, TrainConfig


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """Architecture. STEVE-Audio: 512/256/256; STEVE-1's text prior: hidden 512, latent 512."""

    input_dim: int = 512  # MineCLIP visual embedding, the decoder's target.
    condition_dim: int = 512  # Audio-CLIP embedding the prior is conditioned on.
    hidden_dim: int = 256  # Width of both two-layer MLPs.
    latent_dim: int = 256  # z; the encoder outputs mu and logvar of this size.
    layer_norm_eps: float = 1e-5  # torch's LayerNorm default, as the original.


STEVE1_PRIOR = PriorConfig(hidden_dim=512, latent_dim=512)  # STEVE-1's TranslatorVAE sizes.


@dataclasses.dataclass(frozen=True)
class PriorObjective:
    """The training loss: ``beta * KL + MSE``."""

    beta: float = 1.0  # The original's weight of the KL term.
    kl_reduction: str = "sum"  # "sum" over batch and latent (the original) or "mean".


PRIOR_SCHEDULE = Schedule(epochs=500, checkpoint_every=50)


def default_prior_train_config(seed: int = 0) -> TrainConfig:
    """The original's prior training: AdamW lr 1e-4, weight decay 0.01, batch 2048."""
    return TrainConfig(batch_size=2048, seed=seed, optim=OptimConfig(learning_rate=1e-4))
