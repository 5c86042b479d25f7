"""The symmetric InfoNCE loss of CLIP, as a pure function returning ``(loss, metrics)``."""

import jax
import jax.numpy as jnp

from jaxclip.mapping import l2_normalize


def clip_logits(audio: jax.Array, video: jax.Array, logit_scale: jax.Array) -> jax.Array:
    """(B, D), (B, D) unnormalised -> logits_per_video (B, B) = exp(scale) * v @ a.T."""
    return jnp.exp(logit_scale) * jnp.dot(l2_normalize(video), l2_normalize(audio).T)


def _diagonal_cross_entropy(
    logits: jax.Array, mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Mean -diag(log_softmax) over rows, and the top-1 accuracy of each row's match.

    With ``mask`` (B,), padded rows leave the mean and padded columns leave every softmax, so
    the result equals the unmasked one on the real rows alone.
    """
    if mask is None:
        log_probs = jax.nn.log_softmax(logits, axis=-1)
        loss = -jnp.mean(jnp.diagonal(log_probs))
        accuracy = jnp.mean(jnp.argmax(logits, axis=-1) == jnp.arange(logits.shape[0]))
        return loss, accuracy
    logits = jnp.where(mask[None, :], logits, -jnp.inf)
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    count = jnp.sum(mask)
    loss = -jnp.sum(jnp.where(mask, jnp.diagonal(log_probs), 0.0)) / count
    hits = (jnp.argmax(logits, axis=-1) == jnp.arange(logits.shape[0])) & mask
    return loss, jnp.sum(hits) / count


def symmetric_infonce_loss(
    audio: jax.Array, video: jax.Array, logit_scale: jax.Array, mask: jax.Array | None = None
) -> tuple[jax.Array, dict]:
    """CLIP's loss: the mean of the video->audio and audio->video cross-entropies.

    Args:
        audio: (B, D) unnormalised audio embeddings; row i pairs with video row i.
        video: (B, D) unnormalised video embeddings.
        logit_scale: () log of the inverse temperature.
        mask: optional (B,) bools marking the real rows of a padded batch.

    Returns:
        ``(loss, metrics)`` with per-direction losses ``loss_v2a`` / ``loss_a2v`` and top-1
        accuracies ``acc_v2a`` / ``acc_a2v``. ``a2v`` is an audio query ranked over videos.
    """
    logits_per_video = clip_logits(audio, video, logit_scale)
    loss_v2a, acc_v2a = _diagonal_cross_entropy(logits_per_video, mask)
    loss_a2v, acc_a2v = _diagonal_cross_entropy(logits_per_video.T, mask)
    loss = (loss_v2a + loss_a2v) / 2
    metrics = {
        "loss": loss,
        "loss_a2v": loss_a2v,
        "loss_v2a": loss_v2a,
        "acc_a2v": acc_a2v,
        "acc_v2a": acc_v2a,
    }
    return loss, metrics
