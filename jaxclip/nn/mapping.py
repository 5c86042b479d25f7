"""The StyleGAN-style mapping network of REFERENCE §1: BatchNorm, then equalized-LR layers."""

import dataclasses

import jax
import jax.numpy as jnp

from jaxclip.nn.layers import (
    apply_batch_norm,
    apply_equalized_linear,
    init_batch_norm,
    init_equalized_linear,
    leaky_relu,
)

# Every layer is its own traced and compiled operation (the net is unrolled, not scanned), so
# tracing and compiling grow with the count: far past the paper's 10, a size that fits in
# memory can still compile for hours. Commands refuse more.
MAX_NUM_LAYERS = 256
LAYER_LIMIT_REASON = (
    f"at most {MAX_NUM_LAYERS}: each layer is traced and compiled on its own, so a deeper net "
    "compiles for minutes to hours (the paper uses 10)"
)


@dataclasses.dataclass(frozen=True)
class MappingConfig:
    """One StyleGAN-style mapping network (REFERENCE §1)."""

    in_dim: int  # 527 for AST logits, 512 for MineCLIP video embeddings.
    out_dim: int = 512  # The shared audio-video CLIP space.
    hidden_dim: int = 1024  # Width of the 9 hidden layers in the original.
    num_layers: int = 10  # Equalized-LR layers; the original uses 10.
    lr_multiplier: float = 0.01  # StyleGAN's trick: stored weights are ~100x, effective lr 0.01x.
    leaky_slope: float = 0.2  # LeakyReLU after every layer, the last one included.
    bn_momentum: float = 0.1  # torch BatchNorm1d default, as the original.
    bn_eps: float = 1e-5  # torch BatchNorm1d default, as the original.

    def widths(self) -> list[int]:
        """Layer widths from input to output: in -> hidden x (num_layers-1) -> out."""
        return [self.in_dim] + [self.hidden_dim] * (self.num_layers - 1) + [self.out_dim]


def init_mapping(key, config: MappingConfig) -> tuple[dict, dict]:
    """Returns ``(params, state)`` for one mapping network.

    params: ``{"bn": {...}, "layers": [{"weights", "bias"}, ...]}``; state: ``{"bn": {...}}``.
    """
    widths = config.widths()
    layer_keys = jax.random.split(key, config.num_layers)
    layers = [
        init_equalized_linear(layer_keys[i], widths[i], widths[i + 1], config.lr_multiplier)
        for i in range(config.num_layers)
    ]
    bn_params, bn_state = init_batch_norm(config.in_dim)
    return {"bn": bn_params, "layers": layers}, {"bn": bn_state}


def apply_mapping(
    params: dict,
    state: dict,
    x: jax.Array,
    config: MappingConfig,
    *,
    train: bool,
    mask: jax.Array | None = None,
    precision: str = "float32",
    lr_multiplier=None,
    leaky_slope=None,
) -> tuple[jax.Array, dict]:
    """(B, in_dim) -> (B, out_dim), unnormalised.

    Every layer, the last one included, is followed by LeakyReLU: the original passes its
    activation flag into the bias slot, and the published checkpoints were trained that way.
    ``mask`` (B,) limits the training-mode BatchNorm statistics to the rows it marks.
    ``precision`` is what the layers' matmuls read (``jaxclip.nn.layers.PRECISIONS``).
    ``lr_multiplier`` and ``leaky_slope``: a program's traced inputs, read in place of
    ``config``'s values (a sweep trains trials of several values in one program).
    """
    lr_multiplier = config.lr_multiplier if lr_multiplier is None else lr_multiplier
    leaky_slope = config.leaky_slope if leaky_slope is None else leaky_slope
    h, bn_state = apply_batch_norm(
        params["bn"],
        state["bn"],
        x,
        train=train,
        momentum=config.bn_momentum,
        eps=config.bn_eps,
        mask=mask,
    )
    for layer in params["layers"]:
        h = apply_equalized_linear(layer, h, lr_multiplier, precision)
        h = leaky_relu(h, leaky_slope)
    return h, {"bn": bn_state}


def l2_normalize(x: jax.Array, eps: float = 1e-12) -> jax.Array:
    """Row-wise L2 normalisation, guarded against all-zero rows (LeakyReLU outputs can be 0).

    Each row is first divided by its largest magnitude, so squaring can neither overflow
    (entries of ~1e20 would square to inf in float32 and normalise to 0) nor underflow.
    """
    scale = jnp.max(jnp.abs(x), axis=-1, keepdims=True)
    unit = x / jnp.where(scale > 0, scale, 1)
    return unit / jnp.maximum(jnp.linalg.norm(unit, axis=-1, keepdims=True), eps)
