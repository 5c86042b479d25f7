"""Loading MineCLIP's video encoder from the files it ships in, and writing the official layout.

Accepted files (read with ``torch.load(weights_only=True)``):

* the official ``attn.pth``: ``ckpt["state_dict"]``, every key prefixed ``model.``; the image
  encoder under ``model.clip_model.vision_model.*`` (repeated under ``model.image_encoder.*``
  and ``model.reward_head.clip_model.vision_model.*``), the pooling transformer under
  ``model.temporal_encoder.attn.model.*``, and the text tower, which is ignored;
* steve_multimodal's full ``avclip.pth``: ``vision_encoder.*`` and
  ``temporal_encoder.attn.model.*`` (beside the AST and the projections).

Sizes are read off the tensors, so small random-init checkpoints in either layout load too.
"""

from jaxclip.errors import UserInputError
from policy_bridge.media.video import FRAME_HEIGHT, FRAME_WIDTH
from policy_bridge.models.mineclip_model import (
    HEAD_WIDTH,
    MineClipVideoEncoder,
    TemporalTransformer,
    VisionTransformer,
)
from policy_bridge.models.torch_files import load_state_dict_file

OFFICIAL_VISION = "model.clip_model.vision_model."
OFFICIAL_VISION_COPIES = ("model.image_encoder.", "model.reward_head.clip_model.vision_model.")
OFFICIAL_TEMPORAL = "model.temporal_encoder.attn.model."
AVCLIP_VISION = "vision_encoder."
AVCLIP_TEMPORAL = "temporal_encoder.attn.model."


def _with_prefix(state: dict, prefix: str) -> dict:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def split_video_state(state: dict, source) -> tuple[dict, dict, tuple[str, str]]:
    """(image encoder keys, temporal keys, their prefixes) of either accepted layout."""
    for vision, temporal in (
        (OFFICIAL_VISION, OFFICIAL_TEMPORAL),
        (AVCLIP_VISION, AVCLIP_TEMPORAL),
    ):
        image = _with_prefix(state, vision)
        if image:
            return image, _with_prefix(state, temporal), (vision, temporal)
    raise UserInputError(
        f"{source}: neither an official MineCLIP attn.pth (no {OFFICIAL_VISION}* keys) nor an "
        f"original avclip.pth (no {AVCLIP_VISION}* keys)"
    )


def _size(state: dict, key: str, axis: int, source, prefix: str) -> int:
    if key not in state:
        raise UserInputError(f"{source}: {prefix}{key} is missing")
    return int(state[key].shape[axis])


def _strict_load(module, state: dict, source, prefix: str) -> None:
    """Loads with strict=True after naming the first key that is missing, extra or misshapen."""
    expected = module.state_dict()
    for key, tensor in expected.items():
        if key not in state:
            raise UserInputError(f"{source}: {prefix}{key} is missing")
        if tuple(state[key].shape) != tuple(tensor.shape):
            raise UserInputError(
                f"{source}: {prefix}{key} has shape {tuple(state[key].shape)}, "
                f"expected {tuple(tensor.shape)}"
            )
    unexpected = [key for key in state if key not in expected]
    if unexpected:
        raise UserInputError(f"{source}: unexpected key {prefix}{unexpected[0]}")
    module.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)


def video_encoder_from_state(state: dict, source) -> MineClipVideoEncoder:
    """An eval-mode encoder from a state_dict in either layout, sizes read off its tensors."""
    image_state, temporal_state, (vision, temporal) = split_video_state(state, source)
    if not temporal_state:
        raise UserInputError(f"{source}: no {temporal}* keys; the attn variant's pooling is needed")
    patch = _size(image_state, "conv1.weight", 2, source, vision)
    layers = 1 + max(
        (int(k.split(".")[1]) for k in image_state if k.startswith("blocks.")), default=-1
    )
    image = VisionTransformer(
        width=_size(image_state, "conv1.weight", 0, source, vision),
        layers=layers,
        output_dim=_size(image_state, "projection", 1, source, vision),
        patch=patch,
        grid=(FRAME_HEIGHT // patch, FRAME_WIDTH // patch),
    )
    blocks = sum(1 for k in temporal_state if k.endswith(".1.to_q.weight"))
    pooling = TemporalTransformer(
        dim=_size(temporal_state, "pos_emb.emb.weight", 1, source, temporal),
        depth=blocks,
        heads=max(
            1,
            _size(temporal_state, "attn_layers.layers.0.1.to_q.weight", 0, source, temporal)
            // HEAD_WIDTH,
        ),
        max_seq_len=_size(temporal_state, "pos_emb.emb.weight", 0, source, temporal),
    )
    _strict_load(image, image_state, source, vision)
    _strict_load(pooling, temporal_state, source, temporal)
    return MineClipVideoEncoder(image, pooling).eval()


def load_mineclip(path) -> MineClipVideoEncoder:
    """MineCLIP's video encoder from an official ``attn.pth`` or an original ``avclip.pth``."""
    return video_encoder_from_state(load_state_dict_file(path), path)


def official_attn_state_dict(encoder: MineClipVideoEncoder) -> dict:
    """The encoder's weights laid out as the official ``attn.pth``'s ``state_dict`` (the image
    encoder under all three of its prefixes; no text tower, which nothing here reads)."""
    image = encoder.image_encoder.state_dict()
    state = {f"{OFFICIAL_VISION}{k}": v for k, v in image.items()}
    for prefix in OFFICIAL_VISION_COPIES:
        state.update({f"{prefix}{k}": v.clone() for k, v in image.items()})
    state.update(
        {f"{OFFICIAL_TEMPORAL}{k}": v for k, v in encoder.temporal_encoder.state_dict().items()}
    )
    return state
