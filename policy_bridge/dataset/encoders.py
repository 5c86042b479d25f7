"""The frozen torch encoders, in one place for ``goal`` and ``build-dataset``: which files give
them, the device they run on, and random-init stand-ins in the official layouts."""

from pathlib import Path

from jaxclip.errors import UserInputError, option
from jaxclip.fileio import check_out_dir, file_digest, write_text_atomic
from policy_bridge.models.ast_model import hf_without_bars, load_ast
from policy_bridge.models.mineclip_checkpoint import load_mineclip, official_attn_state_dict
from policy_bridge.models.torch_files import save_torch_atomic

RANDOM_NOTICE = (
    "These encoders have RANDOM weights, in the official file layouts: for demos and tests of "
    "the plumbing only. Real embeddings need the released MineCLIP attn.pth and AST weights.\n"
)
# Sizes of the random stand-ins: ``full`` is the real architecture.
RANDOM_SIZES = {
    "small": {
        "vision_width": 64,
        "vision_layers": 2,
        "pooling_depth": 1,
        "ast_hidden": 64,
        "ast_layers": 2,
        "ast_heads": 1,
        "ast_intermediate": 96,
    },
    "full": {
        "vision_width": 768,
        "vision_layers": 12,
        "pooling_depth": 2,
        "ast_hidden": 768,
        "ast_layers": 12,
        "ast_heads": 12,
        "ast_intermediate": 3072,
    },
}


def pick_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise UserInputError(f"{option('device')} cuda: torch sees no CUDA device")
    return name


def load_dataset_encoders(encoders=None, mineclip=None, ast=None):
    """(MineCLIP video encoder, AST, the files' identity) from an original full avclip.pth
    (both in one file) or from MineCLIP's attn.pth plus an AST (HF directory or .pth)."""
    if encoders:
        if mineclip or ast:
            raise UserInputError(
                f"give {option('encoders')}, or {option('mineclip')} with {option('ast')}, not both"
            )
        files = {"avclip": Path(encoders)}
    elif mineclip and ast:
        files = {"mineclip": Path(mineclip), "ast": Path(ast)}
    else:
        raise UserInputError(
            f"the encoders: give {option('encoders')} avclip.pth, or {option('mineclip')} and "
            f"{option('ast')}"
        )
    for path in files.values():
        if not path.exists():
            raise UserInputError(f"{path}: file not found")
    video_encoder = load_mineclip(files.get("avclip", files.get("mineclip")))
    ast_model = load_ast(files.get("avclip", files.get("ast")))
    identity = {
        name: {"path": str(path.resolve()), "hash": _path_digest(path, file_digest)}
        for name, path in files.items()
    }
    return video_encoder, ast_model, identity


def _path_digest(path: Path, digest) -> str:
    """A file's hash, or for an HF directory the hashes of its files, combined."""
    if path.is_file():
        return digest(path)
    return "+".join(f"{p.name}:{digest(p)}" for p in sorted(path.iterdir()) if p.is_file())


def write_random_encoders(out, size: str = "small", seed: int = 0) -> dict[str, Path]:
    """DIR/mineclip_attn.pth (official attn.pth layout) and DIR/ast/ (an HF AST directory),
    random weights, with a README saying so."""
    import torch
    from transformers import ASTConfig, ASTForAudioClassification

    from policy_bridge.models.ast_model import HEAD_LAYER_NORM_EPS, TIMM_LAYER_NORM_EPS
    from policy_bridge.models.mineclip_model import (
        MineClipVideoEncoder,
        TemporalTransformer,
        VisionTransformer,
    )

    sizes = RANDOM_SIZES[size]
    out = check_out_dir(out)
    for taken in (out / "mineclip_attn.pth", out / "ast"):
        if taken.exists():
            raise UserInputError(f"{taken}: already exists; choose a new {option('out')}")
    torch.manual_seed(seed)
    video = MineClipVideoEncoder(
        VisionTransformer(width=sizes["vision_width"], layers=sizes["vision_layers"]),
        TemporalTransformer(depth=sizes["pooling_depth"]),
    )
    ast = ASTForAudioClassification(
        ASTConfig(
            hidden_size=sizes["ast_hidden"],
            num_hidden_layers=sizes["ast_layers"],
            num_attention_heads=sizes["ast_heads"],
            intermediate_size=sizes["ast_intermediate"],
            num_labels=527,
            layer_norm_eps=TIMM_LAYER_NORM_EPS,
        )
    )
    ast.classifier.layernorm.eps = HEAD_LAYER_NORM_EPS
    paths = {"mineclip": out / "mineclip_attn.pth", "ast": out / "ast"}
    save_torch_atomic(paths["mineclip"], {"state_dict": official_attn_state_dict(video)})
    with hf_without_bars():
        ast.save_pretrained(paths["ast"])
    write_text_atomic(out / "README.txt", RANDOM_NOTICE)
    return paths
