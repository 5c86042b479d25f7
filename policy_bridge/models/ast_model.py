"""The AST audio encoder through HF transformers' ``ASTForAudioClassification``.

Loads an HF-format directory, or the original ``audioset_10_10_0.4593.pth`` (a DataParallel
state_dict, ``module.``-prefixed, with a timm DeiT body) through ``convert_original_ast``.
"""

import contextlib
from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError

FREQUENCY_BINS = 128
STRIDE = 10  # audioset_10_10: frequency and time strides of 10.
PATCH = 16
TIMM_LAYER_NORM_EPS = 1e-6  # timm's DeiT body; the AST head's LayerNorm keeps torch's 1e-5.
HEAD_LAYER_NORM_EPS = 1e-5
AVCLIP_AST_PREFIX = "audio_encoder."  # Where the original full avclip.pth keeps its AST.
UNUSED_ORIGINAL_KEYS = ("v.head.weight", "v.head.bias", "v.head_dist.weight", "v.head_dist.bias")

# Our target names for each original block part, with the names older transformers releases
# used, so the conversion fits whichever ASTForAudioClassification is installed.
BLOCK_TARGETS = {
    "query": ("layers.{i}.attention.q_proj", "encoder.layer.{i}.attention.attention.query"),
    "key": ("layers.{i}.attention.k_proj", "encoder.layer.{i}.attention.attention.key"),
    "value": ("layers.{i}.attention.v_proj", "encoder.layer.{i}.attention.attention.value"),
    "attn.proj": ("layers.{i}.attention.o_proj", "encoder.layer.{i}.attention.output.dense"),
    "norm1": ("layers.{i}.layernorm_before", "encoder.layer.{i}.layernorm_before"),
    "norm2": ("layers.{i}.layernorm_after", "encoder.layer.{i}.layernorm_after"),
    "mlp.fc1": ("layers.{i}.mlp.fc1", "encoder.layer.{i}.intermediate.dense"),
    "mlp.fc2": ("layers.{i}.mlp.fc2", "encoder.layer.{i}.output.dense"),
}


def original_ast_config(state_dict: dict):
    """An ASTConfig for an original-layout state_dict, sizes read off its tensors."""
    from transformers import ASTConfig

    hidden = state_dict["v.cls_token"].shape[-1]
    layers = 1 + max(int(k.split(".")[2]) for k in state_dict if k.startswith("v.blocks."))
    num_patches = state_dict["v.pos_embed"].shape[1] - 2
    frequency_patches = (FREQUENCY_BINS - PATCH) // STRIDE + 1
    time_patches = num_patches // frequency_patches
    return ASTConfig(
        hidden_size=hidden,
        num_hidden_layers=layers,
        num_attention_heads=max(1, hidden // 64),  # DeiT keeps 64-wide heads at every size.
        intermediate_size=state_dict["v.blocks.0.mlp.fc1.weight"].shape[0],
        patch_size=PATCH,
        frequency_stride=STRIDE,
        time_stride=STRIDE,
        num_mel_bins=FREQUENCY_BINS,
        max_length=(time_patches - 1) * STRIDE + PATCH,
        num_labels=state_dict["mlp_head.1.weight"].shape[0],
        layer_norm_eps=TIMM_LAYER_NORM_EPS,
        hidden_act="gelu",
    )


def convert_original_ast(state_dict: dict, target_keys: set[str]) -> dict:
    """Original AST keys (``module.`` stripped) -> the installed HF model's keys.

    The fused timm ``qkv`` projection is split into query, key and value in that order.
    Raises UserInputError on any key that maps nowhere.
    """
    prefix = "audio_spectrogram_transformer."
    pick = _first_present(target_keys)
    converted = {
        prefix + "embeddings.cls_token": state_dict["v.cls_token"],
        prefix + "embeddings.distillation_token": state_dict["v.dist_token"],
        prefix + "embeddings.position_embeddings": state_dict["v.pos_embed"],
        prefix + "embeddings.patch_embeddings.projection.weight": state_dict[
            "v.patch_embed.proj.weight"
        ],
        prefix + "embeddings.patch_embeddings.projection.bias": state_dict[
            "v.patch_embed.proj.bias"
        ],
        prefix + "layernorm.weight": state_dict["v.norm.weight"],
        prefix + "layernorm.bias": state_dict["v.norm.bias"],
        "classifier.layernorm.weight": state_dict["mlp_head.0.weight"],
        "classifier.layernorm.bias": state_dict["mlp_head.0.bias"],
        "classifier.dense.weight": state_dict["mlp_head.1.weight"],
        "classifier.dense.bias": state_dict["mlp_head.1.bias"],
    }
    consumed = {
        "v.cls_token",
        "v.dist_token",
        "v.pos_embed",
        "v.patch_embed.proj.weight",
        "v.patch_embed.proj.bias",
        "v.norm.weight",
        "v.norm.bias",
        "mlp_head.0.weight",
        "mlp_head.0.bias",
        "mlp_head.1.weight",
        "mlp_head.1.bias",
        *UNUSED_ORIGINAL_KEYS,
    }
    layers = {int(k.split(".")[2]) for k in state_dict if k.startswith("v.blocks.")}
    for i in sorted(layers):
        block = f"v.blocks.{i}."
        for leaf in ("weight", "bias"):
            qkv = state_dict[f"{block}attn.qkv.{leaf}"]
            for part, chunk in zip(("query", "key", "value"), qkv.chunk(3, dim=0), strict=True):
                converted[f"{prefix}{pick(BLOCK_TARGETS[part], i)}.{leaf}"] = chunk
            consumed.add(f"{block}attn.qkv.{leaf}")
            for part in ("attn.proj", "norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                converted[f"{prefix}{pick(BLOCK_TARGETS[part], i)}.{leaf}"] = state_dict[
                    f"{block}{part}.{leaf}"
                ]
                consumed.add(f"{block}{part}.{leaf}")
    unknown = sorted(set(state_dict) - consumed)
    if unknown:
        raise UserInputError(f"AST checkpoint: unexpected keys {unknown[:3]}")
    return converted


def _first_present(target_keys: set[str]):
    def pick(candidates: tuple[str, ...], i: int) -> str:
        for candidate in candidates:
            name = candidate.format(i=i)
            if f"audio_spectrogram_transformer.{name}.weight" in target_keys:
                return name
        return candidates[0].format(i=i)

    return pick


def original_ast_state_dict(raw: dict) -> dict:
    """The AST's own keys (``v.*``, ``mlp_head.*``) from either original file.

    ``audioset_10_10_0.4593.pth`` is a DataParallel state_dict (``module.`` prefix); the
    original full ``avclip.pth`` holds the same AST under ``audio_encoder.``, beside the
    vision and temporal encoders and the projections, which are left out here.
    """
    if any(key.startswith(AVCLIP_AST_PREFIX) for key in raw):
        return {
            key.removeprefix(AVCLIP_AST_PREFIX): value
            for key, value in raw.items()
            if key.startswith(AVCLIP_AST_PREFIX)
        }
    return {key.removeprefix("module."): value for key, value in raw.items()}


@contextlib.contextmanager
def hf_without_bars():
    """transformers draws its own bars for loading and saving a small model's weights, which
    only clutter this project's output; they are off inside, as they were before, after."""
    from transformers.utils import logging as hf_logging

    enabled = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if enabled:
            hf_logging.enable_progress_bar()


def _load_hf_ast_dir(path: Path, model_class):
    """An HF directory: ``config.json`` and safetensors weights. A pickled
    ``pytorch_model.bin`` alone is refused, as every pickle is."""
    if not (path / "config.json").is_file():
        raise UserInputError(f"{path}: not an HF AST directory (no config.json)")
    if not any(path.glob("*.safetensors")):
        pickled = any(path.glob("*.bin"))
        raise UserInputError(
            f"{path}: holds no model.safetensors"
            + ("; its pytorch_model.bin is a pickle, which is refused" if pickled else "")
        )
    try:
        with hf_without_bars():
            model = model_class.from_pretrained(path, local_files_only=True, use_safetensors=True)
        return model.eval()
    except Exception as error:  # transformers and safetensors raise many types for bad files.
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise UserInputError(f"{path}: not a loadable HF AST directory ({first_line})") from None


def load_ast(path):
    """An eval-mode ASTForAudioClassification from an HF directory, the original AST .pth, or
    the original full ``avclip.pth`` (its ``audio_encoder.*`` keys)."""
    import torch
    from transformers import ASTForAudioClassification

    from policy_bridge.models.torch_files import load_state_dict_file

    path = Path(path)
    if path.is_dir():
        return _load_hf_ast_dir(path, ASTForAudioClassification)
    state_dict = original_ast_state_dict(load_state_dict_file(path))
    try:
        config = original_ast_config(state_dict)
    except KeyError as error:
        raise UserInputError(f"{path}: not an original AST checkpoint (no {error})") from None
    model = ASTForAudioClassification(config)
    model.classifier.layernorm.eps = HEAD_LAYER_NORM_EPS
    converted = convert_original_ast(state_dict, set(model.state_dict()))
    try:
        model.load_state_dict(converted, strict=True)
    except RuntimeError as error:
        raise UserInputError(f"{path}: AST weights do not fit ({str(error)[:200]})") from None
    return model.eval().to(torch.float32)


def ast_logits(model, features: np.ndarray, device="cpu") -> np.ndarray:
    """(B, frames, 128) normalised features -> (B, 527) logits, no sigmoid."""
    import torch

    with torch.no_grad():
        inputs = torch.from_numpy(features).to(device)
        return model(input_values=inputs).logits.float().cpu().numpy()


def save_random_ast(path: Path) -> Path:
    """A small random-init AST in HF's directory layout, for the demo's plumbing."""
    import torch
    from transformers import ASTConfig, ASTForAudioClassification

    torch.manual_seed(0)
    config = ASTConfig(
        hidden_size=192,
        num_hidden_layers=2,
        num_attention_heads=3,
        intermediate_size=384,
        num_labels=527,
    )
    with hf_without_bars():
        ASTForAudioClassification(config).save_pretrained(path)
    return path
