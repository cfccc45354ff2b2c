"""Transformer velocity field v(z, u | history, text) and its classifier-free-guided use."""

from __future__ import annotations

import math

import torch
from torch import nn

from .data import T_HIST
from .features import FEAT_DIM


class VelocityField(nn.Module):
    """Small pre-norm transformer over latent tokens plus time, text and history tokens.

    The latent z (B, latent_dim) is cut into ``n_tokens`` tokens; text (B, 384) and the two
    history frames (B, 2, 56) are tokens too, so attention mixes condition and latent.
    ``text=None`` rows use a learned null token (classifier-free guidance).
    """

    def __init__(self, latent_dim: int = 64, n_tokens: int = 4, d_model: int = 128,
                 layers: int = 3, heads: int = 4, text_dim: int = 384):
        super().__init__()
        self.latent_dim, self.n_tokens = latent_dim, n_tokens
        self.tok = latent_dim // n_tokens
        self.z_in = nn.Linear(self.tok, d_model)
        self.text_in = nn.Linear(text_dim, d_model)
        self.hist_in = nn.Linear(FEAT_DIM, d_model)
        self.null_text = nn.Parameter(torch.zeros(d_model))
        self.time_mlp = nn.Sequential(nn.Linear(64, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        self.pos = nn.Parameter(torch.randn(n_tokens + 2 + T_HIST, d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, heads, 2 * d_model, dropout=0.0,
                                           batch_first=True, norm_first=True, activation="gelu")
        self.body = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.out = nn.Linear(d_model, self.tok)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def _time(self, u: torch.Tensor) -> torch.Tensor:
        half = 32
        freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=u.dtype) / half)
        a = 100.0 * u[:, None] * freqs[None]
        return self.time_mlp(torch.cat([a.sin(), a.cos()], -1))

    def forward(self, z, u, hist, text, text_mask=None):
        """z (B, D), u (B,), hist (B, 2, 56), text (B, 384); text_mask (B,) bool, False = null text."""
        B = z.shape[0]
        zt = self.z_in(z.view(B, self.n_tokens, self.tok))
        tt = self.text_in(text)
        if text_mask is not None:
            tt = torch.where(text_mask[:, None], tt, self.null_text.expand_as(tt))
        x = torch.cat([zt, self._time(u)[:, None], tt[:, None], self.hist_in(hist)], 1) + self.pos
        x = self.body(x)
        return self.out(self.norm(x[:, :self.n_tokens])).reshape(B, -1)


def cfg_scale(u, start: torch.Tensor, end: torch.Tensor):
    """CFG scale decaying linearly from ``start`` (u = 0) to ``end`` (u = 1)."""
    return start + (end - start) * u


def guided_cfg_velocity(model: VelocityField, z, u, hist, text, cfg_start, cfg_end):
    """v_uncond + s(u) (v_cond - v_uncond); rows with s = 1 everywhere skip the unconditional pass."""
    B = z.shape[0]
    if not isinstance(u, torch.Tensor) or u.ndim == 0:
        u = torch.full((B,), float(u), dtype=z.dtype)
    if bool(((cfg_start == 1) & (cfg_end == 1)).all()):
        return model(z, u, hist, text)
    mask = torch.cat([torch.ones(B, dtype=torch.bool), torch.zeros(B, dtype=torch.bool)])
    v = model(torch.cat([z, z]), torch.cat([u, u]), torch.cat([hist, hist]), torch.cat([text, text]), mask)
    vc, vu = v[:B], v[B:]
    s = cfg_scale(u, cfg_start, cfg_end)[:, None]
    return vu + s * (vc - vu)
