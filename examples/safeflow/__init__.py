"""The reference SafeFlow generator: physics-guided rectified flow with reflow, for the G1.

``load_pretrained(variant)`` loads the shipped checkpoint (no training, no download).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

CHECKPOINT = Path(__file__).resolve().parent / "checkpoint" / "safeflow.pt"


def load_pretrained(variant: str = "reflow", device: str = "cpu", num_threads: Optional[int] = 1,
                    checkpoint: Optional[Path] = None, **kwargs):
    """The shipped SafeFlow generator.

    Args:
        variant: ``"flow"``, ``"guided"`` or ``"reflow"`` (the paper's three table rows).
        device: only ``"cpu"`` is supported (the model is sized for it).
        num_threads: torch intra-op threads set by the generator (None: leave as is).
        checkpoint: another ``safeflow.pt`` written by ``python -m examples.safeflow.train``
            (default: ``$SAFEFLOW_CHECKPOINT``, else the shipped one).

    Returns:
        A :class:`~examples.safeflow.generator.SafeFlowGenerator`.
    """
    import torch

    from flowguard.errors import CalibrationFileError, InputValidationError

    from .generator import SafeFlowGenerator, SafeFlowModel

    if device != "cpu":
        raise InputValidationError(f"the reference SafeFlow model runs on 'cpu' only; got {device!r}")
    path = Path(checkpoint or os.environ.get("SAFEFLOW_CHECKPOINT") or CHECKPOINT)
    if not path.exists():
        raise CalibrationFileError(f"SafeFlow checkpoint missing: {path}; run python -m examples.safeflow.train")
    ck = torch.load(path, map_location="cpu", weights_only=True)
    model = SafeFlowModel(**ck["config"])
    sd = dict(ck["state_dict"])
    sd.setdefault("stand_pose", torch.zeros(32))  # written before the data's standing pose was stored
    model.load_state_dict(sd)
    if "guidance" not in kwargs:  # the teacher the reflow net was distilled from
        kwargs["guidance"] = _guidance_of(ck)
    if "cfg" in ck and "cfg" not in kwargs:  # older checkpoints: the VARIANTS default (5 -> 3)
        kwargs["cfg"] = tuple(ck["cfg"])
    gen = SafeFlowGenerator(model, variant, num_threads=num_threads, **kwargs)
    gen.prompts = tuple(ck.get("prompts", ()))
    return gen


def _guidance_of(ck: dict, overrides: Optional[dict] = None):
    """The GuidanceConfig a checkpoint's teacher was distilled with (the paper's defaults for
    fields it does not store), with ``overrides`` (field -> value, strings converted) on top."""
    from dataclasses import fields, replace

    from .guidance import GuidanceConfig

    g = GuidanceConfig()
    stored = dict(ck.get("guidance") or {})
    for old, new in (("guidance_clamp", "clamp"), ("lam_col", "lam_col"), ("col_buffer", "col_buffer")):
        if old in ck and new not in stored:  # checkpoints written before the whole config was stored
            stored[new] = ck[old]
    types = {f.name: type(getattr(g, f.name)) for f in fields(g)}
    for k, v in {**stored, **(overrides or {})}.items():
        if k not in types:
            from flowguard.errors import InputValidationError

            raise InputValidationError(f"unknown guidance field {k!r}; known: {sorted(types)}")
        g = replace(g, **{k: types[k](v) if types[k] is not bool else str(v).lower() in ("1", "true", "yes")})
    return g


def checkpoint_guidance(checkpoint: Optional[Path] = None, overrides: Optional[dict] = None):
    """:func:`_guidance_of` for a checkpoint file (default: ``$SAFEFLOW_CHECKPOINT``, else the shipped one)."""
    import torch

    path = Path(checkpoint or os.environ.get("SAFEFLOW_CHECKPOINT") or CHECKPOINT)
    return _guidance_of(torch.load(path, map_location="cpu", weights_only=True), overrides)


__all__ = ["load_pretrained", "checkpoint_guidance", "CHECKPOINT"]
