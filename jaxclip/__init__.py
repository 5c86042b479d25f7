"""Pure-JAX Audio-Video CLIP for STEVE-Audio.

``jaxclip.nn`` holds the model math (layers, mapping networks, AdamW), ``jaxclip.clip`` the
AV-CLIP (model, loss, training step, runs), ``jaxclip.data`` the readers, ``jaxclip.parallel``
the device mesh and multi-process runtime, and ``jaxclip.train`` the engine any model trains
on.

Importing the package changes nothing in JAX. ``enable_fast_cpu_prng()`` (which the
``steve-audio`` command calls) makes every PRNG draw on CPU one fused pass instead of a
rolled loop: the same bits, faster (``jaxclip.threefry_cpu``). Library users call it once
before their first draw, if they want it.
"""

from jaxclip.threefry_cpu import unroll_threefry_on_cpu as enable_fast_cpu_prng

__version__ = "0.1.0"

__all__ = ["enable_fast_cpu_prng"]
