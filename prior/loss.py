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


def row_groups(batch_size: int, groups: int) -> list[tuple[int, int]]:
    """``groups`` consecutive (start, stop) row ranges covering the batch, as even as can be."""
    bounds = [batch_size * index // groups for index in range(groups + 1)]
    pairs = zip(bounds[:-1], bounds[1:], strict=True)
    return [(start, stop) for start, stop in pairs if stop > start]


def cvae_loss(
    params,
    batch: dict,
    key,
    config: PriorConfig,
    objective: PriorObjective,
    mask=None,
    precision: str = "float32",
    groups: int = 1,
    beta=None,
):
    """Reparameterised ``beta * KL + mean MSE`` on ``batch = {audio: cond, video: target}``.

    ``mask`` (B,) marks the real rows of a zero-padded partial batch: the loss then equals the
    unmasked one on those rows alone. ``precision`` is what the matmuls read; the loss itself
    is float32 either way.

    ``groups`` > 1 runs the networks on that many slices of the batch's rows, side by side.
    Every row is independent up to the loss's sums (LayerNorm normalises rows), so the math is
    the same and z the same draw; but XLA's CPU runtime can then run the slices' products
    concurrently, where the one narrow chain of a whole batch keeps its cores partly idle.

    ``beta``: a program's traced input, read in place of ``objective.beta``.
    """
    noise = jax.random.normal(key, (batch["video"].shape[0], config.latent_dim), jnp.float32)
    kl_rows, error_rows = [], []
    for start, stop in row_groups(batch["video"].shape[0], groups):
        visual, condition = batch["video"][start:stop], batch["audio"][start:stop]
        mu, logvar = encode(params, visual, condition, config, precision)
        z = mu + jnp.exp(0.5 * logvar) * noise[start:stop]
        reconstruction = decode(params, z, condition, config, precision)
        kl_rows.append(gaussian_kl_rows(mu, logvar))
        error_rows.append(jnp.mean(jnp.square(reconstruction - visual), axis=-1))
    mse = reduce_rows(jnp.concatenate(error_rows), "mean", mask)
    kl_rows = jnp.concatenate(kl_rows)
    kl = reduce_rows(kl_rows, objective.kl_reduction, mask)
    loss = (objective.beta if beta is None else beta) * kl + mse
    # The summed KL, and so the loss, grows with the rows of a batch: a partial batch (a
    # validation set's last) scores lower. Per sample, batches of any size compare.
    kl_per_sample = reduce_rows(kl_rows, "mean", mask)
    return loss, {"loss": loss, "kl": kl, "mse": mse, "kl_per_sample": kl_per_sample}
