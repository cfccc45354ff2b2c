"""Shared parts of the safeflow student and teacher tests: a small random model and one batch of pairs."""

from __future__ import annotations

from pathlib import Path

import pytest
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


class RootDecoder:
    """A stand-in decoder: decode_latent puts z[:, :3] into the yaw / pelvis-xy features (4:7) of all 8 frames at
    2 mm (2 mrad) per normalised unit, so reflow.root_motion of a latent is (2 z)^2 averaged over the three, in mm^2."""

    feat_mean = torch.zeros(56)
    feat_std = torch.full((56,), 0.002)

    def decode_latent(self, hist, z):
        f = torch.zeros(z.shape[0], 8, 56)
        f[..., 4:7] = z[:, None, :3]
        return f


def student_case(n: int = 16):
    """(model, z0, z1, hist, text): :func:`small_model` and ``n`` random pairs with their conditions."""
    m = small_model()
    g = torch.Generator().manual_seed(5)
    return m, torch.randn(n, 64, generator=g), torch.randn(n, 64, generator=g), \
        torch.randn(n, 2, 56, generator=g), torch.randn(n, 384, generator=g)


def members_command_refuses_then_writes(main, good: dict, other: dict, tmp_path: Path, capsys) -> Path:
    """Drive a ``--members ... --out`` command (``ensemble.members_main``): a missing member and a member with
    another prompt list each exit 2 with the reason on stderr and write nothing; the two good members then
    exit 0. Returns the written checkpoint's path."""
    pa, pb = tmp_path / "a.pt", tmp_path / "b.pt"
    torch.save(good, pa)
    torch.save({**other, "prompts": ["crawl"]}, pb)
    out = tmp_path / "out" / "safeflow.pt"
    for members, message in (([pa, tmp_path / "missing.pt"], "no checkpoint"), ([pa, pb], "other prompts")):
        with pytest.raises(SystemExit) as exc:
            main(["--members", *map(str, members), "--out", str(out)])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()
    torch.save(other, pb)
    assert main(["--members", str(pa), str(pb), "--out", str(out)]) == 0
    return out
