"""A full original AV-CLIP checkpoint (steve_multimodal's ``ClipModel.state_dict()``), small.

Written from the original's documented layout (REFERENCE §3 and steve_multimodal's
``model/clip.py``), not from our export's key tables, so a key or shape the export gets wrong
shows up as a mismatch here:

* ``vision_encoder.*``: the MineCLIP ViT (``conv1``, ``cls_token``, ``pos_embed``, ``ln_pre``,
  ``blocks.{i}.attn.in_proj_*``/``out_proj``, ``ln_1``, ``mlp.c_fc``/``c_proj``, ``ln_2``,
  ``ln_post``, ``projection``);
* ``temporal_encoder.*``: the pooling transformer (carried opaque by the export);
* ``audio_encoder.*``: the AST with its own ``v.*`` and ``mlp_head.*`` keys (no ``module.``);
* ``{audio,video}_projection.*`` and a 0-dim ``logit_scale``.
"""

import math

import torch

from tests.ast_fixtures import small_hf_ast, to_original_layout


def original_projection(in_dim: int, hidden: int, num_layers: int, out_dim: int = 512) -> dict:
    """One ``MappingNetwork``'s keys and shapes, as the original registers them."""
    widths = [in_dim] + [hidden] * (num_layers - 1) + [out_dim]
    sd = {
        "bn.weight": torch.rand(in_dim) + 0.5,
        "bn.bias": torch.randn(in_dim),
        "bn.running_mean": torch.randn(in_dim),
        "bn.running_var": torch.rand(in_dim) + 0.5,
        "bn.num_batches_tracked": torch.tensor(7, dtype=torch.int64),  # 0-dim, as torch's.
        "w_avg": torch.zeros(out_dim),
    }
    for i in range(num_layers):
        sd[f"linear_{i}.weights"] = torch.randn(widths[i + 1], widths[i]) * 100
        sd[f"linear_{i}.bias"] = torch.randn(widths[i + 1])
    return sd


def original_vision_encoder(width: int = 16, layers: int = 1, output_dim: int = 512) -> dict:
    grid_rows = (160 // 16) * (256 // 16) + 1  # Already resized to 160x256, as load.py does.
    sd = {
        "conv1.weight": torch.randn(width, 3, 16, 16),
        "cls_token": torch.randn(width),
        "pos_embed": torch.randn(grid_rows, width),
        "ln_pre.weight": torch.ones(width),
        "ln_pre.bias": torch.zeros(width),
        "ln_post.weight": torch.ones(width),
        "ln_post.bias": torch.zeros(width),
        "projection": torch.randn(width, output_dim),
    }
    for i in range(layers):
        block = f"blocks.{i}."
        sd[block + "attn.in_proj_weight"] = torch.randn(3 * width, width)
        sd[block + "attn.in_proj_bias"] = torch.randn(3 * width)
        sd[block + "attn.out_proj.weight"] = torch.randn(width, width)
        sd[block + "attn.out_proj.bias"] = torch.randn(width)
        for norm in ("ln_1", "ln_2"):
            sd[block + f"{norm}.weight"] = torch.ones(width)
            sd[block + f"{norm}.bias"] = torch.zeros(width)
        sd[block + "mlp.c_fc.weight"] = torch.randn(4 * width, width)
        sd[block + "mlp.c_fc.bias"] = torch.randn(4 * width)
        sd[block + "mlp.c_proj.weight"] = torch.randn(width, 4 * width)
        sd[block + "mlp.c_proj.bias"] = torch.randn(width)
    return sd


def original_full_avclip(hidden: int, num_layers: int, ast=None, seed: int = 0) -> dict:
    """A full original ``ClipModel`` state_dict; ``ast`` defaults to a small random HF AST."""
    torch.manual_seed(seed)
    ast = ast if ast is not None else small_hf_ast(max_length=128, seed=seed)
    sd = {"logit_scale": torch.tensor(math.log(1 / 0.07))}
    for prefix, part in (
        ("vision_encoder.", original_vision_encoder()),
        ("temporal_encoder.", {"attn.model.norm.weight": torch.ones(512)}),
        (
            "audio_encoder.",
            {k.removeprefix("module."): v for k, v in to_original_layout(ast).items()},
        ),
        ("audio_projection.", original_projection(527, hidden, num_layers)),
        ("video_projection.", original_projection(512, hidden, num_layers)),
    ):
        sd.update({prefix + key: value for key, value in part.items()})
    return sd
