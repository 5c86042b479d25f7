"""Model math in pure JAX and numpy: layers, the mapping networks, AdamW, retrieval metrics.

The names a script uses::

    from jaxclip.nn import MappingConfig, init_mapping, apply_mapping, adamw, apply_updates
"""

from jaxclip.nn.layers import (
    apply_batch_norm,
    apply_equalized_linear,
    init_batch_norm,
    init_equalized_linear,
    leaky_relu,
)
from jaxclip.nn.mapping import MappingConfig, apply_mapping, init_mapping, l2_normalize
from jaxclip.nn.optim import OptimConfig, adamw, apply_updates, chain, make_optimizer
from jaxclip.nn.retrieval import bidirectional_retrieval

__all__ = [
    "MappingConfig",
    "OptimConfig",
    "adamw",
    "apply_batch_norm",
    "apply_equalized_linear",
    "apply_mapping",
    "apply_updates",
    "bidirectional_retrieval",
    "chain",
    "init_batch_norm",
    "init_equalized_linear",
    "init_mapping",
    "l2_normalize",
    "leaky_relu",
    "make_optimizer",
]
