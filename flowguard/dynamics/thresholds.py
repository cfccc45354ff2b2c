"""Every number the dynamic checks use, in one frozen dataclass (SI units)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from flowguard.errors import ConfigError

#: Gravity, m/s^2 (world z up).
GRAVITY = 9.81


@dataclass(frozen=True)
class DynamicsThresholds:
    """Thresholds of the dynamic checks; chosen a priori (docs/stage3-dynamics.md says why).

    Attributes:
        floor_height: z of the floor, m.
        contact_height: a foot is in contact when its lowest sole point is below this
            height above the floor, m, and it moves slower than ``contact_speed``. 8 cm, not
            the tracker's 4 cm: stance feet of retargeted clips hover up to ~8 cm above the
            clip's own floor (``../shared/motions/README.md``, asap_ quirk).
        contact_speed: horizontal speed of the sole centre below which a foot can hold, m/s
            (the tracker's 0.5 m/s).
        zmp_margin: the ZMP must lie at least this far inside the support polygon, m
            (negative: allowed this far outside). -2 cm: the sole spheres sit at the sole's
            corners and the tracker's hip strategy asks for a CoP up to 2 cm beyond them.
        friction: Coulomb coefficient; the cone is linearised as the inscribed 4-sided
            pyramid ``|f_x|, |f_y| <= friction / sqrt(2) * f_z``.
        ballistic_tolerance: in flight ``|c_ddot - g|`` may be at most this, m/s^2.
        penetration_tolerance: sole points may be this far below the floor, m.
        float_height: with every sole point above this height, m, a frame is airborne;
            it floats when its CoM is not ballistic (8 cm, as ``contact_height``).
        skate_height: a foot whose lowest sole point is below this height, m, in this and
            the previous frame is on the floor for the skate test. Guided motion diffusion
            uses 5 cm at the foot joint; the G1's sole is 3.5 cm below its ankle-roll origin,
            and walking swing feet pass 2-5 cm above the floor, so 2.5 cm at the sole.
        skate_speed: ... and skates when its horizontal speed exceeds this, m/s (GMD: 2.5 cm
            per frame at 20 fps = 0.5 m/s).
        torque_ratio: a joint torque may reach this fraction of its URDF effort limit.
    """

    floor_height: float = 0.0
    contact_height: float = 0.08
    contact_speed: float = 0.5
    zmp_margin: float = -0.02
    friction: float = 0.6
    ballistic_tolerance: float = 3.0
    penetration_tolerance: float = 0.02
    float_height: float = 0.08
    skate_height: float = 0.025
    skate_speed: float = 0.5
    torque_ratio: float = 1.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"DynamicsThresholds.{f.name} must be a finite number; got {value!r}")
            if f.name not in ("floor_height", "zmp_margin") and value <= 0:
                raise ConfigError(f"DynamicsThresholds.{f.name} must be > 0; got {value!r}")

    @property
    def pyramid_slope(self) -> float:
        """Slope of the inscribed friction pyramid, ``friction / sqrt(2)``."""
        return self.friction / math.sqrt(2.0)
