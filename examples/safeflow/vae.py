"""The motion VAE: Enc(f_{t-2:t+7}) -> z, Dec(f_{t-2:t-1}, z) -> f_{t:t+7} (normalised features)."""

from __future__ import annotations

import torch
from torch import nn

from .data import T_FUT, T_HIST
from .features import FEAT_DIM


def _mlp(i, h, o, n=3):
    layers, d = [], i
    for _ in range(n - 1):
        layers += [nn.Linear(d, h), nn.SiLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, o))


class MotionVAE(nn.Module):
    """MLP VAE over a (2 + 8)-frame window; the decoder predicts the future as a residual on
    the last history frame so that a zero latent already continues the motion smoothly."""

    def __init__(self, latent_dim: int = 64, hidden: int = 512):
        super().__init__()
        self.latent_dim = latent_dim
        self.enc = _mlp((T_HIST + T_FUT) * FEAT_DIM, hidden, 2 * latent_dim)
        self.dec = _mlp(T_HIST * FEAT_DIM + latent_dim, hidden, T_FUT * FEAT_DIM)

    def encode(self, window: torch.Tensor):
        """(B, 10, 56) -> (mu, logvar), each (B, latent_dim)."""
        mu, logvar = self.enc(window.flatten(1)).chunk(2, -1)
        return mu, logvar.clamp(-10, 5)

    def decode(self, hist: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """hist (B, 2, 56), z (B, latent_dim) -> (B, 8, 56) normalised future features."""
        out = self.dec(torch.cat([hist.flatten(1), z], -1)).view(-1, T_FUT, FEAT_DIM)
        return out + hist[:, -1:]
