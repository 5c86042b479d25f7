"""The CVAE prior in torch with the original key layout (REFERENCE §3).

``encoder`` / ``decoder`` are ``nn.Sequential(Linear, LayerNorm, ReLU, Linear, LayerNorm, ReLU,
Linear)``, so the keys are ``{encoder,decoder}.{0,1,3,4,6}.{weight,bias}``: the layout of
steve_multimodal's CVAE and of STEVE-1's TranslatorVAE, loadable with ``strict=True``.
"""

import torch
from torch import nn


def _mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden_dim),
        nn.LayerNorm(hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.LayerNorm(hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, out_dim),
    )


class CVAE(nn.Module):
    def __init__(self, input_dim=512, condition_dim=512, hidden_dim=256, latent_dim=256):
        super().__init__()
        self.latent_dim = latent_dim
        self.encoder = _mlp(input_dim + condition_dim, hidden_dim, 2 * latent_dim)
        self.decoder = _mlp(latent_dim + condition_dim, hidden_dim, input_dim)

    def encode(self, visual: torch.Tensor, condition: torch.Tensor):
        stats = self.encoder(torch.cat([visual, condition], dim=-1))
        return stats.chunk(2, dim=-1)

    def decode(self, z: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([z, condition], dim=-1))

    def forward(self, visual, condition):
        mu, logvar = self.encode(visual, condition)
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        return self.decode(z, condition), mu, logvar

    @torch.no_grad()
    def sample(self, condition: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """z = 0 (STEVE-1's deterministic mode) or z ~ N(0, I), then decode."""
        shape = (condition.shape[0], self.latent_dim)
        z = torch.zeros(shape) if deterministic else torch.randn(shape)
        return self.decode(z.to(condition), condition)
