"""Copies our JAX params into the torch modules of policy_bridge, by the original key names."""

import numpy as np
import torch


def load_mapping_into_torch(module, params: dict, state: dict) -> None:
    """Fills a policy_bridge MappingNetwork from one JAX mapping net's params and state."""
    tensors = {
        "bn.weight": params["bn"]["weight"],
        "bn.bias": params["bn"]["bias"],
        "bn.running_mean": state["bn"]["running_mean"],
        "bn.running_var": state["bn"]["running_var"],
        "bn.num_batches_tracked": np.asarray(state["bn"]["num_batches_tracked"], np.int64),
        "w_avg": np.zeros(module.w_avg.shape, np.float32),
    }
    for i, layer in enumerate(params["layers"]):
        tensors[f"linear_{i}.weights"] = layer["weights"]
        tensors[f"linear_{i}.bias"] = layer["bias"]
    module.load_state_dict(
        {k: torch.tensor(np.asarray(v)) for k, v in tensors.items()}, strict=True
    )
