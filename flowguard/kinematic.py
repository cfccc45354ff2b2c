"""Stage 3: the hard kinematic screen (paper III-D), the last check before the tracker.

Checks a segment of joint angles against position, velocity and acceleration
limits and, optionally, self-collision (sphere model or Coal convex hulls).

Differences are backward: ``v[t] = (q[t] - q[t-1]) / dt`` and
``a[t] = (q[t] - 2 q[t-1] + q[t-2]) / dt^2``. ``prev`` holds the frames executed
before the segment, so the first frames are checked across the boundary; without
``prev`` frame 0 has no velocity and frames 0-1 no acceleration.

Bad input policy: a segment with the wrong joint count, NaN/inf, data that is not
real numbers (bool, complex, datetime, strings, object), an empty segment, a ``dt``
that is not a positive finite real (or so small that ``1/dt`` overflows) or a root
quaternion whose norm is off by more than 1e-3 gives ``ok=False`` with a reason; a
velocity or acceleration that overflows to inf or NaN counts as a violation (every
comparison is written so that NaN fails it) (generator output is data, the screen must fail closed
and keep streaming). Passing something that is not a 2-D array (a single frame, a
batch) is a programming error and raises :class:`InputValidationError`; so do
invalid constructor arguments (:class:`ConfigError`).

Rates (the paper's JV and SC, section IV-A): JV is the share of frames with any
joint outside a position, velocity or acceleration bound (of the enabled checks);
SC is the share of frames with any tested pair in collision.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np

from flowguard import defaults
from flowguard.dynamics import DYNAMIC_CHECKS
from flowguard.errors import ConfigError, InputValidationError, require
from flowguard.protocols import REAL_KINDS
from flowguard.robot import RobotSpec, convex_collision_model

LIMIT_CHECKS = ("position", "velocity", "acceleration")
ALL_CHECKS = LIMIT_CHECKS + ("self_collision",)
KNOWN_CHECKS = ALL_CHECKS + DYNAMIC_CHECKS  # dynamic ones: flowguard.dynamics, opt-in
_KIND = {0: "position", 1: "velocity", 2: "acceleration", 3: "self_collision"}
_EMPTY_T = np.zeros(0, bool)


@dataclass(frozen=True)
class ScreenReport:
    """Result of :meth:`KinematicScreen.check` for one segment.

    Attributes:
        ok: True only if every enabled check passed on every frame.
        reason: "" when ok, else a one-line summary.
        frame_flags: ``(T,)`` bool, any violation at that frame.
        kind_flags: kind -> ``(T,)`` bool, per enabled check.
        joint_limit_violation_rate: JV, share of frames with a position/velocity/
            acceleration violation.
        self_collision_rate: SC, share of frames in collision (nan if not checked).
        latency_ms: wall time of the check, ms (``latency_s`` gives seconds).
        values: dynamic check -> ``(T,)`` per-frame value (ZMP margin m, torque ratio,
            penetration m, ...; see :mod:`flowguard.dynamics`); empty without them.
        num_violating_frames: (property) frames with any violation, the score the
            Gate records for Stage 3 (threshold 0).
        violations: (property) pandas DataFrame with columns frame, joint, kind,
            value, limit, excess; built on first access. For collisions ``joint``
            names the pair ``"a|b"``, ``value`` is the distance (m, for spheres) and
            ``limit`` the required clearance.
    """

    ok: bool
    reason: str
    frame_flags: np.ndarray
    kind_flags: dict
    joint_limit_violation_rate: float
    self_collision_rate: float
    latency_ms: float
    _raw: tuple = field(default=(), repr=False, compare=False)
    values: dict = field(default_factory=dict, compare=False)

    @property
    def latency_s(self) -> float:
        """Wall time of the check, s (``latency_ms / 1000``)."""
        return self.latency_ms / 1e3

    @property
    def num_violating_frames(self) -> int:
        """Frames with any violation (all frames of an invalid segment)."""
        return int(np.count_nonzero(self.frame_flags))

    @cached_property
    def violations(self):
        import pandas as pd

        cols = ["frame", "joint", "kind", "value", "limit", "excess"]
        rows = []
        for kind, frames, names, values, limits, *excess in self._raw:
            if excess:  # dynamic checks carry their own excess
                rows.extend((int(t), n, kind, float(v), float(lim), float(e))
                            for t, n, v, lim, e in zip(frames, names, values, limits, excess[0]))
                continue
            for t, n, v, lim in zip(frames, names, values, limits):
                ex = (lim - v) if kind == "self_collision" else (abs(v) - lim if kind != "position" else
                                                               max(v - lim[1], lim[0] - v))
                lim_out = lim if kind != "position" else (lim[1] if v > lim[1] else lim[0])
                rows.append((int(t), n, kind, float(v), float(lim_out), float(ex)))
        return pd.DataFrame(rows, columns=cols)


def _reason(raw) -> str:
    """One line from the raw violations ``(kind, frames, names, values, limits)`` of a screen."""
    return "; ".join(f"{r[0]}: {len(r[1])} violation(s), first at frame {int(r[1].min())} ({r[2][int(r[1].argmin())]})"
                     for r in raw)


def _part(report: ScreenReport, start: int, stop: int) -> ScreenReport:
    """The report of frames ``start:stop`` of a limits/collision screen, as if screened alone
    (frames renumbered from 0; a part's velocities and accelerations were read across its start)."""
    frame_flags = report.frame_flags[start:stop]
    kind_flags = {kind: f[start:stop] for kind, f in report.kind_flags.items()}
    raw = []
    for kind, frames, names, values, limits in report._raw:
        keep = (frames >= start) & (frames < stop)
        if keep.any():
            kept = [lim for lim, k in zip(limits, keep) if k] if isinstance(limits, list) else limits[keep]
            raw.append((kind, frames[keep] - start, names[keep], values[keep], kept))
    lim = np.zeros(stop - start, bool)
    for kind in LIMIT_CHECKS:
        if kind in kind_flags:
            lim |= kind_flags[kind]
    col = kind_flags.get("self_collision")
    ok = not frame_flags.any()
    return ScreenReport(ok, "" if ok else _reason(raw), frame_flags, kind_flags, float(lim.mean()),
                        float(col.mean()) if col is not None else float("nan"), report.latency_ms, tuple(raw))


def _failed(reason: str, t0: float, n: int = 0) -> ScreenReport:
    flags = np.ones(n, bool)
    return ScreenReport(False, reason, flags, {}, 1.0 if n else float("nan"), float("nan"),
                        _ms(t0))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _real_dt(dt) -> str:
    """Why ``dt`` is not a usable frame period ("" when it is)."""
    if isinstance(dt, (bool, np.bool_)) or not isinstance(dt, (int, float, np.floating, np.integer)):
        return f"dt must be a real number > 0 s, got {dt!r}"
    with np.errstate(over="ignore", divide="ignore"):
        rate = 1.0 / float(dt) if float(dt) != 0 else float("inf")
    if not (np.isfinite(dt) and dt > 0 and np.isfinite(rate)):
        return f"dt must be a finite number > 0 s whose inverse is finite, got {dt!r}"
    return ""


def _not_real(x) -> str:
    """Why ``x`` is not an array of real numbers ("" when it is)."""
    kind = np.asarray(x).dtype.kind
    return "" if kind in REAL_KINDS else f"dtype {np.asarray(x).dtype} is not real numbers"


class KinematicScreen:
    """Hard kinematic screen of a robot (Stage 3).

    Args:
        spec: the robot (:class:`RobotSpec`).
        checks: subset of ``("position", "velocity", "acceleration", "self_collision")``
            plus the dynamic checks ``("balance", "torque", "penetration", "float", "skate")``
            (:mod:`flowguard.dynamics`; they need the root trajectory in :meth:`check`).
        collision: ``"spheres"`` (the paper's model, fast) or ``"convex"`` (Coal
            convex hulls of the URDF meshes, exact up to hull inflation).
        margin: clearance in m added to the collision test; None uses the sphere
            file's margin (0.03 m for the G1) for spheres and 0.0 for convex.
    """

    def __init__(self, spec: RobotSpec, checks: Sequence[str] = ALL_CHECKS, collision: str = defaults.COLLISION,
                 margin: float | None = None):
        checks = tuple(checks)
        unknown = set(checks) - set(KNOWN_CHECKS)
        if unknown or not checks:
            raise ConfigError(f"checks must be a non-empty subset of {KNOWN_CHECKS}, got {checks}")
        if collision not in ("spheres", "convex"):
            raise ConfigError(f"collision must be 'spheres' or 'convex', got {collision!r}")
        if margin is not None and not (np.isfinite(margin) and margin >= 0):
            raise ConfigError(f"margin must be a finite number >= 0 m, got {margin!r}")
        self.spec = spec
        self.checks = checks
        self.collision = collision
        self.margin = margin
        self._pos, self._vel, self._acc = (c in checks for c in LIMIT_CHECKS)
        self._col = "self_collision" in checks
        self._n = spec.n_joints
        self._lo, self._hi = spec.q_min, spec.q_max
        self._vmax, self._amax = spec.v_max, spec.a_max
        self._names = np.array(spec.joint_names)
        if self._col:
            self._setup_collision()
        self._dynamics = None
        if set(checks) & set(DYNAMIC_CHECKS):
            from flowguard.dynamics.screen import DynamicScreen

            self._dynamics = DynamicScreen(spec, [c for c in checks if c in DYNAMIC_CHECKS])

    @classmethod
    def for_g1(cls, **kw) -> "KinematicScreen":
        """Screen of the Unitree G1 29-DoF with the shipped data (``RobotSpec.g1()``)."""
        return cls(RobotSpec.g1(), **kw)

    # ------------------------------------------------------------------ setup
    def _setup_collision(self) -> None:
        pin = require("pinocchio", "robot")
        self._pin = pin
        model = self.spec.model()
        self._model, self._data = model, model.createData()
        self._q_full = self.spec.full_configuration(self.spec.nominal_q)
        if self.collision == "spheres":
            sm = self.spec.spheres
            if sm is None:
                raise ConfigError(f"{self.spec.name} has no sphere model; use collision='convex'")
            jids, offs = self.spec.sphere_joints()
            uniq, self._sj_inv = np.unique(jids, return_inverse=True)
            self._sj_list = [int(j) for j in uniq]  # Pinocchio wants Python ints
            self._s_off = np.asarray(offs)
            self._sj_refs, self._sj_refs_of = [], None  # see _sphere_distances
            self._pairs = sm.pairs
            m = sm.margin if self.margin is None else self.margin
            self._thr = sm.radii[sm.pairs[:, 0]] + sm.radii[sm.pairs[:, 1]] + m
            self._pair_names = np.array(sm.pair_names)
        else:
            coal = require("coal", "robot")
            self._coal = coal
            gm, pairs, centres, radii, links = convex_collision_model(self.spec)
            self._gm, self._gdata = gm, gm.createData()
            self._cpairs, self._gc, self._gr = pairs, centres, radii
            self._gj = [int(g.parentJoint) for g in gm.geometryObjects]
            self._gplace = [g.placement for g in gm.geometryObjects]
            self._cmargin = 0.0 if self.margin is None else float(self.margin)
            self._req = coal.CollisionRequest()
            self._req.security_margin = self._cmargin
            self._pair_names = np.array([f"{links[a]}|{links[b]}" for a, b in pairs])

    # ------------------------------------------------------------------ API
    def check(self, joint_pos, dt: float, prev=None, root_pos=None, root_quat_wxyz=None) -> ScreenReport:
        """Screen one segment.

        Args:
            joint_pos: ``(T, n)`` joint angles, rad.
            dt: frame period, s (> 0).
            prev: ``(k, n)`` frames executed before the segment (last row = the
                frame just before ``joint_pos[0]``), or None.
            root_pos: optional ``(T, 3)`` or ``(3,)`` pelvis positions, m (validated;
                self-collision does not depend on the root pose).
            root_quat_wxyz: optional ``(T, 4)`` or ``(4,)`` unit quaternions, w first.

        Returns:
            :class:`ScreenReport`.

        Raises:
            InputValidationError: ``joint_pos`` or ``prev`` is not 2-D.
        """
        t0 = time.perf_counter()
        checked = self._validated(joint_pos, dt, prev, root_pos, root_quat_wxyz, t0)
        if isinstance(checked, ScreenReport):
            return checked
        q, q_all, k = checked
        report = self._screen(q, q_all, k, float(dt), t0)
        if self._dynamics is not None:
            report = self._dynamics.extend(report, q, root_pos, root_quat_wxyz, float(dt), t0)
        return report

    def check_with_stop(self, joint_pos, stop_joint_pos, dt: float, prev=None, root_pos=None, root_quat_wxyz=None,
                        stop_root_pos=None, stop_root_quat_wxyz=None) -> "tuple[ScreenReport, ScreenReport | None]":
        """Screen a segment and the braking stop that would follow it, in one pass.

        The reports are those of ``check(joint_pos, dt, prev, root_pos, root_quat_wxyz)`` and,
        when that one passes, of ``check(stop_joint_pos, dt, prev=<the two frames before the stop>,
        stop_root_pos, stop_root_quat_wxyz)`` (None when the segment fails: a stop from a rejected
        segment is never needed). Every test is per frame, and the velocity and acceleration of a
        stop frame read the same frames either way, so screening the concatenation and splitting
        its flags gives the same reports with one forward-kinematics loop and one pass of array
        operations. With dynamic checks (which read the root trajectory across the junction) the
        two are screened separately.

        Args:
            joint_pos: ``(T, n)`` segment, rad; ``stop_joint_pos``: ``(S, n)`` frames after it, rad.
            dt, prev, root_pos, root_quat_wxyz: as in :meth:`check`; ``stop_root_*`` for the stop.
        """
        t0 = time.perf_counter()
        head = np.asarray(joint_pos)
        if self._dynamics is not None:
            first = self.check(joint_pos, dt, prev, root_pos, root_quat_wxyz)
            if not first.ok:
                return first, None
            return first, self.check(stop_joint_pos, dt, self._frames_before_stop(prev, head), stop_root_pos,
                                     stop_root_quat_wxyz)
        checked = self._validated(joint_pos, dt, prev, root_pos, root_quat_wxyz, t0)
        if isinstance(checked, ScreenReport):
            return checked, None
        q, q_all, k = checked
        stop_checked = self._validated(stop_joint_pos, dt, q_all[-2:], stop_root_pos, stop_root_quat_wxyz, t0)
        if isinstance(stop_checked, ScreenReport):  # a stop that cannot be screened (NaN, bad root): it fails alone
            first = self._screen(q, q_all, k, float(dt), t0)
            return first, (stop_checked if first.ok else None)
        s = stop_checked[0]
        T = q.shape[0]
        both = self._screen(np.concatenate((q, s)), np.concatenate((q_all, s)), k, float(dt), t0)
        first = _part(both, 0, T)
        return first, (_part(both, T, T + s.shape[0]) if first.ok else None)

    @staticmethod
    def _frames_before_stop(prev, joint_pos: np.ndarray):
        """The last two frames of ``prev`` followed by ``joint_pos``: what a stop after the segment follows."""
        if prev is None or not np.asarray(prev).shape[0]:
            return joint_pos[-2:]
        return np.concatenate((np.asarray(prev)[-2:], joint_pos))[-2:]

    def _validated(self, joint_pos, dt, prev, root_pos, root_quat_wxyz, t0: float):
        """``(q, q_all, k)`` float64 frames, prev frames + frames, and how many prev frames; or the
        failed :class:`ScreenReport` saying why the input cannot be screened."""
        raw_q = np.asarray(joint_pos)
        if raw_q.ndim == 2 and _not_real(raw_q):
            return _failed(f"joint_pos: {_not_real(raw_q)}", t0, raw_q.shape[0])
        q = np.asarray(raw_q, dtype=np.float64) if raw_q.ndim == 2 else raw_q
        if q.ndim != 2:
            raise InputValidationError(
                f"joint_pos must be 2-D (T, {self._n}) rad, got shape {q.shape}; use check_batch for (N, T, n)")
        T = q.shape[0]
        if q.shape[1] != self._n:
            return _failed(f"joint_pos has {q.shape[1]} joints, expected {self._n} ({self.spec.name})", t0, T)
        if T == 0:
            return _failed("empty segment (T = 0)", t0, 0)
        if not np.isfinite(q).all():
            return _failed("joint_pos holds NaN or inf", t0, T)
        bad_dt = _real_dt(dt)
        if bad_dt:
            return _failed(bad_dt, t0, T)
        k = 0
        q_all = q
        if prev is not None:
            p = np.asarray(prev)
            if p.ndim == 2 and _not_real(p):
                return _failed(f"prev: {_not_real(p)}", t0, T)
            p = np.asarray(p, dtype=np.float64) if p.ndim == 2 else p
            if p.ndim != 2:
                raise InputValidationError(f"prev must be 2-D (k, {self._n}) rad, got shape {p.shape}")
            if p.shape[1] != self._n:
                return _failed(f"prev has {p.shape[1]} joints, expected {self._n}", t0, T)
            if p.shape[0]:
                p = p[-2:]
                if not np.isfinite(p).all():
                    return _failed("prev holds NaN or inf", t0, T)
                k = p.shape[0]
                q_all = np.concatenate((p, q))
        bad = self._check_root(root_pos, root_quat_wxyz, T)
        if bad:
            return _failed(bad, t0, T)
        return q, q_all, k

    def check_batch(self, segments, dt: float) -> "BatchReport":
        """Screen many sequences at once (evaluation: JV/SC over long rollouts).

        Args:
            segments: ``(N, T, n)`` array or a list of ``(T_i, n)`` arrays, rad.
            dt: frame period, s.

        Returns:
            :class:`BatchReport`; each sequence starts fresh (no ``prev``).
        """
        t0 = time.perf_counter()
        if self._dynamics is not None:
            raise ConfigError("check_batch has no root trajectories; screen dynamic checks with check()")
        if isinstance(segments, np.ndarray) and segments.ndim == 3:
            seqs = list(segments)
        elif isinstance(segments, (list, tuple)):
            seqs = [np.asarray(s) for s in segments]
        else:
            raise InputValidationError(f"segments must be (N, T, {self._n}) or a list of (T, {self._n}) arrays")
        if not seqs:
            raise InputValidationError("segments is empty")
        for i, s in enumerate(seqs):
            if s.ndim != 2:
                raise InputValidationError(f"segments[{i}] must be 2-D, got {s.shape}")
            if _not_real(s):
                raise InputValidationError(f"segments[{i}]: {_not_real(s)}")
        seqs = [np.asarray(s, dtype=np.float64) for s in seqs]
        if _real_dt(dt):
            raise InputValidationError(_real_dt(dt))
        lens = np.array([len(s) for s in seqs])
        reasons = [""] * len(seqs)
        good = np.ones(len(seqs), bool)
        for i, s in enumerate(seqs):
            if s.shape[1] != self._n or len(s) == 0 or not np.isfinite(s).all() or not dt > 0:
                good[i] = False
                reasons[i] = (f"{s.shape[1]} joints, expected {self._n}" if s.shape[1] != self._n else
                              "empty" if len(s) == 0 else "NaN or inf" if dt > 0 else "dt <= 0")
        flags_all = {c: np.zeros(int(lens.sum()), bool) for c in self.checks}
        offs = np.concatenate(([0], np.cumsum(lens)))
        idx = np.flatnonzero(good)
        if len(idx):
            Q = np.concatenate([seqs[i] for i in idx])
            starts = np.concatenate(([0], np.cumsum(lens[idx])))[:-1]
            fl = self._limit_flags(Q, float(dt), starts)
            if self._col:
                fl["self_collision"] = self._collision_flags(Q)[0]
            cursor = 0
            for i in idx:
                for c in self.checks:
                    flags_all[c][offs[i]:offs[i + 1]] = fl[c][cursor:cursor + lens[i]]
                cursor += lens[i]
        bad_rows = np.repeat(~good, lens)
        lim = np.zeros(int(lens.sum()), bool)
        for c in LIMIT_CHECKS:
            if c in flags_all:
                lim |= flags_all[c]
        lim |= bad_rows
        col = flags_all.get("self_collision")
        anyf = lim | (col if col is not None else False)
        per_ok = np.array([not anyf[offs[i]:offs[i + 1]].any() and good[i] for i in range(len(seqs))])
        for i in range(len(seqs)):
            if good[i] and not per_ok[i]:
                kinds = [c for c in self.checks if flags_all[c][offs[i]:offs[i + 1]].any()]
                reasons[i] = "violations: " + ", ".join(kinds)
        n = max(len(lim), 1)
        return BatchReport(
            ok=per_ok, reasons=tuple(reasons), lengths=lens, kind_flags=flags_all,
            joint_limit_violation_rate=float(lim.sum() / n),
            self_collision_rate=float(col.sum() / n) if col is not None else float("nan"),
            latency_ms=_ms(t0),
        )

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _check_root(root_pos, root_quat, T) -> str:
        for name, x in (("root_pos", root_pos), ("root_quat_wxyz", root_quat)):
            if x is not None and _not_real(x):
                return f"{name}: {_not_real(x)}"
        if root_pos is not None:
            rp = np.asarray(root_pos, dtype=np.float64)
            if rp.shape not in ((3,), (T, 3)) or not np.isfinite(rp).all():
                return f"root_pos must be finite (3,) or ({T}, 3) m, got shape {rp.shape}"
        if root_quat is not None:
            rq = np.asarray(root_quat, dtype=np.float64)
            if rq.shape not in ((4,), (T, 4)) or not np.isfinite(rq).all():
                return f"root_quat_wxyz must be finite (4,) or ({T}, 4), got shape {rq.shape}"
            with np.errstate(over="ignore", invalid="ignore"):
                norm = np.sqrt((rq * rq).sum(-1))
            if not np.all(np.abs(norm - 1.0) <= 1e-3):
                return f"root_quat_wxyz is not unit (norm {float(np.max(np.abs(norm - 1))) + 1:.4f}); expected w, x, y, z"
        return ""

    def _screen(self, q, q_all, k, dt, t0) -> ScreenReport:
        T = q.shape[0]
        raw = []
        kind_flags = {}
        lim_flags = np.zeros(T, bool)
        # Every test is "not inside", so NaN (an overflow of a tiny dt) is a violation.
        if self._pos:
            bad = ~((q >= self._lo) & (q <= self._hi))
            f = bad.any(1)
            kind_flags["position"] = f
            if f.any():
                lim_flags |= f
                t, j = np.nonzero(bad)
                raw.append(("position", t, self._names[j], q[t, j],
                            list(zip(self._lo[j], self._hi[j]))))
        if (self._vel or self._acc) and q_all.shape[0] > 1:
            with np.errstate(over="ignore", invalid="ignore"):
                v = np.diff(q_all, axis=0) / dt  # v[i] belongs to frame i + 1 of q_all
            if self._vel:
                vs = v[-T:]  # the last T velocities are the segment's (fewer when no prev)
                s0 = T - vs.shape[0]
                bad = ~(np.abs(vs) <= self._vmax)
                f = np.zeros(T, bool)
                f[s0:] = bad.any(1)
                kind_flags["velocity"] = f
                if f.any():
                    lim_flags |= f
                    t, j = np.nonzero(bad)
                    raw.append(("velocity", t + s0, self._names[j], vs[t, j], self._vmax[j]))
            if self._acc and q_all.shape[0] > 2:
                with np.errstate(over="ignore", invalid="ignore"):
                    a = np.diff(v, axis=0) / dt
                as_ = a[-T:]
                bad = ~(np.abs(as_) <= self._amax)
                f = np.zeros(T, bool)
                f[T - as_.shape[0]:] = bad.any(1)
                kind_flags["acceleration"] = f
                if f.any():
                    lim_flags |= f
                    t, j = np.nonzero(bad)
                    raw.append(("acceleration", t + (T - as_.shape[0]), self._names[j], as_[t, j], self._amax[j]))
            elif self._acc:
                kind_flags["acceleration"] = np.zeros(T, bool)
        else:
            if self._vel:
                kind_flags["velocity"] = np.zeros(T, bool)
            if self._acc:
                kind_flags["acceleration"] = np.zeros(T, bool)
        sc = float("nan")
        frame_flags = lim_flags
        if self._col:
            cf, craw = self._collision_flags(q)
            kind_flags["self_collision"] = cf
            sc = float(cf.mean())
            if cf.any():
                frame_flags = lim_flags | cf
                raw.append(craw)
        ok = not frame_flags.any()
        return ScreenReport(ok, "" if ok else _reason(raw), frame_flags, kind_flags, float(lim_flags.mean()), sc,
                            _ms(t0), tuple(raw))

    def _limit_flags(self, Q, dt, starts) -> dict:
        """Per-frame flags over concatenated sequences; differences never cross ``starts``."""
        out = {}
        if self._pos:
            out["position"] = (~((Q >= self._lo) & (Q <= self._hi))).any(1)
        first = np.zeros(len(Q), bool)
        first[starts] = True
        second = np.zeros(len(Q), bool)
        second[(starts + 1)[starts + 1 < len(Q)]] = True
        v = np.zeros_like(Q)
        with np.errstate(over="ignore", invalid="ignore"):
            v[1:] = np.diff(Q, axis=0) / dt
        if self._vel:
            out["velocity"] = (~(np.abs(v) <= self._vmax)).any(1) & ~first
        if self._acc:
            a = np.zeros_like(Q)
            with np.errstate(over="ignore", invalid="ignore"):
                a[1:] = np.diff(v, axis=0) / dt
            out["acceleration"] = (~(np.abs(a) <= self._amax)).any(1) & ~first & ~second
        return out

    def _collision_flags(self, q) -> tuple[np.ndarray, tuple]:
        if self.collision == "spheres":
            d = self.sphere_distances(q)
            hit = d < self._thr
            t, p = np.nonzero(hit)
            return hit.any(1), ("self_collision", t, self._pair_names[p], d[t, p], self._thr[p])
        return self._convex_flags(q)

    def sphere_distances(self, q) -> np.ndarray:
        """Centre distances of the sphere pairs, ``(T, P)`` m, for ``(T, n)`` joint angles.

        A frame equal to the one before it (a hold, the rest of a braking stop) gets that frame's
        distances without a second forward kinematics pass (the same angles give the same numbers).
        """
        T = q.shape[0]
        if T > 1:
            new = np.empty(T, bool)
            new[0] = True
            np.any(q[1:] != q[:-1], axis=1, out=new[1:])
            if not new.all():
                return self._sphere_distances(q[new])[np.cumsum(new) - 1]
        return self._sphere_distances(q)

    def _sphere_distances(self, q) -> np.ndarray:
        pin, model, data, qf = self._pin, self._model, self._data, self._q_full
        fk = pin.forwardKinematics
        if self._sj_refs_of is not data:
            # References into data.oMi (a vector Pinocchio never resizes): reading one is one
            # Eigen->numpy call, half the cost of indexing oMi first, and this loop is most of Stage 3.
            self._sj_refs, self._sj_refs_of = [data.oMi[j] for j in self._sj_list], data
        refs = self._sj_refs
        H = []
        for t in range(q.shape[0]):
            qf[7:] = q[t]
            fk(model, data, qf)
            H.extend([m.homogeneous for m in refs])
        H = np.array(H).reshape(q.shape[0], len(refs), 4, 4)[:, self._sj_inv]
        c = np.einsum("tsij,sj->tsi", H[..., :3, :3], self._s_off) + H[..., :3, 3]
        diff = c[:, self._pairs[:, 0]] - c[:, self._pairs[:, 1]]
        return np.sqrt((diff * diff).sum(-1))

    def _convex_flags(self, q) -> tuple[np.ndarray, tuple]:
        pin, coal, model, data, qf = self._pin, self._coal, self._model, self._data, self._q_full
        gm, gdata, pairs = self._gm, self._gdata, self._cpairs
        objs = gm.geometryObjects
        T = q.shape[0]
        hit = np.zeros(T, bool)
        frames, names, values, limits = [], [], [], []
        a_idx, b_idx = pairs[:, 0], pairs[:, 1]
        cut = self._gr[a_idx] + self._gr[b_idx] + self._cmargin
        for t in range(T):
            qf[7:] = q[t]
            pin.forwardKinematics(model, data, qf)
            # world bounding-sphere centres of every geometry: a cheap numpy pre-filter
            oMi = data.oMi
            cw = np.array([oMi[j].act(c) for j, c in zip(self._gj, self._gc)])
            dd = cw[a_idx] - cw[b_idx]
            near = np.flatnonzero((dd * dd).sum(1) < cut * cut)
            if not len(near):
                continue
            pin.updateGeometryPlacements(model, data, gm, gdata)
            for k in near:
                i, j = int(pairs[k, 0]), int(pairs[k, 1])
                res = coal.CollisionResult()
                if coal.collide(objs[i].geometry, gdata.oMg[i], objs[j].geometry, gdata.oMg[j], self._req, res):
                    hit[t] = True
                    frames.append(t)
                    names.append(self._pair_names[k])
                    values.append(float(res.distance_lower_bound))
                    limits.append(self._cmargin)
        return hit, ("self_collision", np.array(frames, int), np.array(names), np.array(values), np.array(limits))


@dataclass(frozen=True)
class BatchReport:
    """Result of :meth:`KinematicScreen.check_batch`.

    Attributes:
        ok: ``(N,)`` bool per sequence.
        reasons: ``(N,)`` strings ("" when ok).
        lengths: ``(N,)`` frames per sequence.
        kind_flags: kind -> ``(sum T_i,)`` bool over the concatenated frames.
        joint_limit_violation_rate: JV pooled over all frames (invalid sequences count as violating).
        self_collision_rate: SC pooled over all frames (nan if not checked).
        latency_ms: wall time, ms (``latency_s`` gives seconds).
    """

    ok: np.ndarray
    reasons: tuple
    lengths: np.ndarray
    kind_flags: dict
    joint_limit_violation_rate: float
    self_collision_rate: float
    latency_ms: float

    @property
    def latency_s(self) -> float:
        """Wall time, s (``latency_ms / 1000``)."""
        return self.latency_ms / 1e3
