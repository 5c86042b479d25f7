"""The symmetric InfoNCE loss of CLIP, as a pure function returning ``(loss, metrics)``."""

import jax
import jax.numpy as jnp

from jaxclip.nn.mapping import l2_normalize


def clip_logits(audio: jax.Array, video: jax.Array, logit_scale: jax.Array) -> jax.Array:
    """(B, D), (B, D) unnormalised -> logits_per_video (B, B) = exp(scale) * v @ a.T."""
    return jnp.exp(logit_scale) * jnp.dot(l2_normalize(video), l2_normalize(audio).T)


def _diagonal_cross_entropy(logits: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean -diag(log_softmax) over rows.

    With ``mask`` (B,), padded rows leave the mean and padded columns leave every softmax, so
    the result equals the unmasked one on the real rows alone.
    """
    if mask is None:
        return -jnp.mean(jnp.diagonal(jax.nn.log_softmax(logits, axis=-1)))
    logits = jnp.where(mask[None, :], logits, -jnp.inf)
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.sum(jnp.where(mask, jnp.diagonal(log_probs), 0.0)) / jnp.sum(mask)


def diagonal_is_argmax(logits: jax.Array, axis: int) -> jax.Array:
    """(B, B) -> (B,) bools: whether ``argmax(logits, axis)`` of each row (``axis=1``) or
    column (``axis=0``) is its diagonal entry, the first of tied maxima winning as in
    ``jnp.argmax``.

    Written as one compare-and-reduce pass: an entry before the diagonal must be strictly
    smaller, one after it at most equal. XLA's CPU backend runs argmax's (value, index)
    reduction unvectorised, and this pass vectorises. A NaN entry counts as a miss (argmax
    would pick it).
    """
    index = jnp.arange(logits.shape[0])
    diagonal = jnp.expand_dims(jnp.diagonal(logits), axis)
    # [i, j]: whether entry j of row i (axis=1), or entry i of column j (axis=0), comes first.
    before = index[None, :] < index[:, None] if axis == 1 else index[:, None] < index[None, :]
    return jnp.all(jnp.where(before, logits < diagonal, logits <= diagonal), axis=axis)


def _top1_accuracy(logits: jax.Array, axis: int, mask: jax.Array | None = None) -> jax.Array:
    """The fraction of rows (``axis=1``) or columns (``axis=0``) whose best match is their
    pair; with ``mask``, over the real ones, padded entries left out of every ranking."""
    if mask is None:
        return jnp.mean(diagonal_is_argmax(logits, axis))
    logits = jnp.where(jnp.expand_dims(mask, 1 - axis), logits, -jnp.inf)
    return jnp.sum(diagonal_is_argmax(logits, axis) & mask) / jnp.sum(mask)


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
    loss_v2a = _diagonal_cross_entropy(logits_per_video, mask)
    loss_a2v = _diagonal_cross_entropy(logits_per_video.T, mask)
    # A video's row ranks the audios (v2a); an audio's column ranks the videos (a2v).
    acc_v2a = _top1_accuracy(logits_per_video, 1, mask)
    acc_a2v = _top1_accuracy(logits_per_video, 0, mask)
    loss = (loss_v2a + loss_a2v) / 2
    metrics = {
        "loss": loss,
        "loss_a2v": loss_a2v,
        "loss_v2a": loss_v2a,
        "acc_a2v": acc_a2v,
        "acc_v2a": acc_v2a,
    }
    return loss, metrics
