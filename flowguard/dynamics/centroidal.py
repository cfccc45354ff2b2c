"""Balance: can the inferred contacts supply the centroidal wrench the reference needs?

With the CoM ``c``, its acceleration ``c_ddot`` and the rate ``L_dot`` of the centroidal
angular momentum, the contacts must supply the force ``F = m (c_ddot - g)`` and the moment
about the CoM ``N = L_dot`` (Newton-Euler for the whole robot). On a flat floor this is possible
exactly when

* ``F_z > 0`` (unilateral contact: the floor can only push),
* ``|F_x|, |F_y| <= mu / sqrt(2) F_z`` (linearised friction: a sum of forces in the pyramid is
  in the pyramid, and any total in it can be split among the contacts),
* the ZMP (the floor point about which the contact moment has no horizontal part) lies in the
  convex hull of the contact points, here by at least ``zmp_margin``.

Without contact the robot is in flight: then ``c_ddot`` must be ``g`` within
``ballistic_tolerance`` (and nothing can change ``L_G``; that is not tested, its finite
difference is too noisy on retargeted clips to hold to zero).
"""

from __future__ import annotations

import numpy as np

from .contacts import ContactState
from .result import CheckResult, summarize
from .support import support_margins
from .thresholds import GRAVITY, DynamicsThresholds
from .trajectory import Trajectory

G_VEC = np.array([0.0, 0.0, -GRAVITY])


def required_wrench(mass: float, com_acc: np.ndarray, ang_momentum_rate: np.ndarray):
    """Contact force ``(T, 3)`` N and moment about the CoM ``(T, 3)`` N m the motion needs."""
    return mass * (com_acc - G_VEC), np.asarray(ang_momentum_rate, dtype=np.float64)


def zero_moment_point(com: np.ndarray, force: np.ndarray, moment: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """ZMP on the floor ``z = floor`` of a wrench applied at the CoM, ``(T, 2)`` m.

    From ``N + (c - p) x F`` having no x, y component at ``p = (p_x, p_y, floor)``:
    ``p_x = c_x - (N_y + h F_x) / F_z`` and ``p_y = c_y + (N_x - h F_y) / F_z`` with ``h = c_z - floor``.
    NaN where ``F_z <= 0`` (no ZMP: the floor cannot pull).
    """
    h = com[:, 2] - floor
    fz = force[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        px = com[:, 0] - (moment[:, 1] + h * force[:, 0]) / fz
        py = com[:, 1] + (moment[:, 0] - h * force[:, 1]) / fz
    out = np.stack([px, py], axis=1)
    out[fz <= 0] = np.nan
    return out


def check_balance(traj: Trajectory, contacts: ContactState, th: DynamicsThresholds) -> CheckResult:
    """The ``balance`` check: per-frame value is the ZMP margin (m, > 0 inside; nan in flight)."""
    force, moment = required_wrench(traj.mass, traj.com_acc, traj.ang_momentum_rate)
    weight = traj.mass * GRAVITY
    zmp = zero_moment_point(traj.com, force, moment, th.floor_height)
    T, F, P, _ = traj.soles.shape
    pts = traj.soles[..., :2].reshape(T, F * P, 2)
    margin = support_margins(pts, contacts.point_contact.reshape(T, F * P), zmp)
    flight = contacts.airborne
    fz = force[:, 2]
    slope = th.pyramid_slope
    friction_excess = np.maximum(np.abs(force[:, 0]), np.abs(force[:, 1])) - slope * np.maximum(fz, 0.0)
    ballistic = np.linalg.norm(traj.com_acc - G_VEC, axis=1)
    pulls = ~flight & (fz <= 0)
    slips = ~flight & ~pulls & (friction_excess > 0)
    tips = ~flight & ~pulls & (margin < th.zmp_margin)
    not_ballistic = flight & (ballistic > th.ballistic_tolerance)
    flags = pulls | slips | tips | not_ballistic
    excess = np.zeros(T)
    excess[tips] = (th.zmp_margin - margin)[tips]
    excess[slips] = np.maximum(excess, friction_excess / weight)[slips]
    excess[pulls] = (-fz / weight)[pulls] + 1e-12
    excess[not_ballistic] = (ballistic - th.ballistic_tolerance)[not_ballistic]
    values = np.where(flight | pulls, np.nan, margin)
    parts = [w for w, m in (("ZMP outside the support", tips), ("needs friction", slips),
                            ("floor must pull", pulls), ("airborne CoM not ballistic", not_ballistic)) if m.any()]
    return CheckResult("balance", flags, values, "zmp_margin_m", th.zmp_margin,
                       summarize("balance", flags, ", ".join(parts)), excess,
                       {"normal_force_ratio": fz / weight, "friction_excess_ratio": friction_excess / weight,
                        "ballistic_residual": np.where(flight, ballistic, np.nan), "zmp_x": zmp[:, 0], "zmp_y": zmp[:, 1]})
