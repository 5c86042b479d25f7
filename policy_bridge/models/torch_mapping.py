"""The original AV-CLIP mapping network in torch, with the original's key names.

``state_dict`` keys: ``bn.*``, ``linear_{i}.weights`` / ``linear_{i}.bias`` and ``w_avg``,
so exported checkpoints load with ``strict=True``. Also the faithful baseline of the CLIP
benchmark: eager fp32, the weight gain applied to the weight on every forward, as StyleGAN.
"""

import math

import torch
import torch.nn.functional as F
from torch import nn


class EqualizedLinear(nn.Module):
    """StyleGAN's FullyConnectedLayer: stored ``weights`` [out, in] ~ N(0,1)/lr_multiplier."""

    def __init__(self, in_features: int, out_features: int, lr_multiplier: float):
        super().__init__()
        self.weights = nn.Parameter(torch.randn(out_features, in_features) / lr_multiplier)
        self.bias = nn.Parameter(torch.zeros(out_features))
        self.weight_gain = lr_multiplier / math.sqrt(in_features)
        self.bias_gain = lr_multiplier

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.weights * self.weight_gain
        bias = self.bias * self.bias_gain
        return torch.addmm(bias.unsqueeze(0), x, weight.t())


class MappingNetwork(nn.Module):
    """BatchNorm1d, then ``num_layers`` equalized layers, each followed by LeakyReLU(0.2)."""

    def __init__(
        self,
        in_features: int,
        out_features: int = 512,
        hidden_features: int = 1024,
        num_layers: int = 10,
        lr_multiplier: float = 0.01,
        leaky_slope: float = 0.2,
    ):
        super().__init__()
        self.num_layers = num_layers
        self.leaky_slope = leaky_slope
        self.bn = nn.BatchNorm1d(in_features)
        widths = [in_features] + [hidden_features] * (num_layers - 1) + [out_features]
        for i in range(num_layers):
            setattr(self, f"linear_{i}", EqualizedLinear(widths[i], widths[i + 1], lr_multiplier))
        # Unused by the forward pass; present in the original checkpoints.
        self.register_buffer("w_avg", torch.zeros(out_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.bn(x)
        for i in range(self.num_layers):
            x = F.leaky_relu(getattr(self, f"linear_{i}")(x), self.leaky_slope)
        return x


class AudioVideoProjections(nn.Module):
    """The trainable part of the original AV-CLIP: two projections and ``logit_scale``."""

    def __init__(self, audio_dim=527, video_dim=512, embed_dim=512, hidden=1024, num_layers=10):
        super().__init__()
        self.audio_projection = MappingNetwork(audio_dim, embed_dim, hidden, num_layers)
        self.video_projection = MappingNetwork(video_dim, embed_dim, hidden, num_layers)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))

    def forward(self, audio: torch.Tensor, video: torch.Tensor) -> torch.Tensor:
        """The original's symmetric InfoNCE loss on a batch of pairs."""
        audio_features = F.normalize(self.audio_projection(audio), dim=-1)
        video_features = F.normalize(self.video_projection(video), dim=-1)
        logits_per_video = self.logit_scale.exp() * video_features @ audio_features.t()
        labels = torch.arange(audio.shape[0])
        return (
            F.cross_entropy(logits_per_video, labels)
            + F.cross_entropy(logits_per_video.t(), labels)
        ) / 2
