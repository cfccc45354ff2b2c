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
    if "guidance" not in kwargs and "guidance_clamp" in ck:  # the teacher the reflow net was distilled from
        from dataclasses import replace

        from .guidance import GuidanceConfig

        g = replace(GuidanceConfig(), clamp=float(ck["guidance_clamp"]))
        g = replace(g, lam_col=float(ck["lam_col"])) if "lam_col" in ck else g
        kwargs["guidance"] = replace(g, col_buffer=float(ck["col_buffer"])) if "col_buffer" in ck else g
    if "cfg" in ck and "cfg" not in kwargs:  # older checkpoints: the VARIANTS default (5 -> 3)
        kwargs["cfg"] = tuple(ck["cfg"])
    gen = SafeFlowGenerator(model, variant, num_threads=num_threads, **kwargs)
    gen.prompts = tuple(ck.get("prompts", ()))
    return gen


__all__ = ["load_pretrained", "CHECKPOINT"]
