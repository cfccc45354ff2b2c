"""Synthetic references with a known dynamic verdict, for tests, docs and the benchmark.

Each returns a :class:`~flowguard.protocols.Segment` (SI units, floor at z = 0) built from
the spec's nominal standing pose, or from a given clip.
"""

from __future__ import annotations

import numpy as np

from flowguard.protocols import Segment
from flowguard.robot import RobotSpec

from .contacts import FootModel


def _nominal(spec: RobotSpec, frames: int):
    q = np.repeat(np.asarray(spec.nominal_q, float)[None], frames, 0)
    rp = np.repeat(np.asarray(spec.nominal_root_pos, float)[None], frames, 0)
    rq = np.repeat(np.asarray(spec.nominal_root_quat_wxyz, float)[None], frames, 0)
    return q, rp, rq


def stand(spec: RobotSpec, frames: int = 50, fps: float = 50.0) -> Segment:
    """The nominal pose held: feasible (CoM over both feet, every torque small)."""
    q, rp, rq = _nominal(spec, frames)
    return Segment(q, rp, rq, fps, {"synthetic": "stand"})


def toe_line_x(spec: RobotSpec) -> float:
    """x of the front sole points at the nominal pose, m (the toe line)."""
    feet = FootModel.from_spec(spec)
    return float(spec.fk(spec.nominal_q, feet.links, spec.nominal_root_pos, spec.nominal_root_quat_wxyz)[:, 0].max()
                 + feet.centres[..., 0].max())


def lean_past_toes(spec: RobotSpec, angle_deg: float = 20.0, frames: int = 50, fps: float = 50.0) -> Segment:
    """The nominal pose tipped forward as a rigid body about the toe line and held there.

    The toes stay on the floor, the heels rise by ``0.17 sin(angle)`` m; from ~8 deg on the
    CoM is ahead of the toes, so no contact force can hold the pose (static ZMP = CoM).
    """
    q, rp, rq = _nominal(spec, frames)
    th = np.deg2rad(angle_deg)
    pivot = np.array([toe_line_x(spec), 0.0, 0.0])
    R = np.array([[np.cos(th), 0.0, np.sin(th)], [0.0, 1.0, 0.0], [-np.sin(th), 0.0, np.cos(th)]])
    rp = pivot + (rp - pivot) @ R.T
    half = np.array([np.cos(th / 2), 0.0, np.sin(th / 2), 0.0])  # about +y: the head goes to +x
    w1, x1, y1, z1 = half
    w2, x2, y2, z2 = rq.T
    rq = np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                   w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)
    return Segment(q, rp, rq, fps, {"synthetic": f"lean {angle_deg:g} deg past the toes"})


def levitation(spec: RobotSpec, height: float = 0.3, frames: int = 50, fps: float = 50.0) -> Segment:
    """The nominal pose held ``height`` m above the floor: no contact, CoM not falling."""
    q, rp, rq = _nominal(spec, frames)
    rp[:, 2] += height
    return Segment(q, rp, rq, fps, {"synthetic": f"levitation {height:g} m"})


def free_fall(spec: RobotSpec, height: float = 0.5, frames: int = 10, fps: float = 50.0) -> Segment:
    """The nominal pose dropped from ``height`` m: ``z(t) = z0 + height - g t^2 / 2`` (ballistic)."""
    from .thresholds import GRAVITY

    q, rp, rq = _nominal(spec, frames)
    t = np.arange(frames) / fps
    rp[:, 2] += height - 0.5 * GRAVITY * t * t
    return Segment(q, rp, rq, fps, {"synthetic": f"free fall from {height:g} m"})


def time_compressed(segment: Segment, factor: float = 3.0) -> Segment:
    """The same frames played ``factor`` times faster (fps multiplied): every rate scales by
    ``factor`` and every acceleration by ``factor^2``."""
    return Segment(segment.joint_pos, segment.root_pos, segment.root_quat_wxyz, segment.fps * factor,
                   {**segment.meta, "synthetic": f"time-compressed x{factor:g}"})
