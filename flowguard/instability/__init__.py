"""Stage 2: the directional sensitivity discrepancy R of a velocity field (SafeFlow III-D).

For a velocity field ``v(z, u, cond)`` and M random unit probes ``eps_m``,
``g_m = eps_m^T J eps_m`` with ``J = dv/dz`` at ``(z, u)``, and
``R = sqrt(mean_m (g_m - mean(g))^2)`` (the population standard deviation).
A high R means the field is strongly anisotropic at ``z``: the paper rejects the
generation when ``R > tau_stab`` (5.0).

:class:`DirectionalSensitivity` computes R for any torch or numpy velocity field;
:class:`InstabilityMonitor` is the streaming :class:`~flowguard.protocols.ProbeHook`
the Gate hands to a generator.

The velocity field must treat batch rows independently (no train-mode BatchNorm):
all M probes of all B rows run as one stacked batch of ``K * B`` rows.

Layout: :mod:`.pytree` (condition pytrees), :mod:`.backends` (torch/numpy, dtypes),
:mod:`.methods` (the arithmetic of each method), :mod:`.estimator` (R and ``"auto"``),
:mod:`.monitor` (the streaming hook).
"""

from __future__ import annotations

from .estimator import AUTO_TOLERANCE, COST_ORDER, METHODS, PAPER_DELTA, DirectionalSensitivity
from .methods import ForwardADFallbackWarning, UnsafeStepWarning, relative_error
from .monitor import InstabilityMonitor, InstabilityReading, StepProbe
from .results import AutoCalibration, SensitivityResult

__all__ = [
    "AUTO_TOLERANCE", "COST_ORDER", "METHODS", "PAPER_DELTA", "AutoCalibration", "DirectionalSensitivity",
    "ForwardADFallbackWarning", "InstabilityMonitor", "InstabilityReading", "SensitivityResult", "StepProbe",
    "UnsafeStepWarning", "relative_error",
]
