"""Layers as pairs of pure functions: ``init_*(key, ...) -> params``, ``apply_*(params, x)``.

Params are nested dicts of arrays with semantic keys, so export can map them by name.
"""

import functools
import math

import jax
import jax.numpy as jnp

# ``--precision``: what a layer's matmuls read. "float32" is the recipe; "bf16" feeds bf16
# copies of both operands to the matmul and accumulates in float32, everything else (weights,
# optimizer state, normalisation statistics, the loss) staying float32.
PRECISIONS = ("float32", "bf16")


def matmul_nt(x: jax.Array, weight: jax.Array, precision: str = "float32") -> jax.Array:
    """``x @ weight.T`` for x (B, in) and a weight stored (out, in): the product of a layer."""
    if precision == "float32":
        return jnp.dot(x, weight.T)
    if precision == "bf16":
        return _bf16_matmul_nt(x, weight)
    raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")


def _contract_last(a: jax.Array, b: jax.Array) -> jax.Array:
    """(m, k) x (n, k) -> (m, n) in float32: the "NT" form."""
    dims = (((1,), (1,)), ((), ()))
    return jax.lax.dot_general(a, b, dims, preferred_element_type=jnp.float32)


def _contract_inner(a: jax.Array, b: jax.Array) -> jax.Array:
    """(m, k) x (k, n) -> (m, n) in float32: the "NN" form."""
    dims = (((1,), (0,)), ((), ()))
    return jax.lax.dot_general(a, b, dims, preferred_element_type=jnp.float32)


def _row_major_transpose(a: jax.Array) -> jax.Array:
    """``a.T`` as a copy that XLA keeps.

    XLA's CPU backend reaches AMX only for bf16 products in the NN and NT forms. A plain
    ``a.T`` feeding a dot is folded into the dot's dimension numbers, which turns the weight
    gradient back into the "TN" form (contracting the batch axis of both operands) that XLA
    runs in float32 at a fifth of the speed. A transpose through a 3-D view of the rows is not
    folded, so the copy is made (a few hundred microseconds) and the dot stays NN.
    """
    rows, cols = a.shape
    tile = math.gcd(rows, 16)
    return a.reshape(rows // tile, tile, cols).transpose(2, 0, 1).reshape(cols, rows)


@jax.custom_vjp
def _bf16_matmul_nt(x: jax.Array, weight: jax.Array) -> jax.Array:
    return _contract_last(x.astype(jnp.bfloat16), weight.astype(jnp.bfloat16))


def _bf16_matmul_nt_forward(x, weight):
    x16, weight16 = x.astype(jnp.bfloat16), weight.astype(jnp.bfloat16)
    # Keeping the bf16 copies as residuals costs half of plain autodiff's float32 x.
    return _contract_last(x16, weight16), (x16, weight16)


def _bf16_matmul_nt_backward(residuals, grad_out):
    x16, weight16 = residuals
    grad16 = grad_out.astype(jnp.bfloat16)
    grad_x = _contract_inner(grad16, weight16)  # (B, out) x (out, in): NN.
    # grad_out.T @ x, with grad_out.T a real copy: (out, B) x (B, in) is NN too.
    grad_weight = _contract_inner(_row_major_transpose(grad16), x16)
    return grad_x, grad_weight


_bf16_matmul_nt.defvjp(_bf16_matmul_nt_forward, _bf16_matmul_nt_backward)


def init_equalized_linear(key, in_dim: int, out_dim: int, lr_multiplier: float) -> dict:
    """StyleGAN's equalized-learning-rate fully connected layer.

    The stored weight is N(0, 1) / lr_multiplier, so the optimizer sees ~1/lr_multiplier sized
    values and the effective learning rate of the layer is lr_multiplier times smaller.

    Returns:
        ``{"weights": (out, in), "bias": (out,)}`` in the original's [out, in] layout.
    """
    weights = jax.random.normal(key, (out_dim, in_dim), jnp.float32) / lr_multiplier
    return {"weights": weights, "bias": jnp.zeros((out_dim,), jnp.float32)}


def apply_equalized_linear(
    params: dict, x: jax.Array, lr_multiplier: float, precision: str = "float32"
) -> jax.Array:
    """(B, in) -> (B, out) with effective weight ``weights * lr_mul / sqrt(in)``."""
    fan_in = params["weights"].shape[1]
    weight_gain = lr_multiplier / math.sqrt(fan_in)
    # Scaling the (B, out) product instead of the (out, in) weight is the same math and keeps
    # the weight read by the matmul untouched, which lets XLA skip a weight-sized temporary.
    y = matmul_nt(x, params["weights"], precision) * weight_gain
    return y + params["bias"] * lr_multiplier


def leaky_relu(x: jax.Array, negative_slope: float) -> jax.Array:
    """LeakyReLU without StyleGAN's sqrt(2) gain, as the original's layers apply it.

    Written as one product, so its gradient is one product too: ``where(x >= 0, x, x * s)``
    reads x in both branches, and autodiff adds their two cotangents in a separate pass over
    each (B, width) activation. The values are bitwise the same either way.
    """
    return x * jnp.where(x >= 0, 1.0, negative_slope).astype(x.dtype)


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


def apply_linear(params: dict, x: jax.Array, precision: str = "float32") -> jax.Array:
    """(B, in) -> (B, out)."""
    return matmul_nt(x, params["weight"], precision) + params["bias"]


def apply_linear_to_concat(
    params: dict, leading: jax.Array, trailing: jax.Array, precision: str = "float32"
) -> jax.Array:
    """``apply_linear`` of ``[leading ‖ trailing]`` (B, a + b) -> (B, out), with ``trailing``
    held constant: no gradient reaches it.

    For a layer whose input is partly data (the prior's condition). Autodiff of the plain
    form computes the whole (B, a + b) input gradient and then slices it; XLA does not move
    the slice into the product, so the data columns' share of it is computed and thrown
    away (the decoder's first layer: 2/3 of its input gradient). Here the backward forms only
    the leading columns' product. Values and gradients are bitwise those of the plain form.
    """
    return _linear_to_concat(params, leading, jax.lax.stop_gradient(trailing), precision)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _linear_to_concat(params, leading, trailing, precision):
    return apply_linear(params, jnp.concatenate([leading, trailing], axis=-1), precision)


def _linear_to_concat_forward(params, leading, trailing, precision):
    return _linear_to_concat(params, leading, trailing, precision), (params, leading, trailing)


def _linear_to_concat_backward(precision, residuals, grad_out):
    params, leading, trailing = residuals
    x = jnp.concatenate([leading, trailing], axis=-1)  # The forward's own, which XLA reuses.
    # The weight's and the bias's gradients as autodiff of apply_linear gives them...
    (grad_params,) = jax.vjp(lambda p: apply_linear(p, x, precision), params)[1](grad_out)
    # ... and the input's for the leading columns only: the same products, fewer of them.
    leading_weight = params["weight"][:, : leading.shape[-1]]
    _, pull_leading = jax.vjp(lambda lead: matmul_nt(lead, leading_weight, precision), leading)
    (grad_leading,) = pull_leading(grad_out)
    return grad_params, grad_leading, jnp.zeros_like(trailing)


_linear_to_concat.defvjp(_linear_to_concat_forward, _linear_to_concat_backward)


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
