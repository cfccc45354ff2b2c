"""The safe fallback: go back to a nominal standing pose, smoothly.

Paper, Stage 2 paragraph 3: on a rejection the command is replaced by "stand"
while the reference is interpolated from the last executed frame to a nominal
pose. The interpolation uses a minimum-jerk (quintic smoothstep) profile so
velocity and acceleration are zero at both ends, and it is stretched beyond the
configured length when the joint velocity or acceleration limits demand it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .errors import InputValidationError
from .protocols import Segment

# Peak speed and acceleration of the quintic s(x) = 10x^3 - 15x^4 + 6x^5 on x in [0, 1].
_PEAK_DS = 1.875
_PEAK_DDS = 5.7735


@dataclass(frozen=True)
class StandFallback:
    """Interpolate to a nominal pose and command ``prompt`` afterwards.

    Attributes:
        nominal_q: (n_joints,) nominal joint angles, rad.
        nominal_root_height: pelvis height of the nominal pose, m.
        prompt: the command that replaces a rejected one ("stand").
        frames: minimum number of interpolation frames.
        v_max: (n_joints,) joint speed limits, rad/s, or None.
        a_max: (n_joints,) joint acceleration limits, rad/s^2, or None.
        limit_fraction: share of the limits the interpolation may use.
    """

    nominal_q: np.ndarray
    nominal_root_height: float
    prompt: str = "stand"
    frames: int = 25
    v_max: Optional[np.ndarray] = None
    a_max: Optional[np.ndarray] = None
    limit_fraction: float = 0.5

    def __post_init__(self):
        q = np.asarray(self.nominal_q, dtype=np.float64)
        if q.ndim != 1 or not np.isfinite(q).all():
            raise InputValidationError(f"nominal_q must be a finite (n_joints,) vector; got shape {q.shape}")
        if self.frames < 2:
            raise InputValidationError(f"fallback frames must be >= 2; got {self.frames}")
        object.__setattr__(self, "nominal_q", q)

    @classmethod
    def for_robot(cls, spec, *, nominal_q=None, nominal_root_height=None, **kwargs) -> "StandFallback":
        """The fallback of a :class:`~flowguard.RobotSpec`: its nominal pose and its limits.

        Args:
            spec: the robot; ``nominal_q`` / ``nominal_root_height`` default to its
                nominal pose, and its speed and acceleration limits bound the plan.
            **kwargs: ``prompt``, ``frames``, ``limit_fraction``.
        """
        return cls(
            nominal_q=np.asarray(spec.nominal_q if nominal_q is None else nominal_q, dtype=np.float64),
            nominal_root_height=float(spec.nominal_root_pos[2] if nominal_root_height is None else nominal_root_height),
            v_max=np.asarray(spec.v_max), a_max=np.asarray(spec.a_max), **kwargs,
        )

    def num_frames(self, q_from: np.ndarray, fps: float) -> int:
        """Frames needed to reach the nominal pose within the limit fraction."""
        dq = np.abs(self.nominal_q - q_from)
        n = self.frames
        if self.v_max is not None:
            duration = np.max(_PEAK_DS * dq / (self.limit_fraction * np.asarray(self.v_max)))
            n = max(n, math.ceil(duration * fps) + 1)
        if self.a_max is not None:
            duration = np.max(np.sqrt(_PEAK_DDS * dq / (self.limit_fraction * np.asarray(self.a_max))))
            n = max(n, math.ceil(duration * fps) + 1)
        return int(n)

    def plan(self, last: Segment) -> Segment:
        """Frames from the last executed frame of ``last`` to the nominal pose.

        The root keeps its horizontal position and heading; its height goes to
        ``nominal_root_height`` and its roll and pitch to zero.
        """
        q0 = np.asarray(last.joint_pos[-1], dtype=np.float64)
        if q0.shape != self.nominal_q.shape:
            raise InputValidationError(
                f"fallback: last frame has {q0.shape[0]} joints, nominal pose {self.nominal_q.shape[0]}"
            )
        if not last.is_finite():
            raise InputValidationError("fallback: the last executed frame is not finite")
        n = self.num_frames(q0, last.fps)
        x = np.arange(1, n + 1) / n
        s = x**3 * (10 - 15 * x + 6 * x**2)
        joint_pos = q0 + s[:, None] * (self.nominal_q - q0)

        p0 = np.asarray(last.root_pos[-1], dtype=np.float64)
        root_pos = np.repeat(p0[None], n, 0)
        root_pos[:, 2] = p0[2] + s * (self.nominal_root_height - p0[2])
        root_quat = _slerp_to_upright(np.asarray(last.root_quat_wxyz[-1], dtype=np.float64), s)
        return Segment(joint_pos, root_pos, root_quat, last.fps, {"fallback": True})


def _slerp_to_upright(q_wxyz: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Slerp from ``q_wxyz`` to the yaw-only orientation with the same heading."""
    from scipy.spatial.transform import Rotation, Slerp

    q = q_wxyz / np.linalg.norm(q_wxyz)
    start = Rotation.from_quat(q[[1, 2, 3, 0]])
    yaw = start.as_euler("ZYX")[0]
    end = Rotation.from_euler("Z", yaw)
    slerp = Slerp([0.0, 1.0], Rotation.concatenate([start, end]))
    xyzw = slerp(np.clip(s, 0.0, 1.0)).as_quat()
    return xyzw[:, [3, 0, 1, 2]]
