"""How fast this host's matrix products run: the rate of a product, and whether XLA's bf16
products here are fast enough for a bf16 run to gain (the warning every bf16 training run
on a CPU starts with, and the benches' host peak)."""

import time

import jax
import jax.numpy as jnp
import numpy as np

PEAK_SIZE = 2048  # The square products the peak is taken on.
PEAK_SECONDS = 0.5  # Per framework: enough repeats of a product to fill this.


def product_rate(run, flops: int, seconds: float) -> float:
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
    return product_rate(lambda: dot(x, x).block_until_ready(), 2 * size**3, seconds)


# XLA's bf16 products must beat float32's by this much for a bf16 run to gain: the run
# also converts every layer's operands, which a product no faster than float32 cannot repay.
XLA_BF16_GAIN = 1.2


def xla_bf16_probe(size: int = 512, seconds: float = 0.1) -> tuple[bool, float, float]:
    """(whether ``--precision bf16`` trains faster here, XLA's bf16 product FLOP/s,
    float32's), from a short product of each on this backend."""
    bf16 = jax_product_rate("bf16", size, seconds)
    float32 = jax_product_rate("float32", size, seconds)
    return bf16 >= XLA_BF16_GAIN * float32, bf16, float32
