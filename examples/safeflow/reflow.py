"""Physics-aware reflow: (z0, z1_guided) pairs from the guided teacher (NFE 10), then
fine-tuning a copy of the velocity field on the straight paths for NFE = 1 deployment."""

from __future__ import annotations

import time

import numpy as np
import torch

from .generator import SafeFlowModel, integrate
from .guidance import GuidanceConfig, PhysicsCost


def teacher_pairs(model: SafeFlowModel, cost: PhysicsCost, cond: dict, guidance: GuidanceConfig,
                  nfe: int = 10, batch: int = 512, seed: int = 0, log=print) -> tuple:
    """Run the guided teacher on every row of ``cond`` (dict of (N, ...) tensors); returns (z0, z1)."""
    g = torch.Generator().manual_seed(seed)
    N = cond["hist"].shape[0]
    z0 = torch.randn(N, model.config["latent_dim"], generator=g)
    z1 = torch.empty_like(z0)
    t0 = time.time()
    for s in range(0, N, batch):
        c = {k: v[s:s + batch] for k, v in cond.items()}
        z1[s:s + batch] = integrate(model, model.flow, z0[s:s + batch], c, nfe, (cost, guidance)).detach()
        if s // batch % 10 == 0:
            log(f"  teacher {s + batch}/{N} pairs, {time.time() - t0:.0f} s")
    return z0, z1


def reflow_loss(net, z0, z1, hist, text, u0_frac: float = 0.5) -> torch.Tensor:
    """Straight-path loss; a share of the times is u = 0, the only time NFE = 1 evaluates."""
    B = z0.shape[0]
    u = torch.rand(B)
    u = torch.where(torch.rand(B) < u0_frac, torch.zeros_like(u), u)
    zu = u[:, None] * z1 + (1 - u[:, None]) * z0
    return ((net(zu, u, hist, text) - (z1 - z0)) ** 2).mean()
