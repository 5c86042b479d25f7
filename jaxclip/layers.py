"""Layers as pairs of pure functions: ``init_*(key, ...) -> params``, ``apply_*(params, x)``.

Params are nested dicts of arrays with semantic keys, so export can map them by name.
"""

import math

import jax
import jax.numpy as jnp


def init_equalized_linear(key, in_dim: int, out_dim: int, lr_multiplier: float) -> dict:
    """StyleGAN's equalized-learning-rate fully connected layer.

    The stored weight is N(0, 1) / lr_multiplier, so the optimizer sees ~1/lr_multiplier sized
    values and the effective learning rate of the layer is lr_multiplier times smaller.

    Returns:
        ``{"weights": (out, in), "bias": (out,)}`` in the original's [out, in] layout.
    """
    weights = jax.random.normal(key, (out_dim, in_dim), jnp.float32) / lr_multiplier
    return {"weights": weights, "bias": jnp.zeros((out_dim,), jnp.float32)}


def apply_equalized_linear(params: dict, x: jax.Array, lr_multiplier: float) -> jax.Array:
    """(B, in) -> (B, out) with effective weight ``weights * lr_mul / sqrt(in)``."""
    fan_in = params["weights"].shape[1]
    weight_gain = lr_multiplier / math.sqrt(fan_in)
    # Scaling the (B, out) product instead of the (out, in) weight is the same math and keeps
    # the weight read by the matmul untouched, which lets XLA skip a weight-sized temporary.
    y = jnp.dot(x, params["weights"].T) * weight_gain
    return y + params["bias"] * lr_multiplier


def leaky_relu(x: jax.Array, negative_slope: float) -> jax.Array:
    """LeakyReLU without StyleGAN's sqrt(2) gain, as the original's layers apply it."""
    return jnp.where(x >= 0, x, x * negative_slope)


def init_batch_norm(num_features: int) -> tuple[dict, dict]:
    """BatchNorm1d with affine parameters.

    Returns:
        ``(params, state)``: params ``{"weight", "bias"}`` are trained; state
        ``{"running_mean", "running_var", "num_batches_tracked"}`` is not.
    """
    params = {
        "weight": jnp.ones((num_features,), jnp.float32),
        "bias": jnp.zeros((num_features,), jnp.float32),
    }
    state = {
        "running_mean": jnp.zeros((num_features,), jnp.float32),
        "running_var": jnp.ones((num_features,), jnp.float32),
        "num_batches_tracked": jnp.zeros((), jnp.int32),
    }
    return params, state


def apply_batch_norm(
    params: dict,
    state: dict,
    x: jax.Array,
    *,
    train: bool,
    momentum: float,
    eps: float,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, dict]:
    """(B, F) -> (B, F), with torch BatchNorm1d semantics.

    Training normalises with the biased batch variance and folds the *unbiased* variance into
    the running estimate, as torch does; evaluation uses the running statistics.

    Args:
        mask: optional (B,) bools; in training only the rows it marks enter the batch
            statistics, so a zero-padded partial batch normalises as the unpadded one would.

    Returns:
        ``(y, new_state)``; in evaluation ``new_state is state``.
    """
    if train:
        if mask is None:
            mean = jnp.mean(x, axis=0)
            var = jnp.mean(jnp.square(x - mean), axis=0)
            n = x.shape[0]
            unbiased_var = var * (n / max(n - 1, 1))
        else:
            weights = mask.astype(x.dtype)[:, None]
            n = jnp.sum(weights)
            mean = jnp.sum(x * weights, axis=0) / n
            var = jnp.sum(jnp.square(x - mean) * weights, axis=0) / n
            unbiased_var = var * (n / jnp.maximum(n - 1, 1))
        new_state = {
            "running_mean": (1 - momentum) * state["running_mean"] + momentum * mean,
            "running_var": (1 - momentum) * state["running_var"] + momentum * unbiased_var,
            "num_batches_tracked": state["num_batches_tracked"] + 1,
        }
    else:
        mean, var, new_state = state["running_mean"], state["running_var"], state
    inv_std = jax.lax.rsqrt(var + eps)
    y = (x - mean) * (inv_std * params["weight"]) + params["bias"]
    return y, new_state


def init_linear(key, in_dim: int, out_dim: int) -> dict:
    """torch.nn.Linear with its default init: weight and bias ~ U(-1/sqrt(in), 1/sqrt(in)).

    Returns:
        ``{"weight": (out, in), "bias": (out,)}`` in torch's layout.
    """
    weight_key, bias_key = jax.random.split(key)
    bound = 1.0 / math.sqrt(in_dim)
    return {
        "weight": jax.random.uniform(weight_key, (out_dim, in_dim), jnp.float32, -bound, bound),
        "bias": jax.random.uniform(bias_key, (out_dim,), jnp.float32, -bound, bound),
    }


def apply_linear(params: dict, x: jax.Array) -> jax.Array:
    """(B, in) -> (B, out)."""
    return jnp.dot(x, params["weight"].T) + params["bias"]


def init_layer_norm(num_features: int) -> dict:
    """LayerNorm with affine parameters, torch's init."""
    return {
        "weight": jnp.ones((num_features,), jnp.float32),
        "bias": jnp.zeros((num_features,), jnp.float32),
    }


def apply_layer_norm(params: dict, x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """(..., F) -> (..., F), normalising the last axis with the biased variance, as torch."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * params["weight"] + params["bias"]
