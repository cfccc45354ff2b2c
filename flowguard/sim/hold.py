"""What the robot is sent when the buffer of approved segments runs dry: stop, within limits.

A deadline miss must not send anything the Gate did not approve, and must not jerk the
robot either. :class:`DecelerationHold` continues from the last two executed reference
frames, brakes every joint at no more than ``limit_fraction`` of its acceleration limit
until it rests (positions kept inside the joint limits), and then holds that pose. The
root stays where the last frame put it (the tracker balances the body; a reference root
that keeps gliding would pull the robot along).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputValidationError
from ..protocols import Segment


@dataclass(frozen=True)
class DecelerationHold:
    """Brake to rest from the last executed motion, then hold.

    Attributes:
        a_max: (n_joints,) joint acceleration limits, rad/s^2.
        q_min, q_max: (n_joints,) joint position limits, rad.
        limit_fraction: share of ``a_max`` the braking may use.
    """

    a_max: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    limit_fraction: float = 0.5

    @classmethod
    def for_robot(cls, spec, limit_fraction: float = 0.5) -> "DecelerationHold":
        """The hold of a :class:`~flowguard.RobotSpec` (its acceleration and position limits)."""
        return cls(np.asarray(spec.a_max, float), np.asarray(spec.q_min, float), np.asarray(spec.q_max, float),
                   float(limit_fraction))

    def plan(self, executed: Segment) -> Segment:
        """The braking frames after the last frame of ``executed`` (at least one frame).

        Joint speeds are the backward difference of the last two frames; each frame
        lowers every speed by at most ``limit_fraction * a_max / fps`` toward zero. The
        last frame of the plan is at rest (its speed is zero).
        """
        if executed.num_frames < 2 or not executed.is_finite():
            raise InputValidationError("DecelerationHold needs two finite executed frames to know the speed")
        dt = 1.0 / float(executed.fps)
        q = np.asarray(executed.joint_pos[-1], float)
        v = (q - np.asarray(executed.joint_pos[-2], float)) / dt
        dv = self.limit_fraction * self.a_max * dt
        frames = max(1, int(math.ceil(float(np.max(np.abs(v) / dv)))))
        out = np.empty((frames, q.shape[0]))
        for k in range(frames):
            v = np.sign(v) * np.maximum(np.abs(v) - dv, 0.0)
            q = np.clip(q + v * dt, self.q_min, self.q_max)
            out[k] = q
        root = np.repeat(np.asarray(executed.root_pos[-1], float)[None], frames, 0)
        quat = np.repeat(np.asarray(executed.root_quat_wxyz[-1], float)[None], frames, 0)
        return Segment(out, root, quat, executed.fps, {"hold": True})
