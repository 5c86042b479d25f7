"""STEVE-1 rollouts on goal embeddings: the loop, its recordings, metrics and summary plot."""
