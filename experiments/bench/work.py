"""How close a training step comes to the host's limit: the step's floating-point work,
counted from the layer shapes, the rate it reached, and the host's measured peak for that
precision (the better of ``jnp.dot`` and ``torch.mm`` on large square products).

The counts are of the products only (2 FLOPs a multiply-add); LayerNorms, activations, the
optimizer and the host's share of a step are the time a rate below the peak leaves over.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.nn.mapping import MappingConfig
from policy_bridge.peers import torch_product, torch_threads

PEAK_SIZE = 2048  # The square products the peak is taken on.
PEAK_SECONDS = 0.5  # Per framework: enough repeats of a product to fill this.
PROBE_SIZE = 256  # The quick product that tells whether torch's bf16 products are native.
# torch's bf16 product at under this share of its float32 rate has no native support here
# (a CPU without AVX-512 BF16 or AMX falls back to a slow path, 1/50 of float32 or less).
NATIVE_BF16_SHARE = 0.5


def tower_products(widths: list[int], input_needs_gradient: bool = False) -> int:
    """FLOPs per sample of a stack of dense layers ``widths[0] -> ... -> widths[-1]``,
    forward and backward: each layer's forward product, its weight gradient (as large), and
    its input gradient, which the first layer skips when its input is data."""
    layers = [2 * a * b for a, b in zip(widths[:-1], widths[1:], strict=True)]
    input_gradients = layers if input_needs_gradient else layers[1:]
    return 2 * sum(layers) + sum(input_gradients)


def clip_step_flops(audio: MappingConfig, video: MappingConfig, batch_size: int) -> int:
    """One AV-CLIP step: both mapping networks on the batch, and the B x B logits (forward
    2·B²·D, their two gradients as much again each)."""
    towers = tower_products(audio.widths()) + tower_products(video.widths())
    logits = 3 * 2 * batch_size * batch_size * audio.out_dim
    return batch_size * towers + logits


def prior_step_flops(config, batch_size: int) -> int:
    """One CVAE step. Encoder [visual ‖ condition] -> hidden -> hidden -> (mu, logvar): its
    input is data. Decoder [z ‖ condition] -> hidden -> hidden -> visual: the gradient reaches
    z through its first layer, never the condition."""
    hidden, latent = config.hidden_dim, config.latent_dim
    encoder = tower_products([config.input_dim + config.condition_dim, hidden, hidden, 2 * latent])
    decoder = tower_products([latent + config.condition_dim, hidden, hidden, config.input_dim])
    z_gradient = 2 * latent * hidden
    return batch_size * (encoder + decoder + z_gradient)


def _rate(run, flops: int, seconds: float) -> float:
    """FLOP/s of ``run()`` (one product, blocking), repeated for about ``seconds``."""
    run()
    best, spent = 0.0, 0.0
    while spent < seconds:
        started = time.perf_counter()
        run()
        took = time.perf_counter() - started
        spent += took
        best = max(best, flops / took)
    return best


def jax_product_rate(dtype: str, size: int = PEAK_SIZE, seconds: float = PEAK_SECONDS) -> float:
    """FLOP/s of ``jnp.dot`` on ``size``² operands of ``dtype`` (float32 accumulation)."""
    kind = jnp.bfloat16 if dtype == "bf16" else jnp.float32
    x = jnp.asarray(np.random.default_rng(0).standard_normal((size, size)), kind)
    dot = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
    return _rate(lambda: dot(x, x).block_until_ready(), 2 * size**3, seconds)


def torch_product_rate(
    dtype: str, size: int = PEAK_SIZE, seconds: float = PEAK_SECONDS, device: str = "cpu"
) -> float:
    """FLOP/s of ``torch.mm`` on ``size``² operands of ``dtype``."""
    return _rate(torch_product(dtype, size, device), 2 * size**3, seconds)


def host_peak(precision: str, device: str = "cpu", torch_too: bool = True) -> dict:
    """The better of ``jnp.dot`` and ``torch.mm`` on ``PEAK_SIZE``² products at
    ``precision``, with each one's rate and the threads torch uses. ``torch_too=False``
    leaves torch out (its bf16 products where they are not native: seconds each)."""
    rates = {"jnp.dot": jax_product_rate(precision)}
    if torch_too:
        rates["torch.mm"] = torch_product_rate(precision, device=device)
    best = max(rates, key=rates.get)
    return {"rates": rates, "best": best, "peak": rates[best], "threads": torch_threads()}


def peak_line(precision: str, peak: dict) -> str:
    rates = ", ".join(f"{name} {rate / 1e9:.0f}" for name, rate in peak["rates"].items())
    return (
        f"host peak, {precision} {PEAK_SIZE}^3 products: {peak['peak'] / 1e9:.0f} GFLOP/s "
        f"({rates}; torch on {peak['threads']} threads)"
    )


def work_line(name: str, step_flops: int, steps_per_second: float, peak: dict) -> str:
    """One contender's step: its work, the rate it reached and its share of the host's peak."""
    rate = step_flops * steps_per_second
    return (
        f"  {name:34s} {step_flops / 1e9:8.2f} GFLOP a step, {rate / 1e9:7.1f} GFLOP/s = "
        f"{rate / peak['peak']:6.1%} of the host's peak"
    )


def torch_bf16_probe(size: int = PROBE_SIZE, seconds: float = 0.1) -> tuple[bool, float, float]:
    """(whether torch's bf16 products run natively here, their FLOP/s, float32's), from a
    short product of each."""
    bf16 = torch_product_rate("bf16", size, seconds)
    float32 = torch_product_rate("float32", size, seconds)
    return bf16 >= NATIVE_BF16_SHARE * float32, bf16, float32


# XLA's bf16 products must beat float32's by this much for a bf16 run to gain: the run
# also converts every layer's operands, which a product no faster than float32 cannot repay.
XLA_BF16_GAIN = 1.2


def xla_bf16_probe(size: int = 512, seconds: float = 0.1) -> tuple[bool, float, float]:
    """(whether ``--precision bf16`` trains faster here, XLA's bf16 product FLOP/s,
    float32's), from a short product of each on this backend."""
    bf16 = jax_product_rate("bf16", size, seconds)
    float32 = jax_product_rate("float32", size, seconds)
    return bf16 >= XLA_BF16_GAIN * float32, bf16, float32
