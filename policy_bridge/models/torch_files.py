"""Reading and writing torch checkpoint files safely and atomically."""

from jaxclip.errors import UserInputError
from jaxclip.fileio import atomic_path, torch_load_reason


def load_state_dict_file(path) -> dict:
    """A ``{'state_dict': sd}`` or bare ``sd`` torch file, read with weights_only=True."""
    import torch

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserInputError(f"{path}: file not found") from None
    except Exception as error:  # Unsafe pickles and corrupt files raise many types.
        raise UserInputError(
            f"{path}: not a safe torch checkpoint: {torch_load_reason(error)}"
        ) from None
    state_dict = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(state_dict, dict) or not all(
        isinstance(v, torch.Tensor) for v in state_dict.values()
    ):
        raise UserInputError(f"{path}: expected a state_dict of tensors")
    return state_dict


def save_torch_atomic(path, obj) -> None:
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def save_safetensors_atomic(path, state_dict: dict, metadata: dict[str, str]) -> None:
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in state_dict.items()}, str(tmp), metadata)
