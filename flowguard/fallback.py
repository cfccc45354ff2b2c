"""The safe fallback: stop the motion, then go back to a nominal standing pose, smoothly.

Paper, Stage 2 paragraph 3: on a rejection the command is replaced by "stand"
while the reference is interpolated from the last executed frame to a nominal
pose. A rejection can come while a joint moves fast, so the plan starts from the
executed *state* (position and the velocity of the last two frames): first each
joint brakes at a constant deceleration (a share of its acceleration limit) until
it is at rest, then a minimum-jerk (quintic smoothstep) profile, with velocity and
acceleration zero at both ends, goes to the nominal pose, stretched beyond the
configured length when the velocity or acceleration limits demand it.

Differences are the backward ones of Stage 3: ``v[t] = (q[t] - q[t-1]) * fps``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from . import defaults
from .errors import ConfigError, InputValidationError
from .protocols import Segment

# Peak speed and acceleration of the quintic s(x) = 10x^3 - 15x^4 + 6x^5 on x in [0, 1].
_PEAK_DS = 1.875
_PEAK_DDS = 5.7735


@dataclass(frozen=True)
class StandFallback:
    """Brake, interpolate to a nominal pose, and command ``prompt`` afterwards.

    Attributes:
        nominal_q: (n_joints,) nominal joint angles, rad.
        nominal_root_height: pelvis height of the nominal pose, m.
        prompt: the command that replaces a rejected one ("stand").
        frames: minimum number of interpolation frames (2 to
            :data:`~flowguard.defaults.MAX_INTERPOLATION_FRAMES`).
        v_max: (n_joints,) joint speed limits, rad/s, or None.
        a_max: (n_joints,) joint acceleration limits, rad/s^2, or None.
        limit_fraction: share of the limits the plan may use, in (0, 1].
        q_min, q_max: (n_joints,) position limits, rad, or None; the nominal pose
            must lie inside them.

    Raises:
        ConfigError: any of the above out of range (checked when built, not when
            the first rejection needs the plan).
    """

    nominal_q: np.ndarray
    nominal_root_height: float
    prompt: str = defaults.FALLBACK_PROMPT
    frames: int = defaults.INTERPOLATION_FRAMES
    v_max: Optional[np.ndarray] = None
    a_max: Optional[np.ndarray] = None
    limit_fraction: float = defaults.LIMIT_FRACTION
    q_min: Optional[np.ndarray] = None
    q_max: Optional[np.ndarray] = None

    def __post_init__(self):
        q = np.asarray(self.nominal_q, dtype=np.float64)
        if q.ndim != 1 or not np.isfinite(q).all():
            raise ConfigError(f"nominal_q must be a finite (n_joints,) vector; got shape {q.shape}")
        object.__setattr__(self, "nominal_q", q)
        if isinstance(self.frames, bool) or not isinstance(self.frames, (int, np.integer)) or not (
                2 <= self.frames <= defaults.MAX_INTERPOLATION_FRAMES):
            raise ConfigError(f"fallback frames must be an int in [2, {defaults.MAX_INTERPOLATION_FRAMES}]; "
                              f"got {self.frames!r}")
        h = self.nominal_root_height
        if isinstance(h, bool) or not isinstance(h, (int, float, np.floating, np.integer)) or not math.isfinite(h):
            raise ConfigError(f"nominal_root_height must be a finite number of metres; got {h!r}")
        f = self.limit_fraction
        if isinstance(f, bool) or not isinstance(f, (int, float, np.floating)) or not (0 < f <= 1):
            raise ConfigError(f"limit_fraction must be a number in (0, 1]; got {f!r}")
        if not isinstance(self.prompt, str) or not self.prompt.strip():
            raise ConfigError(f"fallback prompt must be a non-empty string; got {self.prompt!r}")
        for name in ("v_max", "a_max", "q_min", "q_max"):
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != q.shape or np.isnan(arr).any():
                raise ConfigError(f"fallback {name} must be a ({q.shape[0]},) vector without NaN; got {arr.shape}")
            if name in ("v_max", "a_max") and not (arr > 0).all():
                raise ConfigError(f"fallback {name} must be > 0 for every joint")
            object.__setattr__(self, name, arr)
        if self.q_min is not None and self.q_max is not None:
            outside = np.flatnonzero((q < self.q_min) | (q > self.q_max))
            if len(outside):
                j = int(outside[0])
                raise ConfigError(f"nominal pose is outside the position limits at joint {j} "
                                  f"({q[j]:.6g} rad not in [{self.q_min[j]:.6g}, {self.q_max[j]:.6g}])")

    @classmethod
    def for_robot(cls, spec, *, nominal_q=None, nominal_root_height=None, **kwargs) -> "StandFallback":
        """The fallback of a :class:`~flowguard.RobotSpec`: its nominal pose and its limits.

        Args:
            spec: the robot; ``nominal_q`` / ``nominal_root_height`` default to its
                nominal pose, and its position, speed and acceleration limits bound the plan.
            **kwargs: ``prompt``, ``frames``, ``limit_fraction``.
        """
        return cls(
            nominal_q=np.asarray(spec.nominal_q if nominal_q is None else nominal_q, dtype=np.float64),
            nominal_root_height=float(spec.nominal_root_pos[2]) if nominal_root_height is None else nominal_root_height,
            v_max=np.asarray(spec.v_max), a_max=np.asarray(spec.a_max),
            q_min=np.asarray(spec.q_min), q_max=np.asarray(spec.q_max), **kwargs,
        )

    def num_frames(self, q_from: np.ndarray, fps: float) -> int:
        """Frames the quintic needs from rest at ``q_from`` to the nominal pose within the limit fraction."""
        dq = np.abs(self.nominal_q - q_from)
        n = self.frames
        if self.v_max is not None:
            duration = np.max(_PEAK_DS * dq / (self.limit_fraction * self.v_max))
            n = max(n, math.ceil(duration * fps) + 1)
        if self.a_max is not None:
            duration = np.max(np.sqrt(_PEAK_DDS * dq / (self.limit_fraction * self.a_max)))
            n = max(n, math.ceil(duration * fps) + 1)
        return int(n)

    def braking(self, q0: np.ndarray, v0: np.ndarray, fps: float, fraction: Optional[float] = None) -> np.ndarray:
        """(K, n) frames that bring every joint from ``(q0, v0)`` to rest (K = 0 when at rest).

        Each joint decelerates at ``fraction * a_max`` (``limit_fraction`` by default)
        until its speed is zero; the backward-difference speed never exceeds ``|v0|``
        and the acceleration never exceeds the deceleration.

        Args:
            q0: (n,) last executed joint angles, rad.
            v0: (n,) their velocity, rad/s (backward difference of the last two frames).
            fps: frame rate, Hz.
            fraction: share of ``a_max`` used to brake.
        """
        q0, v0 = np.asarray(q0, np.float64), np.asarray(v0, np.float64)
        speed = np.abs(v0)
        if not speed.any():
            return np.zeros((0, q0.shape[0]))
        if self.a_max is None:
            raise InputValidationError("fallback: braking from a moving state needs acceleration limits (a_max)")
        decel = (self.limit_fraction if fraction is None else fraction) * self.a_max / fps  # rad/s lost per frame
        K = int(np.max(np.ceil(speed / decel)))
        k = np.arange(1, K + 1)[:, None]
        v = np.sign(v0) * np.maximum(speed - decel * k, 0.0)  # (K, n) speed at each braking frame
        return q0 + np.cumsum(v, axis=0) / fps

    def stop_positions(self, q0: np.ndarray, v0: np.ndarray, fps: float) -> np.ndarray:
        """(n,) where each joint comes to rest when braking at the full acceleration limit."""
        frames = self.braking(q0, v0, fps, fraction=1.0)
        return np.asarray(q0, np.float64) if frames.shape[0] == 0 else frames[-1]

    def plan(self, last: Segment, *, brake_fraction: Optional[float] = None) -> Segment:
        """Frames from the executed state at the end of ``last`` to the nominal pose.

        The joints brake to rest (from the velocity of the last two frames of
        ``last``), then follow the quintic to the nominal pose. The root keeps its
        horizontal position and heading while braking; then its height goes to
        ``nominal_root_height`` and its roll and pitch to zero.

        Args:
            last: the executed history (its last two frames give the state).
            brake_fraction: share of ``a_max`` used to brake (``limit_fraction`` by default).
        """
        if last.num_frames == 0:
            raise InputValidationError("fallback: the executed history is empty")
        q0 = np.asarray(last.joint_pos[-1], dtype=np.float64)
        if q0.shape != self.nominal_q.shape:
            raise InputValidationError(
                f"fallback: last frame has {q0.shape[0]} joints, nominal pose {self.nominal_q.shape[0]}"
            )
        if not last.tail(2).is_finite():
            raise InputValidationError("fallback: the last executed frames are not finite")
        fps = float(last.fps)
        v0 = (q0 - last.joint_pos[-2]) * fps if last.num_frames >= 2 else np.zeros_like(q0)
        brake = self.braking(q0, v0, fps, brake_fraction)
        q_rest = brake[-1] if brake.shape[0] else q0
        n = self.num_frames(q_rest, fps)
        x = np.arange(1, n + 1) / n
        s = x**3 * (10 - 15 * x + 6 * x**2)
        joint_pos = np.concatenate([brake, q_rest + s[:, None] * (self.nominal_q - q_rest)])

        p0 = np.asarray(last.root_pos[-1], dtype=np.float64)
        K = brake.shape[0]
        root_pos = np.repeat(p0[None], K + n, 0)
        root_pos[K:, 2] = p0[2] + s * (self.nominal_root_height - p0[2])
        q_root = np.asarray(last.root_quat_wxyz[-1], dtype=np.float64)
        root_quat = np.concatenate([np.repeat(q_root[None] / np.linalg.norm(q_root), K, 0),
                                    _slerp_to_upright(q_root, s)])
        return Segment(joint_pos, root_pos, root_quat, fps, {"fallback": True, "braking_frames": K})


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
