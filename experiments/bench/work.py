"""How close a training step comes to the host's limit: the step's floating-point work,
counted from the layer shapes, the rate it reached, and the host's measured peak for that
precision (the better of ``jnp.dot`` and ``torch.mm`` on large square products).

The counts are of the products only (2 FLOPs a multiply-add); LayerNorms, activations, the
optimizer and the host's share of a step are the time a rate below the peak leaves over.
"""

import dataclasses
from collections.abc import Callable

from jaxclip.parallel.product_rate import PEAK_SECONDS, PEAK_SIZE, jax_product_rate, product_rate
from policy_bridge.peers import torch_product, torch_threads

PROBE_SIZE = 256  # The quick product that tells whether torch's bf16 products are native.
# torch's bf16 product at under this share of its float32 rate has no native support here
# (a CPU without AVX-512 BF16 or AMX falls back to a slow path, 1/50 of float32 or less).
NATIVE_BF16_SHARE = 0.5


def torch_product_rate(
    dtype: str, size: int = PEAK_SIZE, seconds: float = PEAK_SECONDS, device: str = "cpu"
) -> float:
    """FLOP/s of ``torch.mm`` on ``size``² operands of ``dtype``."""
    return product_rate(torch_product(dtype, size, device), 2 * size**3, seconds)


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


# Short windows each precision is timed in, the best kept: a virtual machine's vCPUs may stall
# for a whole window while the hypervisor runs other work, which only ever slows a product.
PROBE_WINDOWS = 3


def torch_bf16_probe(
    size: int = PROBE_SIZE, seconds: float = 0.1, rate=None
) -> tuple[bool, float, float]:
    """(whether torch's bf16 products run natively here, their FLOP/s, float32's), from the
    best of ``PROBE_WINDOWS`` short products of each, taken in turn. ``rate(dtype, size,
    seconds)``: ``torch_product_rate``, or a stand-in."""
    rate = rate or torch_product_rate
    rates = {"bf16": 0.0, "float32": 0.0}
    for _ in range(PROBE_WINDOWS):
        for dtype in rates:
            rates[dtype] = max(rates[dtype], rate(dtype, size, seconds))
    bf16, float32 = rates["bf16"], rates["float32"]
    return bf16 >= NATIVE_BF16_SHARE * float32, bf16, float32


@dataclasses.dataclass(frozen=True)
class Measures:
    """What a training bench times with: its JAX and torch contenders (each builds a round),
    the host's peak, torch's bf16 probe, the product forms' rates and the breakdown's rounds,
    where the bench reads them. A test hands stand-ins of known speed instead."""

    jax: Callable
    torch: Callable
    host_peak: Callable = host_peak
    torch_bf16_probe: Callable = torch_bf16_probe
    product_rates: Callable | None = None
    breakdown_rounds: Callable | None = None
