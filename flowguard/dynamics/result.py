"""The result of one dynamic check on one segment."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class CheckResult:
    """Frame flags, per-frame values and a reason, like the limit checks.

    Attributes:
        name: the check (``"balance"``, ``"torque"``, ...).
        flags: ``(T,)`` bool, frame violates the check.
        values: ``(T,)`` the per-frame quantity the check reports (``value_name``, units in it).
        value_name: e.g. ``"zmp_margin_m"``, ``"torque_ratio"``, ``"penetration_m"``.
        limit: the bound the value is held to.
        reason: "" when no frame is flagged, else one line.
        excess: ``(T,)`` how far past its bound each frame is (> 0 where flagged), same unit as
            ``values`` or the ``detail`` that flagged it.
        details: further per-frame arrays (e.g. ``normal_force_ratio``), name -> ``(T,)``.
    """

    name: str
    flags: np.ndarray
    values: np.ndarray
    value_name: str
    limit: float
    reason: str
    excess: np.ndarray
    details: dict = field(default_factory=dict)

    @property
    def share(self) -> float:
        """Share of flagged frames (nan for an empty segment)."""
        return float(self.flags.mean()) if self.flags.size else float("nan")


def summarize(name: str, flags: np.ndarray, what: str) -> str:
    """``"balance: 3 of 8 frames, first at frame 2 (ZMP outside the support)"`` or ``""``."""
    if not flags.any():
        return ""
    return f"{name}: {int(flags.sum())} of {flags.size} frames, first at frame {int(np.argmax(flags))} ({what})"
