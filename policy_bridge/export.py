"""Export of trained JAX params to the torch checkpoint layouts of REFERENCE §3.

One explicit table per model maps our param paths to the original ``state_dict`` keys; every
shape is asserted, and a base checkpoint with missing or unknown keys is refused.
"""

import numpy as np

from jaxclip.errors import UserInputError, option

PROJECTIONS = {"audio": "audio_projection", "video": "video_projection"}
# Top-level modules of the original's full ``ClipModel`` state_dict; the encoders are frozen.
ORIGINAL_ENCODER_PARTS = ("vision_encoder", "audio_encoder")
ORIGINAL_CLIP_PARTS = (
    *ORIGINAL_ENCODER_PARTS,
    "temporal_encoder",
    *PROJECTIONS.values(),
    "logit_scale",
)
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
    """Arrays -> tensors of exactly the same shape and dtype.

    ``np.array(copy=True)`` rather than ``np.ascontiguousarray``: the latter turns a 0-dim
    array into shape (1,), and the original's ``logit_scale`` and ``num_batches_tracked`` are
    0-dim. ``strict=True`` loading would hide that; a merge into a real checkpoint would not.
    """
    import torch

    return {
        key: torch.from_numpy(np.array(value, copy=True, order="C")) for key, value in table.items()
    }


def merge_into_base(base: dict, projections: dict, source: str) -> dict:
    """Replaces the projection keys of a full original ``ClipModel`` state_dict.

    The base must be laid out like the original's full checkpoint: its frozen encoders under
    ``vision_encoder.*``, ``audio_encoder.*`` (and ``temporal_encoder.*`` with pooling) are
    carried through untouched. Every key of ours must exist in ``base`` with the same shape and
    dtype, and ``base`` may hold no projection key we do not write (it would be a different
    architecture).
    """
    top_level = {key.split(".", 1)[0] for key in base}
    unknown_parts = sorted(top_level - set(ORIGINAL_CLIP_PARTS))
    if unknown_parts:
        raise UserInputError(
            f"{source}: not an original AV-CLIP checkpoint (unexpected top-level key "
            f"{unknown_parts[0]!r}; expected only {', '.join(ORIGINAL_CLIP_PARTS)})"
        )
    absent_encoders = [part for part in ORIGINAL_ENCODER_PARTS if part not in top_level]
    if absent_encoders:
        raise UserInputError(
            f"{source}: has no {absent_encoders[0]}.* keys; {option('base_checkpoint')} takes the "
            "original's full checkpoint, encoders included"
        )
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
        if base[key].dtype != tensor.dtype:
            raise UserInputError(
                f"{source}: {key} has dtype {base[key].dtype}, the export has {tensor.dtype}"
            )
    return {**base, **projections}
