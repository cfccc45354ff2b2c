"""Run the dynamic checks on a segment, standalone or inside the kinematic screen."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from flowguard.errors import ConfigError, InputValidationError
from flowguard.robot import RobotSpec

from . import DYNAMIC_CHECKS
from .centroidal import check_balance
from .contacts import G1_FOOT_LINKS, FootModel, infer_contacts
from .ground import check_float, check_penetration, check_skate
from .result import CheckResult
from .thresholds import DynamicsThresholds
from .torque import WrenchDistribution, check_torque
from .trajectory import build_trajectory


@dataclass(frozen=True)
class DynamicReport:
    """Result of :meth:`DynamicScreen.check`.

    Attributes:
        ok: no enabled check flagged any frame and the input was valid.
        reason: "" when ok, else one line (a bad input's reason, or the checks' reasons).
        frame_flags: ``(T,)`` any check flagged the frame.
        results: check name -> :class:`CheckResult` (empty when the input was rejected).
        latency_ms: wall time, ms.
    """

    ok: bool
    reason: str
    frame_flags: np.ndarray
    results: dict
    latency_ms: float


class DynamicScreen:
    """Balance, torque and ground checks of a reference segment with its root trajectory.

    Args:
        spec: the robot (its URDF gives masses, inertias, effort limits and the sole spheres).
        checks: subset of :data:`~flowguard.dynamics.DYNAMIC_CHECKS`.
        thresholds: :class:`DynamicsThresholds` (defaults documented there).
        foot_links: links whose sphere collision geometry is the sole.
    """

    def __init__(self, spec: RobotSpec, checks: Sequence[str] = DYNAMIC_CHECKS,
                 thresholds: DynamicsThresholds | None = None, foot_links: Sequence[str] = G1_FOOT_LINKS):
        checks = tuple(checks)
        if not checks or set(checks) - set(DYNAMIC_CHECKS):
            raise ConfigError(f"dynamic checks must be a non-empty subset of {DYNAMIC_CHECKS}; got {checks}")
        self.spec = spec
        self.checks = checks
        self.thresholds = thresholds or DynamicsThresholds()
        self.feet = FootModel.from_spec(spec, tuple(foot_links))
        self._model = spec.model()
        self._data = self._model.createData()
        self._effort = np.asarray(spec.effort_max, dtype=np.float64)
        self._qp = WrenchDistribution(self.thresholds.pyramid_slope) if "torque" in checks else None

    @classmethod
    def for_g1(cls, **kw) -> "DynamicScreen":
        return cls(RobotSpec.g1(), **kw)

    def validate(self, joint_pos, root_pos, root_quat_wxyz, dt) -> tuple:
        """Float64 ``(T, n)``, ``(T, 3)``, ``(T, 4)`` arrays and ``dt``, or a reason string.

        A ``(3,)`` / ``(4,)`` root is held for every frame. Bad data gives a reason (the caller
        fails closed); a non-2-D ``joint_pos`` is a programming error and raises.
        """
        q = np.asarray(joint_pos, dtype=np.float64)
        if q.ndim != 2:
            raise InputValidationError(f"joint_pos must be 2-D (T, {self.spec.n_joints}) rad, got shape {q.shape}")
        T = q.shape[0]
        if q.shape[1] != self.spec.n_joints:
            return f"joint_pos has {q.shape[1]} joints, expected {self.spec.n_joints}"
        if T == 0:
            return "empty segment (T = 0)"
        if root_pos is None or root_quat_wxyz is None:
            return f"dynamic checks {self.checks} need root_pos and root_quat_wxyz"
        rp = np.asarray(root_pos, dtype=np.float64)
        rq = np.asarray(root_quat_wxyz, dtype=np.float64)
        rp = np.broadcast_to(rp, (T, 3)) if rp.shape == (3,) else rp
        rq = np.broadcast_to(rq, (T, 4)) if rq.shape == (4,) else rq
        if rp.shape != (T, 3) or rq.shape != (T, 4):
            return f"root_pos/root_quat_wxyz must be ({T}, 3)/({T}, 4); got {np.shape(root_pos)}/{np.shape(root_quat_wxyz)}"
        if not (np.isfinite(q).all() and np.isfinite(rp).all() and np.isfinite(rq).all()):
            return "joint_pos, root_pos or root_quat_wxyz holds NaN or inf"
        norm = np.linalg.norm(rq, axis=1)
        if np.any(np.abs(norm - 1.0) > 1e-3):
            return f"root_quat_wxyz is not unit (worst norm {float(norm[np.argmax(np.abs(norm - 1))]):.4f}); expected w, x, y, z"
        if not (isinstance(dt, (int, float, np.floating, np.integer)) and np.isfinite(dt) and dt > 0):
            return f"dt must be a finite number > 0 s, got {dt!r}"
        return q, np.ascontiguousarray(rp), np.ascontiguousarray(rq), float(dt)

    def check(self, joint_pos, root_pos, root_quat_wxyz, dt: float) -> DynamicReport:
        """Screen one segment.

        Args:
            joint_pos: ``(T, n)`` rad. root_pos: ``(T, 3)`` or ``(3,)`` m, floor at
                ``thresholds.floor_height``. root_quat_wxyz: ``(T, 4)`` or ``(4,)``, w first.
            dt: frame period, s.
        """
        t0 = time.perf_counter()
        valid = self.validate(joint_pos, root_pos, root_quat_wxyz, dt)
        if isinstance(valid, str):
            n = int(np.shape(joint_pos)[0])
            return DynamicReport(False, valid, np.ones(n, bool), {}, 1e3 * (time.perf_counter() - t0))
        q, rp, rq, dt = valid
        traj = build_trajectory(self._model, self._data, self.feet, q, rp, rq, dt)
        contacts = infer_contacts(traj.soles, dt, self.thresholds)
        th = self.thresholds
        results = {}
        for name in self.checks:
            if name == "torque":
                results[name] = check_torque(self._model, self._data, self.feet, traj, contacts,
                                             self._effort, th, self._qp)
            else:
                results[name] = _CHECKS[name](traj, contacts, th)
        flags = np.zeros(q.shape[0], bool)
        for r in results.values():
            flags |= r.flags
        reason = "; ".join(r.reason for r in results.values() if r.reason)
        return DynamicReport(not flags.any(), reason, flags, results, 1e3 * (time.perf_counter() - t0))

    def extend(self, report, joint_pos, root_pos, root_quat_wxyz, dt: float, t0: float):
        """``report`` (a :class:`~flowguard.kinematic.ScreenReport`) with the dynamic checks added.

        Frame flags and reasons are merged, ``kind_flags`` and ``values`` gain one entry per
        dynamic check, violation rows are appended, and ``latency_ms`` counts from ``t0``. JV and
        SC keep their meaning (limit and collision frames only). A bad input flags every frame.
        """
        dyn = self.check(joint_pos, root_pos, root_quat_wxyz, dt)
        T = len(report.frame_flags)
        if not dyn.results:
            return dataclasses.replace(report, ok=False, frame_flags=np.ones(T, bool),
                                       reason="; ".join(r for r in (report.reason, dyn.reason) if r),
                                       latency_ms=1e3 * (time.perf_counter() - t0))
        kind_flags = dict(report.kind_flags)
        values = dict(getattr(report, "values", {}) or {})
        raw = list(report._raw)
        for name, r in dyn.results.items():
            kind_flags[name] = r.flags
            values[name] = r.values
            if r.flags.any():
                t = np.flatnonzero(r.flags)
                raw.append((name, t, np.full(len(t), r.value_name), r.values[t], np.full(len(t), r.limit), r.excess[t]))
        frame_flags = report.frame_flags | dyn.frame_flags
        return dataclasses.replace(report, ok=bool(report.ok and dyn.ok), frame_flags=frame_flags,
                                   reason="; ".join(r for r in (report.reason, dyn.reason) if r),
                                   kind_flags=kind_flags, values=values, _raw=tuple(raw),
                                   latency_ms=1e3 * (time.perf_counter() - t0))


_CHECKS = {"balance": check_balance, "penetration": check_penetration, "float": check_float, "skate": check_skate}

__all__ = ["DynamicScreen", "DynamicReport", "CheckResult"]
