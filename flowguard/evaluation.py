"""Tracking metrics of a closed-loop rollout (the paper's Sec. IV-B, Table II), for any robot.

* **Succ**: the pelvis (base) stays above 0.3 m for the whole clip.
* **fall frame**: the first frame whose pelvis height is below 0.3 m.
* **E_mpjpe** (mm): mean over valid frames and bodies of the distance between the
  executed and reference body positions, from Pinocchio forward kinematics of
  the robot's URDF (:meth:`RobotSpec.model`). Convention: *root-relative* (each frame's pelvis position is
  subtracted from every body before comparing, orientation kept), the ``mpjpe``
  of PHC / TextOp-style trackers; their global ``g_mpjpe`` is ``e_gmpjpe_mm``.
  A pure pelvis translation offset therefore gives E_mpjpe = 0 and
  E_gmpjpe = |offset|.
* **E_dof** (deg): mean absolute joint-angle error over the robot's joints except
  those matching :data:`E_DOF_EXCLUDE` (the paper leaves the wrists out: retargeted
  clips carry no wrist motion; on the G1 that is 23 of 29 joints).
* **torque saturation rate**: fraction of (sample, joint) torque commands at the
  effort limit.
* **JV**: fraction of reference frames with any joint outside the URDF limits.

Every function takes the robot as ``spec`` (a :class:`~flowguard.RobotSpec`); the
default is the shipped G1 (``flowguard.robots.get_robot("g1")``).

Every error is computed over *valid frames before failure*: frames
``[0, fall_frame)`` of the executed motion (all frames on success), the paper's
common-prefix convention. With no valid frame the errors are NaN.

Bodies: the root and the child link of each joint (``n_joints + 1`` bodies), in
Pinocchio joint order.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping, Optional, Sequence

import numpy as np

from .errors import InputValidationError, require

if TYPE_CHECKING:
    from .robot import RobotSpec

FALL_HEIGHT = 0.3  # m
#: Joint-name patterns (fnmatch) left out of E_dof by default: the paper's convention.
E_DOF_EXCLUDE = ("*wrist*",)


def _robot(spec: "RobotSpec | None") -> "RobotSpec":
    if spec is not None:
        return spec
    from .robots import get_robot

    return get_robot("g1")


def e_dof_joints(spec: "RobotSpec | None" = None, exclude: Sequence[str] = E_DOF_EXCLUDE) -> tuple[int, ...]:
    """Indices of the joints E_dof averages over: every joint whose name matches no pattern of ``exclude``."""
    names = _robot(spec).joint_names
    return tuple(i for i, n in enumerate(names) if not any(fnmatch.fnmatchcase(n, p) for p in exclude))


@dataclass(frozen=True)
class TrackingMetrics:
    """Metrics of one tracked motion.

    Attributes:
        success: pelvis above 0.3 m on every executed frame and the whole reference executed.
        fall_frame: first frame below 0.3 m, or None.
        frames: reference length (frames).
        valid_frames: frames the errors are averaged over.
        e_mpjpe_mm: root-relative MPJPE, mm.
        e_gmpjpe_mm: global MPJPE, mm.
        e_dof_deg: mean absolute error over :func:`e_dof_joints`, deg.
        torque_saturation_rate: fraction in [0, 1], NaN if no torques given.
    """

    success: bool
    fall_frame: Optional[int]
    frames: int
    valid_frames: int
    e_mpjpe_mm: float
    e_gmpjpe_mm: float
    e_dof_deg: float
    torque_saturation_rate: float

    def as_dict(self) -> dict:
        """JSON-ready dict (NaN kept as float)."""
        return dict(self.__dict__)


def _as_motion(m: Mapping, name: str, n_joints: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        jp = np.asarray(m["joint_pos"], dtype=np.float64)
        rp = np.asarray(m["root_pos"], dtype=np.float64)
        rq = np.asarray(m["root_quat_wxyz"], dtype=np.float64)
    except KeyError as e:
        raise InputValidationError(f"{name} is missing {e}; need joint_pos, root_pos, root_quat_wxyz") from e
    T = jp.shape[0] if jp.ndim == 2 else -1
    if jp.ndim != 2 or jp.shape[1] != n_joints or rp.shape != (T, 3) or rq.shape != (T, 4):
        raise InputValidationError(
            f"{name} must hold joint_pos (T, {n_joints}), root_pos (T, 3), root_quat_wxyz (T, 4); "
            f"got {jp.shape}, {rp.shape}, {rq.shape}"
        )
    if not (np.isfinite(jp).all() and np.isfinite(rp).all() and np.isfinite(rq).all()):
        raise InputValidationError(f"{name} holds NaN/inf")
    return jp, rp, rq


def body_positions(joint_pos: np.ndarray, root_pos: np.ndarray, root_quat_wxyz: np.ndarray,
                   spec: "RobotSpec | None" = None) -> np.ndarray:
    """World positions of the root and every joint's child body by forward kinematics.

    Args:
        joint_pos: (T, n) rad. root_pos: (T, 3) m. root_quat_wxyz: (T, 4).
        spec: the robot (default: the G1).

    Returns:
        (T, n + 1, 3) m: root first, then each joint's child link.
    """
    pin = require("pinocchio", "robot")
    spec = _robot(spec)
    jp, rp, rq = _as_motion({"joint_pos": joint_pos, "root_pos": root_pos, "root_quat_wxyz": root_quat_wxyz},
                            "motion", spec.n_joints)
    model = spec.model()
    data = model.createData()
    out = np.empty((jp.shape[0], model.njoints - 1, 3))
    quat = rq / np.linalg.norm(rq, axis=1, keepdims=True)
    for t in range(jp.shape[0]):
        w, x, y, z = quat[t]
        q = np.concatenate([rp[t], [x, y, z, w], jp[t]])
        pin.forwardKinematics(model, data, q)
        for j in range(1, model.njoints):
            out[t, j - 1] = data.oMi[j].translation
    return out


def fall_frame(root_height: np.ndarray, threshold: float = FALL_HEIGHT) -> Optional[int]:
    """First frame whose pelvis height (m) is below ``threshold``, or None."""
    h = np.asarray(root_height, dtype=np.float64).reshape(-1)
    bad = ~np.isfinite(h) | (h < threshold)
    return int(np.argmax(bad)) if bad.any() else None


def mpjpe_mm(exec_pos: np.ndarray, ref_pos: np.ndarray, root_relative: bool = True) -> float:
    """Mean per-body position error, mm, of (T, B, 3) arrays (body 0 is the root)."""
    a, b = np.asarray(exec_pos, dtype=np.float64), np.asarray(ref_pos, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3:
        raise InputValidationError(f"body positions must be equal (T, B, 3) arrays; got {a.shape} and {b.shape}")
    if a.shape[0] == 0:
        return float("nan")
    if root_relative:
        a = a - a[:, :1]
        b = b - b[:, :1]
    return float(1000.0 * np.linalg.norm(a - b, axis=2).mean())


def e_dof_deg(exec_joint_pos: np.ndarray, ref_joint_pos: np.ndarray, joints: Optional[Sequence[int]] = None) -> float:
    """Mean absolute joint error over ``joints`` (default: :func:`e_dof_joints` of the G1), deg."""
    a, b = np.asarray(exec_joint_pos, dtype=np.float64), np.asarray(ref_joint_pos, dtype=np.float64)
    if joints is None:
        joints = e_dof_joints()
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] <= max(joints, default=-1):
        raise InputValidationError(f"joint_pos must be equal (T, J) arrays covering joints {tuple(joints)}; "
                                   f"got {a.shape} and {b.shape}")
    if a.shape[0] == 0:
        return float("nan")
    return float(np.degrees(np.abs(a[:, list(joints)] - b[:, list(joints)]).mean()))


def torque_saturation_rate(torques: np.ndarray, limits: np.ndarray, rtol: float = 1e-6) -> float:
    """Fraction of (sample, joint) torque commands with ``|tau| >= limit``.

    Args:
        torques: (N, 29) commanded torques before clipping, N m.
        limits: (29,) effort limits, N m.
    """
    tau = np.asarray(torques, dtype=np.float64)
    lim = np.asarray(limits, dtype=np.float64)
    if tau.ndim != 2 or lim.shape != (tau.shape[1],):
        raise InputValidationError(f"torques must be (N, J) and limits (J,); got {tau.shape}, {lim.shape}")
    if tau.shape[0] == 0:
        return float("nan")
    return float(np.mean(np.abs(tau) >= lim * (1 - rtol)))


def joint_limit_violation_rate(joint_pos: np.ndarray, lower=None, upper=None,
                               spec: "RobotSpec | None" = None) -> float:
    """JV: fraction of frames with any joint outside ``[lower, upper]`` (the URDF limits of ``spec`` by default)."""
    jp = np.asarray(joint_pos, dtype=np.float64)
    n = _robot(spec).n_joints if lower is None or upper is None else np.shape(lower)[0]
    if jp.ndim != 2 or jp.shape[1] != n or jp.shape[0] == 0 or not np.isfinite(jp).all():
        raise InputValidationError(f"joint_pos must be finite (T>=1, {n}); got {jp.shape}")
    if lower is None or upper is None:
        model = _robot(spec).model()
        lower = model.lowerPositionLimit[7:] if lower is None else lower
        upper = model.upperPositionLimit[7:] if upper is None else upper
    viol = (jp < np.asarray(lower)) | (jp > np.asarray(upper))
    return float(viol.any(axis=1).mean())


def tracking_metrics(
    executed: Mapping,
    reference: Mapping,
    saturation: Optional[np.ndarray] = None,
    threshold: float = FALL_HEIGHT,
    *,
    spec: "RobotSpec | None" = None,
    e_dof_exclude: Sequence[str] = E_DOF_EXCLUDE,
) -> TrackingMetrics:
    """All tracking metrics of one rollout.

    Args:
        executed: joint_pos/root_pos/root_quat_wxyz of the executed frames, (T_e, ...);
            ``T_e`` may be shorter than the reference when the rollout stopped at a fall.
        reference: the same keys, (T, ...), frame-aligned with ``executed``.
        saturation: (T_e,) per-frame fraction of torque samples at the limit, or
            (T_e, n) booleans; optional.
        threshold: fall height, m.
        spec: the robot (default: the G1).
        e_dof_exclude: joint-name patterns left out of E_dof.

    Returns:
        :class:`TrackingMetrics` over the valid frames before failure.
    """
    spec = _robot(spec)
    ej, er, eq = _as_motion(executed, "executed", spec.n_joints)
    rj, rr, rq = _as_motion(reference, "reference", spec.n_joints)
    T, Te = rj.shape[0], ej.shape[0]
    if Te > T:
        raise InputValidationError(f"executed has {Te} frames, more than the reference's {T}")
    ff = fall_frame(er[:, 2], threshold)
    success = ff is None and Te == T
    n_valid = ff if ff is not None else Te
    if n_valid > 0:
        pe = body_positions(ej[:n_valid], er[:n_valid], eq[:n_valid], spec)
        pr = body_positions(rj[:n_valid], rr[:n_valid], rq[:n_valid], spec)
        mp, gmp = mpjpe_mm(pe, pr, True), mpjpe_mm(pe, pr, False)
        ed = e_dof_deg(ej[:n_valid], rj[:n_valid], e_dof_joints(spec, e_dof_exclude))
    else:
        mp = gmp = ed = float("nan")
    sat = float("nan")
    if saturation is not None:
        s = np.asarray(saturation, dtype=np.float64)
        if s.shape[0] != Te:
            raise InputValidationError(f"saturation must have {Te} rows (executed frames); got {s.shape}")
        sat = float(s[:n_valid].mean()) if n_valid > 0 else float("nan")
    return TrackingMetrics(
        success=bool(success), fall_frame=ff, frames=int(T), valid_frames=int(n_valid),
        e_mpjpe_mm=mp, e_gmpjpe_mm=gmp, e_dof_deg=ed, torque_saturation_rate=sat,
    )
