"""Result types of Stage 2's estimator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class SensitivityResult:
    """Directional sensitivities of one call.

    Attributes:
        R: (B,) float64 instability score per batch row; ``inf`` where ``nonfinite``.
        g: (B, M) float64 directional sensitivities ``eps_m^T J eps_m``.
        g_mean: (B,) float64 mean of ``g`` over the probes.
        method: the method that produced ``g`` (never ``"auto"``).
        num_evals: velocity evaluations per batch row (a jvp or a vjp counts as one).
        nonfinite: (B,) bool, True where z, the given v or any evaluation held NaN/inf.
        delta: (B,) float64 step of a difference method, None for jvp/vjp.
    """

    R: np.ndarray
    g: np.ndarray
    g_mean: np.ndarray
    method: str
    num_evals: int
    nonfinite: np.ndarray
    delta: Optional[np.ndarray] = None


@dataclass(frozen=True)
class AutoCalibration:
    """What ``method="auto"`` measured on its first call for one field signature.

    Attributes:
        method: the chosen method, the first of :data:`COST_ORDER` with
            ``errors[m] <= tolerance``.
        errors: :func:`relative_error` of each method tried, against the jvp reference
            (vjp where forward mode failed; central-diff for numpy fields).
        times_ms: wall time of each calibration run, ms; informative only (first runs include
            warm-up, and the choice does not depend on timing).
        tolerance: the accepted error.
    """

    method: str
    errors: dict
    times_ms: dict
    tolerance: float

