"""Pure-JAX Audio-Video CLIP for STEVE-Audio: layers, mapping nets, loss, optimizer, training."""

__version__ = "0.1.0"
