"""Ground contact of the feet: penetration, float, skate (per frame).

* ``penetration``: the lowest sole point is more than ``penetration_tolerance`` below the floor;
  value: depth below the floor, m (0 above it).
* ``float``: every sole point is higher than ``float_height`` while the CoM is not in free
  fall (``|c_ddot - g| > ballistic_tolerance``): the robot hangs in the air. A jump is not
  floating. Value: lowest sole point above the floor, m.
* ``skate``: a foot near the floor (lowest sole point below ``skate_height`` in this and the
  previous frame) slides horizontally faster than ``skate_speed`` (guided motion diffusion's
  foot-skating test). Value: the fastest such foot's speed, m/s (0 when no foot is near).
"""

from __future__ import annotations

import numpy as np

from .centroidal import G_VEC
from .contacts import ContactState
from .result import CheckResult, summarize
from .thresholds import DynamicsThresholds
from .trajectory import Trajectory


def check_penetration(traj: Trajectory, contacts: ContactState, th: DynamicsThresholds) -> CheckResult:
    depth = np.maximum(-contacts.foot_height.min(axis=1), 0.0)
    flags = depth > th.penetration_tolerance
    return CheckResult("penetration", flags, depth, "penetration_m", th.penetration_tolerance,
                       summarize("penetration", flags, f"sole more than {100 * th.penetration_tolerance:g} cm below the floor"),
                       np.where(flags, depth - th.penetration_tolerance, 0.0))


def check_float(traj: Trajectory, contacts: ContactState, th: DynamicsThresholds) -> CheckResult:
    lowest = contacts.foot_height.min(axis=1)
    residual = np.linalg.norm(traj.com_acc - G_VEC, axis=1)
    flags = (lowest > th.float_height) & (residual > th.ballistic_tolerance)
    return CheckResult("float", flags, lowest, "lowest_sole_m", th.float_height,
                       summarize("float", flags, "both feet in the air and the CoM not falling"),
                       np.where(flags, lowest - th.float_height, 0.0), {"ballistic_residual": residual})


def skate_speeds(contacts: ContactState, th: DynamicsThresholds) -> np.ndarray:
    """``(T, F)`` horizontal speed of each foot that is near the floor now and in the previous frame, else 0."""
    near = contacts.foot_height < th.skate_height
    near[1:] &= near[:-1]
    return np.where(near, contacts.foot_speed, 0.0)


def check_skate(traj: Trajectory, contacts: ContactState, th: DynamicsThresholds) -> CheckResult:
    speed = skate_speeds(contacts, th).max(axis=1)
    flags = speed > th.skate_speed
    return CheckResult("skate", flags, speed, "skate_speed_mps", th.skate_speed,
                       summarize("skate", flags, f"a foot near the floor slides faster than {th.skate_speed:g} m/s"),
                       np.where(flags, speed - th.skate_speed, 0.0))
