"""Torque: floating-base inverse dynamics with contact forces from a wrench-distribution QP.

Per frame, ``pinocchio.rnea(q, v, a)`` gives the generalised force the motion needs; its
first six entries are the wrench an actuator on the pelvis would have to supply, which the
contacts must supply instead. :class:`WrenchDistribution` picks contact-point forces ``f_i``
(world frame) in the linearised friction pyramids that best produce it,

    min_f  || A f - w ||_W^2 + reg ||f||^2   s.t.  f_z >= 0, |f_x|, |f_y| <= mu / sqrt(2) f_z,

with ``A f = [sum f_i; sum (p_i - p_base) x f_i]`` and ``W`` weighting moments by
``1 / (0.1 m)^2`` against forces (proxsuite dense QP; units of body weight). The joint
torques are then ``rnea(q, v, a, f_ext)[6:]`` with the forces applied to the foot joints;
the check compares ``|tau_j| / effort_j`` with ``torque_ratio``. Whatever wrench the QP
cannot produce (``base_residual``) is the balance check's business, not this one's. With one
foot on the floor the QP is still solved (over its sole points): handing that foot the whole
wrench would put the CoP anywhere, and an ankle torque past its effort would then restate the
balance check's verdict rather than the joints'.
"""

from __future__ import annotations

import numpy as np

from flowguard.errors import require

from .contacts import ContactState, FootModel
from .result import CheckResult, summarize
from .thresholds import GRAVITY, DynamicsThresholds
from .trajectory import Trajectory

MOMENT_WEIGHT = 100.0  # 1 / (0.1 m)^2: a 0.1 m lever turns a force error into the same moment error
REGULARISATION = 1e-4  # spreads the load over the contacts when the wrench allows many splits
_WEIGHTS = np.array([1.0, 1.0, 1.0, MOMENT_WEIGHT, MOMENT_WEIGHT, MOMENT_WEIGHT])


def _cross(r: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Row-wise ``r x f`` of ``(n, 3)`` arrays (np.cross costs ~20 us of overhead per call)."""
    return np.stack([r[:, 1] * f[:, 2] - r[:, 2] * f[:, 1], r[:, 2] * f[:, 0] - r[:, 0] * f[:, 2],
                     r[:, 0] * f[:, 1] - r[:, 1] * f[:, 0]], axis=1)


def _moment_map(r: np.ndarray) -> np.ndarray:
    """``(3, 3n)`` matrix mapping stacked forces to ``sum r_i x f_i``."""
    n = len(r)
    S = np.zeros((3, n, 3))
    S[0, :, 1], S[0, :, 2] = -r[:, 2], r[:, 1]
    S[1, :, 0], S[1, :, 2] = r[:, 2], -r[:, 0]
    S[2, :, 0], S[2, :, 1] = -r[:, 1], r[:, 0]
    return S.reshape(3, 3 * n)


class WrenchDistribution:
    """Contact forces that best realise a wrench, one proxsuite QP per contact count (reused).

    Args:
        slope: friction pyramid slope ``mu / sqrt(2)``.
    """

    def __init__(self, slope: float):
        self._proxqp = require("proxsuite", "control").proxqp  # the extra that ships proxsuite
        self.slope = float(slope)
        self._qps: dict = {}

    def _rows(self, n: int) -> np.ndarray:
        s = self.slope
        one = np.array([[0, 0, -1.0], [1, 0, -s], [-1, 0, -s], [0, 1, -s], [0, -1, -s]])
        C = np.zeros((5 * n, 3 * n))
        for i in range(n):
            C[5 * i:5 * i + 5, 3 * i:3 * i + 3] = one
        return C

    def solve(self, points: np.ndarray, origin: np.ndarray, force: np.ndarray, moment: np.ndarray,
              scale: float) -> np.ndarray:
        """Forces ``(n, 3)`` N at ``points (n, 3)`` for the wrench ``force``, ``moment`` (about ``origin``).

        Args:
            scale: force unit of the QP (body weight, N), for conditioning.
        """
        n = len(points)
        if n == 0:
            return np.zeros((0, 3))
        A = np.empty((6, 3 * n))
        A[:3] = np.tile(np.eye(3), n)
        A[3:] = _moment_map(points - origin)
        w = np.concatenate([force, moment]) / scale
        H = A.T @ (_WEIGHTS[:, None] * A)
        H.flat[:: 3 * n + 1] += REGULARISATION
        g = -A.T @ (_WEIGHTS * w)
        qp = self._qps.get(n)
        if qp is None:
            qp = self._proxqp.dense.QP(3 * n, 0, 5 * n)
            qp.settings.eps_abs = 1e-5  # body-weight units: 3 mN on the G1
            qp.settings.verbose = False
            C = self._rows(n)
            qp.init(H, g, None, None, C, np.full(5 * n, -1e20), np.zeros(5 * n))
            self._qps[n] = qp
        else:
            qp.update(H=H, g=g, update_preconditioner=False)  # same rows: keep the scaling, ~2x faster
        qp.solve()
        return np.asarray(qp.results.x).reshape(n, 3) * scale


def check_torque(model, data, feet: FootModel, traj: Trajectory, contacts: ContactState,
                 effort: np.ndarray, th: DynamicsThresholds, qp: WrenchDistribution) -> CheckResult:
    """The ``torque`` check: per-frame value is ``max_j |tau_j| / effort_j``."""
    pin = require("pinocchio", "robot")
    T = traj.num_frames
    n_j = len(effort)
    fext = pin.StdVec_Force()
    for _ in range(model.njoints):
        fext.append(pin.Force.Zero())
    zero = pin.Force.Zero()
    weight = traj.mass * GRAVITY
    tau = np.zeros((T, n_j))
    residual = np.zeros(T)
    P = feet.centres.shape[1]
    for t in range(T):
        q, v, a = traj.q[t], traj.v[t], traj.a[t]
        base = pin.rnea(model, data, q, v, a)[:6]
        touching = np.flatnonzero(contacts.foot_contact[t])
        R_b = pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
        force, moment = R_b @ base[:3], R_b @ base[3:]  # world axes, moment about the pelvis origin
        if len(touching):
            mask = contacts.point_contact[t]
            pts = traj.soles[t][mask]
            f = qp.solve(pts, q[:3], force, moment, weight)
            foot_of = np.repeat(np.arange(len(feet.joint_ids)), P).reshape(-1, P)[mask]
            for k in touching:
                sel = foot_of == k
                Hj = traj.foot_frames[t, k]
                Rj, oj = Hj[:3, :3], Hj[:3, 3]
                f_loc = f[sel] @ Rj  # R_j^T f_i, row-wise
                r_loc = (pts[sel] - oj) @ Rj
                fext[feet.joint_ids[k]] = pin.Force(f_loc.sum(0), _cross(r_loc, f_loc).sum(0))
        full = pin.rnea(model, data, q, v, a, fext)
        for j in feet.joint_ids:
            fext[j] = zero
        tau[t] = full[6:]
        residual[t] = float(np.linalg.norm(full[:6]))
    ratio_all = np.abs(tau) / effort
    ratio = ratio_all.max(axis=1)
    flags = ratio > th.torque_ratio
    worst = ratio_all.argmax(axis=1)
    return CheckResult("torque", flags, ratio, "torque_ratio", th.torque_ratio,
                       summarize("torque", flags, f"|tau| above {th.torque_ratio:g} x effort"),
                       np.where(flags, ratio - th.torque_ratio, 0.0),
                       {"base_residual_N": residual, "worst_joint": worst.astype(float), "tau": tau})
