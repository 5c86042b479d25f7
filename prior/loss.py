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
    return reduce_rows(gaussian_kl_rows(mu, logvar), reduction, mask)


def gaussian_kl_rows(mu, logvar):
    """The KL of each row (B,), summed over the latent dimensions."""
    return -0.5 * jnp.sum(1 + logvar - jnp.square(mu) - jnp.exp(logvar), axis=-1)


def reduce_rows(values, reduction: str, mask=None):
    """``sum`` or ``mean`` of per-row ``values`` over the real rows (``mask``, if given)."""
    if mask is None:
        return jnp.sum(values) if reduction == "sum" else jnp.mean(values)
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return total if reduction == "sum" else total / jnp.sum(mask)


def latent_noise(key, rows: int, config: PriorConfig):
    """The reparameterisation's standard normal draw, one (latent_dim,) row per batch row."""
    return jax.random.normal(key, (rows, config.latent_dim), jnp.float32)


def cvae_rows(params, batch: dict, noise, config: PriorConfig, precision: str = "float32"):
    """Each row's KL (B,) and mean squared reconstruction error (B,) on ``batch = {audio:
    cond, video: target}``, its z reparameterised with ``noise``. Rows are independent here
    (LayerNorm normalises rows): a batch's rows and any split of them give the same values."""
    visual, condition = batch["video"], batch["audio"]
    mu, logvar = encode(params, visual, condition, config, precision)
    z = mu + jnp.exp(0.5 * logvar) * noise
    reconstruction = decode(params, z, condition, config, precision)
    return gaussian_kl_rows(mu, logvar), jnp.mean(jnp.square(reconstruction - visual), axis=-1)


def cvae_objective(kl_rows, error_rows, objective: PriorObjective, mask=None, beta=None):
    """``beta * KL + mean MSE`` of the rows' terms (``cvae_rows``) and its parts. ``mask`` (B,)
    marks the real rows of a zero-padded partial batch; ``beta``: a program's traced input,
    read in place of ``objective.beta``."""
    mse = reduce_rows(error_rows, "mean", mask)
    kl = reduce_rows(kl_rows, objective.kl_reduction, mask)
    loss = (objective.beta if beta is None else beta) * kl + mse
    # The summed KL, and so the loss, grows with the rows of a batch: a partial batch (a
    # validation set's last) scores lower. Per sample, batches of any size compare.
    kl_per_sample = reduce_rows(kl_rows, "mean", mask)
    return loss, {"loss": loss, "kl": kl, "mse": mse, "kl_per_sample": kl_per_sample}


def cvae_loss(
    params,
    batch: dict,
    key,
    config: PriorConfig,
    objective: PriorObjective,
    mask=None,
    precision: str = "float32",
    beta=None,
):
    """Reparameterised ``beta * KL + mean MSE`` on ``batch = {audio: cond, video: target}``.

    ``mask`` (B,) marks the real rows of a zero-padded partial batch: the loss then equals the
    unmasked one on those rows alone. ``precision`` is what the matmuls read; the loss itself
    is float32 either way. ``beta``: a program's traced input, read in place of
    ``objective.beta``.
    """
    noise = latent_noise(key, batch["video"].shape[0], config)
    rows = cvae_rows(params, batch, noise, config, precision)
    return cvae_objective(*rows, objective, mask, beta)
