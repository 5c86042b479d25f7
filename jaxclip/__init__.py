"""Pure-JAX Audio-Video CLIP for STEVE-Audio: layers, mapping nets, loss, optimizer, training."""

from jaxclip.threefry_cpu import unroll_threefry_on_cpu

__version__ = "0.1.0"

# Same bits, fewer passes: every run's PRNG draws (the prior's noise each step, the epochs'
# permutations) take one fused pass on CPU instead of a rolled loop.
unroll_threefry_on_cpu()
