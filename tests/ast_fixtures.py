"""Small random-init AST models, in HF format and in the original timm/DeiT layout."""

import torch
from transformers import ASTConfig, ASTForAudioClassification

from policy_bridge.models.ast_model import HEAD_LAYER_NORM_EPS, TIMM_LAYER_NORM_EPS


def small_hf_ast(max_length=1024, seed=0) -> ASTForAudioClassification:
    torch.manual_seed(seed)
    config = ASTConfig(
        hidden_size=64,
        num_hidden_layers=2,
        num_attention_heads=1,
        intermediate_size=96,
        max_length=max_length,
        num_labels=527,
        layer_norm_eps=TIMM_LAYER_NORM_EPS,
    )
    model = ASTForAudioClassification(config).eval()
    model.classifier.layernorm.eps = HEAD_LAYER_NORM_EPS
    with torch.no_grad():  # Non-trivial norms and biases, so a mis-mapped key shows.
        for name, tensor in model.named_parameters():
            if name.endswith("bias") or "layernorm" in name:
                tensor.add_(torch.randn_like(tensor) * 0.1)
    return model


def to_original_layout(model: ASTForAudioClassification) -> dict:
    """Written independently of the converter: the AST repo's key names, by hand."""
    sd = model.state_dict()
    body = "audio_spectrogram_transformer."

    def layer(i, name):
        for candidate in (f"layers.{i}.{name[0]}", f"encoder.layer.{i}.{name[1]}"):
            if f"{body}{candidate}.weight" in sd:
                return f"{body}{candidate}"
        raise KeyError(name)

    original = {
        "module.v.cls_token": sd[body + "embeddings.cls_token"],
        "module.v.dist_token": sd[body + "embeddings.distillation_token"],
        "module.v.pos_embed": sd[body + "embeddings.position_embeddings"],
        "module.v.patch_embed.proj.weight": sd[
            body + "embeddings.patch_embeddings.projection.weight"
        ],
        "module.v.patch_embed.proj.bias": sd[body + "embeddings.patch_embeddings.projection.bias"],
        "module.v.norm.weight": sd[body + "layernorm.weight"],
        "module.v.norm.bias": sd[body + "layernorm.bias"],
        "module.mlp_head.0.weight": sd["classifier.layernorm.weight"],
        "module.mlp_head.0.bias": sd["classifier.layernorm.bias"],
        "module.mlp_head.1.weight": sd["classifier.dense.weight"],
        "module.mlp_head.1.bias": sd["classifier.dense.bias"],
        # timm's unused ImageNet heads, present in the released checkpoint.
        "module.v.head.weight": torch.randn(1000, 64),
        "module.v.head.bias": torch.randn(1000),
        "module.v.head_dist.weight": torch.randn(1000, 64),
        "module.v.head_dist.bias": torch.randn(1000),
    }
    names = {
        "norm1": ("layernorm_before", "layernorm_before"),
        "norm2": ("layernorm_after", "layernorm_after"),
        "attn.proj": ("attention.o_proj", "attention.output.dense"),
        "mlp.fc1": ("mlp.fc1", "intermediate.dense"),
        "mlp.fc2": ("mlp.fc2", "output.dense"),
    }
    for i in range(model.config.num_hidden_layers):
        for leaf in ("weight", "bias"):
            q, k, v = (
                sd[f"{layer(i, n)}.{leaf}"]
                for n in (
                    ("attention.q_proj", "attention.attention.query"),
                    ("attention.k_proj", "attention.attention.key"),
                    ("attention.v_proj", "attention.attention.value"),
                )
            )
            original[f"module.v.blocks.{i}.attn.qkv.{leaf}"] = torch.cat([q, k, v], dim=0)
            for theirs, ours in names.items():
                original[f"module.v.blocks.{i}.{theirs}.{leaf}"] = sd[f"{layer(i, ours)}.{leaf}"]
    return original
