"""Export of trained JAX params to the torch checkpoint layouts of REFERENCE §3.

One explicit table per model maps our param paths to the original ``state_dict`` keys; every
shape is asserted, and a base checkpoint with missing or unknown keys is refused.
"""

import numpy as np

from jaxclip.errors import UserInputError

PROJECTIONS = {"audio": "audio_projection", "video": "video_projection"}
PRIOR_INDEX = {"input": 0, "input_norm": 1, "hidden": 3, "hidden_norm": 4, "output": 6}


def mapping_key_table(params: dict, state: dict) -> dict[str, np.ndarray]:
    """One mapping net's keys (``bn.*``, ``linear_{i}.weights/bias``, ``w_avg``) -> arrays, in
    the stored equalized-LR layout (not the effective weights)."""
    table = {
        "bn.weight": params["bn"]["weight"],
        "bn.bias": params["bn"]["bias"],
        "bn.running_mean": state["bn"]["running_mean"],
        "bn.running_var": state["bn"]["running_var"],
        "bn.num_batches_tracked": np.asarray(state["bn"]["num_batches_tracked"], np.int64),
    }
    for i, layer in enumerate(params["layers"]):
        table[f"linear_{i}.weights"] = layer["weights"]
        table[f"linear_{i}.bias"] = layer["bias"]
    out_dim = params["layers"][-1]["bias"].shape[0]
    table["w_avg"] = np.zeros((out_dim,), np.float32)  # Unused, kept for the layout.
    return {key: np.asarray(value) for key, value in table.items()}


def clip_key_table(params: dict, model_state: dict) -> dict[str, np.ndarray]:
    """Original AV-CLIP projection keys -> arrays: both towers and ``logit_scale``."""
    table = {"logit_scale": np.asarray(params["logit_scale"], np.float32).reshape(())}
    for tower, prefix in PROJECTIONS.items():
        for key, value in mapping_key_table(params[tower], model_state[tower]).items():
            table[f"{prefix}.{key}"] = value
    return table


def prior_key_table(params: dict) -> dict[str, np.ndarray]:
    """CVAE keys ``{encoder,decoder}.{0,1,3,4,6}.{weight,bias}`` -> arrays, torch layout."""
    return {
        f"{part}.{PRIOR_INDEX[name]}.{leaf}": np.asarray(value)
        for part in ("encoder", "decoder")
        for name, layer in params[part].items()
        for leaf, value in layer.items()
    }


def to_torch_state_dict(table: dict[str, np.ndarray]) -> dict:
    import torch

    return {
        key: torch.from_numpy(np.ascontiguousarray(value).copy()) for key, value in table.items()
    }


def merge_into_base(base: dict, projections: dict, source: str) -> dict:
    """Replaces the projection keys of a full original AV-CLIP state_dict.

    Every key of ours must exist in ``base`` with the same shape, and ``base`` may hold no
    projection key we do not write (it would be a different architecture).
    """
    prefixes = tuple(f"{p}." for p in PROJECTIONS.values()) + ("logit_scale",)
    base_projection_keys = {key for key in base if key.startswith(prefixes)}
    missing = sorted(set(projections) - set(base))
    unknown = sorted(base_projection_keys - set(projections))
    if missing or unknown:
        raise UserInputError(
            f"{source}: projection keys differ from the export (missing in base: {missing[:3]}, "
            f"unknown in base: {unknown[:3]})"
        )
    for key, tensor in projections.items():
        if tuple(base[key].shape) != tuple(tensor.shape):
            raise UserInputError(
                f"{source}: {key} has shape {tuple(base[key].shape)}, "
                f"the export has {tuple(tensor.shape)}"
            )
    return {**base, **projections}
