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


def vae_loss(vae: MotionVAE, window: torch.Tensor, feature_weight: torch.Tensor, beta: float,
             noise: torch.Tensor | None = None) -> tuple:
    """The training objective on normalised (B, 10, 56) windows: the feature-weighted mean squared
    error of the decoded future plus ``beta`` times the KL to N(0, I), summed over latent dimensions
    and averaged over the batch. ``noise`` (B, latent_dim) is the reparameterisation draw (fresh if None).
    Because the reconstruction term is a *mean* over 8 x 56 numbers and the KL a *sum* over the latent,
    ``beta`` = 1e-3 (the shipped VAE) weighs the KL like ~0.45 against a summed error: its latent ends
    with ~14 nats per window and its deployed round trip loses lifted feet (examples/safeflow/README.md,
    sixteenth round). Returns (loss, rec, kl, decoded future)."""
    mu, lv = vae.encode(window)
    eps = torch.randn_like(mu) if noise is None else noise
    z = mu + (0.5 * lv).exp() * eps
    dec = vae.decode(window[:, :T_HIST], z)
    rec = (((dec - window[:, T_HIST:]) ** 2) * feature_weight).mean()
    kl = (-0.5 * (1 + lv - mu ** 2 - lv.exp())).sum(1).mean()
    return rec + beta * kl, rec, kl, dec
