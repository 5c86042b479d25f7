"""The CVAE objective: ``beta * KL + MSE``, as pure functions returning ``(loss, metrics)``."""

import jax
import jax.numpy as jnp

from prior.config import PriorConfig, PriorObjective
from prior.model import decode, encode

KL_REDUCTIONS = ("sum", "mean")


def gaussian_kl(mu, logvar, reduction: str = "sum", mask=None):
    """KL(N(mu, exp(logvar)) || N(0, I)).

    ``sum``: summed over batch and latent dimensions, as the original; its scale grows with the
    batch size. ``mean``: the per-sample KL averaged over the batch. ``mask`` (B,) keeps only
    the real rows of a padded batch.
    """
    per_sample = -0.5 * jnp.sum(1 + logvar - jnp.square(mu) - jnp.exp(logvar), axis=-1)
    if mask is None:
        return jnp.sum(per_sample) if reduction == "sum" else jnp.mean(per_sample)
    total = jnp.sum(jnp.where(mask, per_sample, 0.0))
    return total if reduction == "sum" else total / jnp.sum(mask)


def cvae_loss(
    params,
    batch: dict,
    key,
    config: PriorConfig,
    objective: PriorObjective,
    mask=None,
    precision: str = "float32",
):
    """Reparameterised ``beta * KL + mean MSE`` on ``batch = {audio: cond, video: target}``.

    ``mask`` (B,) marks the real rows of a zero-padded partial batch: the loss then equals the
    unmasked one on those rows alone. ``precision`` is what the matmuls read; the loss itself
    is float32 either way.
    """
    mu, logvar = encode(params, batch["video"], batch["audio"], config, precision)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape, mu.dtype)
    reconstruction = decode(params, z, batch["audio"], config, precision)
    squared_error = jnp.square(reconstruction - batch["video"])
    if mask is None:
        mse = jnp.mean(squared_error)
    else:
        row_error = jnp.where(mask, jnp.mean(squared_error, axis=-1), 0.0)
        mse = jnp.sum(row_error) / jnp.sum(mask)
    kl = gaussian_kl(mu, logvar, objective.kl_reduction, mask)
    loss = objective.beta * kl + mse
    return loss, {"loss": loss, "kl": kl, "mse": mse}
