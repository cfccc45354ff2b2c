"""Shared parts of the safeflow student and teacher tests: a small random model and one batch of pairs."""

from __future__ import annotations

import torch

from examples.safeflow.generator import SafeFlowModel


def small_model() -> SafeFlowModel:
    """A small AdaLN SafeFlowModel (seed 3) with N(0, 0.05^2) weights: non-zero gates, so its fields are
    not the zero-initialised identity and their end points depend on the noise."""
    torch.manual_seed(3)
    m = SafeFlowModel(adaln=True, d_model=32, hidden=64)
    for p in m.parameters():
        p.data.normal_(0.0, 0.05)
    return m


def student_case(n: int = 16):
    """(model, z0, z1, hist, text): :func:`small_model` and ``n`` random pairs with their conditions."""
    m = small_model()
    g = torch.Generator().manual_seed(5)
    return m, torch.randn(n, 64, generator=g), torch.randn(n, 64, generator=g), \
        torch.randn(n, 2, 56, generator=g), torch.randn(n, 384, generator=g)
