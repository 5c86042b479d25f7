"""The CVAE objective: ``beta * KL + MSE``, as pure functions returning ``(loss, metrics)``."""

import jax
import jax.numpy as jnp

from prior.config import PriorConfig, PriorObjective
from prior.model import decode, encode

KL_REDUCTIONS = ("sum", "mean")


def gaussian_kl(mu, logvar, reduction: str = "sum"):
    """KL(N(mu, exp(logvar)) || N(0, I)).

    ``sum``: summed over batch and latent dimensions, as the original; its scale grows with the
    batch size. ``mean``: the per-sample KL averaged over the batch.
    """
    per_sample = -0.5 * jnp.sum(1 + logvar - jnp.square(mu) - jnp.exp(logvar), axis=-1)
    return jnp.sum(per_sample) if reduction == "sum" else jnp.mean(per_sample)


def cvae_loss(params, batch: dict, key, config: PriorConfig, objective: PriorObjective):
    """Reparameterised ``beta * KL + mean MSE`` on ``batch = {audio: cond, video: target}``."""
    mu, logvar = encode(params, batch["video"], batch["audio"], config)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape, mu.dtype)
    reconstruction = decode(params, z, batch["audio"], config)
    mse = jnp.mean(jnp.square(reconstruction - batch["video"]))
    kl = gaussian_kl(mu, logvar, objective.kl_reduction)
    loss = objective.beta * kl + mse
    return loss, {"loss": loss, "kl": kl, "mse": mse}
