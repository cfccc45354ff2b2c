"""A reference segment as a floating-base trajectory: finite differences plus one Pinocchio pass.

Velocities are central differences (second-order one-sided at the ends, so exact for
quadratics) of the root position, the root quaternion and the joint angles; accelerations
are central differences of those velocities. The root twist is expressed in the pelvis
frame, as Pinocchio's free flyer wants it. The CoM acceleration is likewise the difference
of the difference of the CoM positions, ``(c[t+2] - 2 c[t] + c[t-2]) / (2 dt)^2`` inside: the
wider stencil damps the frame-to-frame noise of 30 fps retargeted mocap, which the 3-point
second difference passes straight into the ZMP. The angular-momentum rate is the central
difference of the centroidal angular momentum ``L_G`` (``pinocchio.computeCentroidalMomentum``).
A segment of fewer than 3 frames is judged as a static pose (all rates zero).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowguard.errors import require

from .contacts import FootModel


@dataclass(frozen=True)
class Trajectory:
    """Floating-base state of ``T`` frames (Pinocchio conventions, world z up).

    Attributes:
        dt: frame period, s.
        q: ``(T, nq)`` configurations (quaternion x, y, z, w).
        v: ``(T, nv)`` velocities (root twist in the pelvis frame, then joints).
        a: ``(T, nv)`` accelerations, same frames.
        com: ``(T, 3)`` centre of mass, m.
        com_acc: ``(T, 3)`` CoM acceleration, m/s^2.
        ang_momentum: ``(T, 3)`` centroidal angular momentum ``L_G``, world axes, kg m^2/s.
        ang_momentum_rate: ``(T, 3)`` its rate, N m.
        soles: ``(T, F, P, 3)`` world sole points, m.
        foot_frames: ``(T, F, 4, 4)`` world placement of each foot's joint.
        mass: total mass, kg.
    """

    dt: float
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    com: np.ndarray
    com_acc: np.ndarray
    ang_momentum: np.ndarray
    ang_momentum_rate: np.ndarray
    soles: np.ndarray
    foot_frames: np.ndarray
    mass: float

    @property
    def num_frames(self) -> int:
        return int(self.q.shape[0])


def _rate(x: np.ndarray, dt: float) -> np.ndarray:
    return np.gradient(x, dt, axis=0, edge_order=2) if x.shape[0] >= 3 else np.zeros_like(x)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of ``(T, 4)`` w, x, y, z quaternions."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)


def _rotations(quat_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = quat_wxyz.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def build_trajectory(model, data, feet: FootModel, joint_pos: np.ndarray, root_pos: np.ndarray,
                     root_quat_wxyz: np.ndarray, dt: float) -> Trajectory:
    """Differentiate a segment and run Pinocchio once per frame.

    Args:
        model, data: Pinocchio free-flyer model of the robot and a scratch ``Data``.
        feet: the sole model.
        joint_pos: ``(T, n)`` rad; root_pos: ``(T, 3)`` m; root_quat_wxyz: ``(T, 4)`` unit.
        dt: frame period, s.
    """
    pin = require("pinocchio", "robot")
    T = joint_pos.shape[0]
    quat = root_quat_wxyz / np.linalg.norm(root_quat_wxyz, axis=1, keepdims=True)
    flip = np.cumprod(np.where(np.sum(quat[1:] * quat[:-1], axis=1) < 0, -1.0, 1.0))
    quat = quat.copy()
    quat[1:] *= flip[:, None]  # one hemisphere, so the quaternion derivative is smooth
    R = _rotations(quat)
    conj = quat * np.array([1.0, -1.0, -1.0, -1.0])
    omega_local = 2.0 * _quat_mul(conj, _rate(quat, dt))[:, 1:]
    lin_local = np.einsum("tji,tj->ti", R, _rate(root_pos, dt))
    v = np.concatenate([lin_local, omega_local, _rate(joint_pos, dt)], axis=1)
    a = _rate(v, dt)
    q = np.concatenate([root_pos, quat[:, 1:], quat[:, :1], joint_pos], axis=1)
    com = np.empty((T, 3))
    ang = np.empty((T, 3))
    H = np.empty((T, len(feet.joint_ids), 4, 4))
    oMi = data.oMi
    ccm = pin.computeCentroidalMomentum
    jids = feet.joint_ids
    for t in range(T):
        hg = ccm(model, data, q[t], v[t])  # forward kinematics, CoM and h_G in one call
        com[t] = data.com[0]
        ang[t] = hg.angular
        for k, j in enumerate(jids):
            H[t, k] = oMi[j].homogeneous
    soles = np.einsum("tfij,fpj->tfpi", H[..., :3, :3], feet.centres) + H[:, :, None, :3, 3]
    soles[..., 2] -= feet.radii[None]
    mass = float(pin.computeTotalMass(model))
    return Trajectory(dt, q, v, a, com, _rate(_rate(com, dt), dt), ang, _rate(ang, dt), soles, H, mass)
