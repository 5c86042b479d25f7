"""The CVAE prior: from audio-CLIP embeddings to MineCLIP visual goals, in pure JAX."""
