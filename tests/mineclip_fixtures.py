"""MineCLIP checkpoints in the official layouts, built from independent implementations.

The image encoder comes from HF transformers' ``CLIPVisionModelWithProjection`` (QuickGELU,
pre-LN), renamed by hand to OpenAI-CLIP's keys; the pooling transformer is x-transformers
0.27.1's own ``ContinuousTransformerWrapper``, the library MineCLIP used. Neither shares code
with ``policy_bridge.models.mineclip_model``.
"""

import torch
from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection
from x_transformers.x_transformers import ContinuousTransformerWrapper, Encoder

GRID = (10, 16)  # 160x256 frames in 16x16 patches.


def hf_vision(width=64, layers=2, output_dim=512, image_size=160, seed=0):
    torch.manual_seed(seed)
    config = CLIPVisionConfig(
        hidden_size=width,
        intermediate_size=4 * width,
        num_hidden_layers=layers,
        num_attention_heads=width // 64,
        image_size=image_size,
        patch_size=16,
        projection_dim=output_dim,
        hidden_act="quick_gelu",
        layer_norm_eps=1e-5,
    )
    model = CLIPVisionModelWithProjection(config).eval()
    with torch.no_grad():  # Non-trivial norms and biases, so a mis-mapped key shows.
        for name, tensor in model.named_parameters():
            if "norm" in name or name.endswith("bias"):
                tensor.add_(torch.randn_like(tensor) * 0.1)
    return model


def openai_layout(model: CLIPVisionModelWithProjection, positions=None) -> dict:
    """HF CLIP vision weights under MineCLIP's (OpenAI CLIP's) names, written by hand.

    ``positions`` replaces the position table (MineCLIP stores its resized 161-row one).
    """
    sd = model.state_dict()
    body = "vision_model."
    out = {
        "conv1.weight": sd[body + "embeddings.patch_embedding.weight"],
        "cls_token": sd[body + "embeddings.class_embedding"],
        "pos_embed": positions
        if positions is not None
        else sd[body + "embeddings.position_embedding.weight"],
        "ln_pre.weight": sd[body + "pre_layrnorm.weight"],
        "ln_pre.bias": sd[body + "pre_layrnorm.bias"],
        "ln_post.weight": sd[body + "post_layernorm.weight"],
        "ln_post.bias": sd[body + "post_layernorm.bias"],
        "projection": sd["visual_projection.weight"].t().contiguous(),
    }
    for i in range(model.config.num_hidden_layers):
        hf = f"{body}encoder.layers.{i}."
        ours = f"blocks.{i}."
        for leaf in ("weight", "bias"):
            out[ours + f"attn.in_proj_{leaf}"] = torch.cat(
                [sd[hf + f"self_attn.{p}_proj.{leaf}"] for p in ("q", "k", "v")]
            )
            out[ours + f"attn.out_proj.{leaf}"] = sd[hf + f"self_attn.out_proj.{leaf}"]
            out[ours + f"ln_1.{leaf}"] = sd[hf + f"layer_norm1.{leaf}"]
            out[ours + f"ln_2.{leaf}"] = sd[hf + f"layer_norm2.{leaf}"]
            out[ours + f"mlp.c_fc.{leaf}"] = sd[hf + f"mlp.fc1.{leaf}"]
            out[ours + f"mlp.c_proj.{leaf}"] = sd[hf + f"mlp.fc2.{leaf}"]
    return out


def xtransformers_pooling(dim=512, depth=2, heads=8, seed=0) -> ContinuousTransformerWrapper:
    torch.manual_seed(seed)
    model = ContinuousTransformerWrapper(
        max_seq_len=32,
        attn_layers=Encoder(dim=dim, depth=depth, heads=heads, ff_glu=True, ff_swish=True),
        dim_in=None,
        dim_out=None,
    ).eval()
    with torch.no_grad():
        for name, tensor in model.named_parameters():
            if "norm" in name or name.endswith(".0.0.weight") or name.endswith("bias"):
                tensor.add_(torch.randn_like(tensor) * 0.1)
    return model


def official_attn_checkpoint(vision_width=64, vision_layers=1, pooling_depth=1, seed=0) -> dict:
    """``{"state_dict": ...}`` as MineCLIP's attn.pth holds it, with a stand-in text tower."""
    vision = openai_layout(
        hf_vision(vision_width, vision_layers, seed=seed),
        positions=torch.randn(GRID[0] * GRID[1] + 1, vision_width) * 0.1,
    )
    pooling = xtransformers_pooling(depth=pooling_depth, seed=seed).state_dict()
    state = {}
    for prefix in (
        "model.clip_model.vision_model.",
        "model.image_encoder.",
        "model.reward_head.clip_model.vision_model.",
    ):
        state.update({prefix + k: v.clone() for k, v in vision.items()})
    state.update({"model.temporal_encoder.attn.model." + k: v for k, v in pooling.items()})
    state["model.clip_model.text_model.token_embedding.weight"] = torch.randn(10, 8)
    state["model.clip_model.logit_scale"] = torch.tensor(2.0)
    return {"state_dict": state}
