"""Physical-plausibility metrics of a whole motion, for generator benchmarks and evaluation tables.

Definitions follow the field (PhysDiff, Yuan et al. 2023; guided motion diffusion,
Karunratanakul et al. 2023) on the robot's sole points, floor at ``floor_height``:

* ``penetration_mm``: mean over frames of how far the lowest sole point is below the floor
  (0 above it);
* ``float_mm``: mean over frames of how far the lowest sole point is above
  ``float_height``, counted only where the CoM is not ballistic (a jump is not floating);
* ``skate_ratio``: share of frames in which a foot near the floor slides (the ``skate``
  check); ``skate_mm``: mean horizontal slide per frame of feet near the floor, mm;
* ``jerk_joint``: mean ``|d^3 q / dt^3|`` over frames and joints, rad/s^3; ``jerk_root``:
  mean norm of the pelvis position's third derivative, m/s^3.

Call :func:`plausibility_metrics` with arrays (``(T, n)`` rad, ``(T, 3)`` m, ``(T, 4)``) and fps.
"""

from __future__ import annotations

import numpy as np

from flowguard.errors import InputValidationError
from flowguard.robot import RobotSpec

from .thresholds import DynamicsThresholds


def jerk(x: np.ndarray, dt: float) -> np.ndarray:
    """Third finite difference ``(x[t+3] - 3 x[t+2] + 3 x[t+1] - x[t]) / dt^3``, ``(T - 3, ...)``."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 4:
        return np.zeros((0,) + x.shape[1:])
    return np.diff(x, n=3, axis=0) / dt**3


def plausibility_metrics(joint_pos, root_pos, root_quat_wxyz, fps: float, spec: RobotSpec | None = None,
                         thresholds: DynamicsThresholds | None = None) -> dict:
    """Penetration, float, skate and jerk of one motion (see the module docstring for units).

    Raises:
        InputValidationError: shapes, NaN/inf, non-unit quaternions or fps <= 0.
    """
    from .screen import DynamicScreen

    screen = DynamicScreen(spec or RobotSpec.g1(), ("penetration", "float", "skate"), thresholds)
    valid = screen.validate(joint_pos, root_pos, root_quat_wxyz, 1.0 / fps if fps and fps > 0 else float("nan"))
    if isinstance(valid, str):
        raise InputValidationError(f"plausibility_metrics: {valid}")
    q, rp, rq, dt = valid
    rep = screen.check(q, rp, rq, dt)
    r = rep.results
    th = screen.thresholds
    flt = r["float"]
    above = np.where(flt.details["ballistic_residual"] > th.ballistic_tolerance,
                     np.maximum(flt.values - th.float_height, 0.0), 0.0)
    skate = r["skate"]
    jq, jr = jerk(q, dt), jerk(rp, dt)
    return {
        "frames": int(q.shape[0]),
        "penetration_mm": 1e3 * float(r["penetration"].values.mean()),
        "float_mm": 1e3 * float(above.mean()),
        "skate_ratio": float(skate.flags.mean()),
        "skate_mm": 1e3 * float(skate.values.mean() * dt),
        "jerk_joint": float(np.abs(jq).mean()) if len(jq) else 0.0,
        "jerk_root": float(np.linalg.norm(jr, axis=1).mean()) if len(jr) else 0.0,
    }
