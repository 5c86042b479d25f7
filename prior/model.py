"""The CVAE of REFERENCE §2 as pure functions.

Each MLP is Linear, LayerNorm, ReLU, Linear, LayerNorm, ReLU, Linear. Params use semantic
names; ``policy_bridge`` maps them to the original ``encoder.{0,1,3,4,6}`` keys.
"""

import jax
import jax.numpy as jnp

from jaxclip.nn.layers import (
    apply_layer_norm,
    apply_linear,
    apply_linear_to_concat,
    init_layer_norm,
    init_linear,
)
from prior.config import PriorConfig


def init_mlp(key, in_dim: int, hidden_dim: int, out_dim: int) -> dict:
    """``{"input", "input_norm", "hidden", "hidden_norm", "output"}``, torch's default init."""
    input_key, hidden_key, output_key = jax.random.split(key, 3)
    return {
        "input": init_linear(input_key, in_dim, hidden_dim),
        "input_norm": init_layer_norm(hidden_dim),
        "hidden": init_linear(hidden_key, hidden_dim, hidden_dim),
        "hidden_norm": init_layer_norm(hidden_dim),
        "output": init_linear(output_key, hidden_dim, out_dim),
    }


def apply_conditioned_mlp(
    params: dict, x: jax.Array, condition: jax.Array, eps: float, precision: str = "float32"
) -> jax.Array:
    """The MLP of ``[x ‖ condition]`` (B, in) -> (B, out); ``precision`` is what the matmuls
    read (jaxclip.nn.layers). The condition is data, held constant (no gradient reaches it), so
    the backward skips its share of the input gradient."""
    h = apply_linear_to_concat(params["input"], x, condition, precision)
    return _after_input_layer(params, h, eps, precision)


def _after_input_layer(params: dict, h: jax.Array, eps: float, precision: str) -> jax.Array:
    h = jax.nn.relu(apply_layer_norm(params["input_norm"], h, eps))
    h = apply_linear(params["hidden"], h, precision)
    h = jax.nn.relu(apply_layer_norm(params["hidden_norm"], h, eps))
    return apply_linear(params["output"], h, precision)


def init_cvae(key, config: PriorConfig) -> dict:
    """``{"encoder": mlp, "decoder": mlp}``."""
    encoder_key, decoder_key = jax.random.split(key)
    return {
        "encoder": init_mlp(
            encoder_key,
            config.input_dim + config.condition_dim,
            config.hidden_dim,
            2 * config.latent_dim,
        ),
        "decoder": init_mlp(
            decoder_key,
            config.latent_dim + config.condition_dim,
            config.hidden_dim,
            config.input_dim,
        ),
    }


def encode(params: dict, visual, condition, config: PriorConfig, precision: str = "float32"):
    """[visual (B, 512) ‖ condition (B, 512)] -> mu (B, latent), logvar (B, latent)."""
    stats = apply_conditioned_mlp(
        params["encoder"], visual, condition, config.layer_norm_eps, precision
    )
    return jnp.split(stats, 2, axis=-1)


def decode(params: dict, z, condition, config: PriorConfig, precision: str = "float32"):
    """[z (B, latent) ‖ condition (B, 512)] -> predicted visual embedding (B, 512)."""
    return apply_conditioned_mlp(params["decoder"], z, condition, config.layer_norm_eps, precision)


def sample_goal(params: dict, condition, config: PriorConfig, *, key=None, samples: int = 1):
    """Visual goals for conditions (B, 512) -> (B, 512).

    With ``key=None`` the mode is deterministic (z = 0, STEVE-1's TranslatorVAE option);
    otherwise z ~ N(0, I), and the decodings of ``samples`` draws are averaged.
    """
    if key is None:
        z = jnp.zeros((condition.shape[0], config.latent_dim), condition.dtype)
        return decode(params, z, condition, config)
    z = jax.random.normal(key, (samples, condition.shape[0], config.latent_dim), condition.dtype)
    decoded = jax.vmap(lambda one_z: decode(params, one_z, condition, config))(z)
    return jnp.mean(decoded, axis=0)
