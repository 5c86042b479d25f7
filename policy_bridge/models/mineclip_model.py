"""MineCLIP's video encoder (the ``attn`` variant) in torch, with the official key names.

``encode_video`` = mean over time of a temporal transformer over per-frame CLIP ViT-B/16
embeddings (REFERENCE §5):

* image encoder: OpenAI-CLIP ViT (``conv1`` without bias, ``cls_token``, ``pos_embed`` already
  resized to the 10x16 grid of 160x256 frames plus the class row, pre-LN ``ln_pre``, residual
  blocks of ``nn.MultiheadAttention`` and a QuickGELU MLP, ``ln_post`` on the class token, then
  ``@ projection``);
* temporal encoder: x-transformers 0.27.1's ``ContinuousTransformerWrapper(max_seq_len=32)``
  around ``Encoder(dim=512, depth=2, heads=8, ff_glu=True, ff_swish=True)``: a learned absolute
  position embedding scaled by dim^-0.5, pre-norm attention (bias-free q/k/v/out, 64-wide
  heads) and SwiGLU feed-forward blocks, a final LayerNorm. Its state_dict keys are the
  library's (``pos_emb.emb``, ``attn_layers.layers.{i}.0.0`` for the pre-norm, ``.1.to_q`` ...,
  ``.1.net.0.proj`` / ``.1.net.3``, ``norm``), so the official weights load with strict=True.
"""

import torch
import torch.nn.functional as F
from torch import nn

MINECLIP_MEAN = (0.3331, 0.3245, 0.3051)  # MineCLIP's frame statistics (mineclip/base.py).
MINECLIP_STD = (0.2439, 0.2493, 0.2873)
HEAD_WIDTH = 64  # Both towers use 64-wide attention heads (CLIP, and x-transformers' default).


class QuickGELU(nn.Module):
    """OpenAI CLIP's GELU approximation, x * sigmoid(1.702 x)."""

    def forward(self, x):
        return x * torch.sigmoid(1.702 * x)


class ResidualAttentionBlock(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(width, heads)
        self.ln_1 = nn.LayerNorm(width)
        self.mlp = nn.Sequential()
        self.mlp.add_module("c_fc", nn.Linear(width, 4 * width))
        self.mlp.add_module("gelu", QuickGELU())
        self.mlp.add_module("c_proj", nn.Linear(4 * width, width))
        self.ln_2 = nn.LayerNorm(width)

    def forward(self, x):  # (L, N, D), as nn.MultiheadAttention wants without batch_first.
        h = self.ln_1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.ln_2(x))


class VisionTransformer(nn.Module):
    """(N, 3, 160, 256) normalised frames -> (N, output_dim) image embeddings."""

    def __init__(self, width=768, layers=12, output_dim=512, patch=16, grid=(10, 16)):
        super().__init__()
        scale = width**-0.5  # CLIP's init; a checkpoint's weights replace it.
        self.conv1 = nn.Conv2d(3, width, kernel_size=patch, stride=patch, bias=False)
        self.cls_token = nn.Parameter(scale * torch.randn(width))
        self.pos_embed = nn.Parameter(scale * torch.randn(grid[0] * grid[1] + 1, width))
        self.ln_pre = nn.LayerNorm(width)
        self.blocks = nn.Sequential(
            *[ResidualAttentionBlock(width, width // HEAD_WIDTH) for _ in range(layers)]
        )
        self.ln_post = nn.LayerNorm(width)
        self.projection = nn.Parameter(scale * torch.randn(width, output_dim))

    def forward(self, x):
        x = self.conv1(x).flatten(2).transpose(1, 2)  # (N, patches, width)
        cls = self.cls_token.expand(x.shape[0], 1, -1)
        x = self.ln_pre(torch.cat([cls, x], dim=1) + self.pos_embed)
        x = self.blocks(x.transpose(0, 1)).transpose(0, 1)
        return self.ln_post(x[:, 0]) @ self.projection


class PositionEmbedding(nn.Module):
    def __init__(self, dim: int, max_seq_len: int):
        super().__init__()
        self.emb = nn.Embedding(max_seq_len, dim)
        self.scale = dim**-0.5

    def forward(self, length: int):
        return self.emb.weight[:length] * self.scale


class TemporalAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        inner = heads * HEAD_WIDTH
        self.heads = heads
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v = nn.Linear(dim, inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def forward(self, x):  # (B, T, D)
        def heads(t):
            return t.unflatten(-1, (self.heads, HEAD_WIDTH)).transpose(1, 2)

        q, k, v = heads(self.to_q(x)), heads(self.to_k(x)), heads(self.to_v(x))
        attention = torch.softmax(q @ k.transpose(-1, -2) * HEAD_WIDTH**-0.5, dim=-1)
        return self.to_out((attention @ v).transpose(1, 2).flatten(2))


class SwiGLU(nn.Module):
    """``net.0.proj`` (dim -> 2*inner, split into value and gate), SiLU gate, ``net.3``."""

    def __init__(self, dim: int, mult: int = 4):
        super().__init__()
        inner = dim * mult
        self.net = nn.Sequential()
        self.net.add_module("0", nn.Module())
        self.net[0].proj = nn.Linear(dim, 2 * inner)
        self.net.add_module("1", nn.Identity())
        self.net.add_module("2", nn.Identity())
        self.net.add_module("3", nn.Linear(inner, dim))

    def forward(self, x):
        value, gate = self.net[0].proj(x).chunk(2, dim=-1)
        return self.net[3](value * F.silu(gate))


def _pre_norm_layer(dim: int, block: nn.Module) -> nn.ModuleList:
    # x-transformers keeps [pre-branch norm, post-branch norm, post-main norm] per layer; only
    # the first exists in the pre-norm Encoder, hence the ``.0.0`` in its keys.
    return nn.ModuleList([nn.ModuleList([nn.LayerNorm(dim), None, None]), block])


class TemporalTransformer(nn.Module):
    """(B, T, dim) frame embeddings -> (B, dim): transformer, final LayerNorm, mean over T."""

    def __init__(self, dim=512, depth=2, heads=8, max_seq_len=32):
        super().__init__()
        self.pos_emb = PositionEmbedding(dim, max_seq_len)
        self.attn_layers = nn.Module()
        layers = []
        for _ in range(depth):
            layers.append(_pre_norm_layer(dim, TemporalAttention(dim, heads)))
            layers.append(_pre_norm_layer(dim, SwiGLU(dim)))
        self.attn_layers.layers = nn.ModuleList(layers)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x):
        x = x + self.pos_emb(x.shape[1])
        for norms, block in self.attn_layers.layers:
            x = x + block(norms[0](x))
        return self.norm(x).mean(dim=1)


class MineClipVideoEncoder(nn.Module):
    """``encode_frames``: uint8 RGB (N, 160, 256, 3) -> (N, 512); ``pool``: (B, T, 512) ->
    (B, 512); ``encode_video`` = pool of encode_frames, as MineCLIP's, unnormalised."""

    def __init__(self, image: VisionTransformer, temporal: TemporalTransformer):
        super().__init__()
        self.image_encoder = image
        self.temporal_encoder = temporal
        # Not in the state_dict: the constants come with the code, as in MineCLIP.
        self.register_buffer("mean", torch.tensor(MINECLIP_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(MINECLIP_STD).view(1, 3, 1, 1), False)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.permute(0, 3, 1, 2).to(self.mean.dtype) / 255.0
        return self.image_encoder((x - self.mean) / self.std)

    def pool(self, frame_embeddings: torch.Tensor) -> torch.Tensor:
        return self.temporal_encoder(frame_embeddings)

    def encode_video(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, 160, 256, 3) uint8 -> (B, 512)."""
        batch, steps = frames.shape[:2]
        embeddings = self.encode_frames(frames.flatten(0, 1))
        return self.pool(embeddings.unflatten(0, (batch, steps)))
