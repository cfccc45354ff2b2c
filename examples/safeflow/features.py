"""TextOp's DoF-based local incremental per-frame features, and their decoding.

Per frame (56 numbers; 23 joints are modelled, as in the public TextOp code, and the six
wrist joints are zero-filled on output):

=========  ====  ==========================================================
slice      size  meaning
=========  ====  ==========================================================
0:4        4     sin(roll), cos(roll) - 1, sin(pitch), cos(pitch) - 1 (pelvis, ZYX Euler)
4          1     yaw_t - yaw_{t-1}, rad (wrapped)
5:7        2     pelvis xy displacement p_t - p_{t-1} in the heading frame of t-1, m
7          1     pelvis height, m
8:10       2     left / right foot contact (0 or 1)
10:33      23    joint angles, rad
33:56      23    joint-angle deltas q_t - q_{t-1}, rad
=========  ====  ==========================================================

The incremental entries of a clip's first frame copy those of its second frame. The same
rule fills the first history frame at inference, where the frame before it is unknown
(:func:`history_features`), so training and deployment see the same convention.
"""

from __future__ import annotations

import numpy as np
import torch

from .fk import G1Kinematics

FEAT_DIM = 56
WRIST = (19, 20, 21, 26, 27, 28)
MODELED = tuple(j for j in range(29) if j not in WRIST)
INCREMENTAL = np.r_[4:7, 33:56]
CONTACT_HEIGHT = 0.08  # m above the floor for the ankle-roll origin (sole ~0.035 below it)
CONTACT_SPEED = 0.6    # m/s


def quat_to_euler_zyx(q: np.ndarray) -> np.ndarray:
    """(T, 4) wxyz quaternions -> (T, 3) (roll, pitch, yaw), rad, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], -1)


def euler_zyx_to_quat(rpy):
    """(..., 3) (roll, pitch, yaw) -> (..., 4) wxyz; works on numpy arrays and torch tensors."""
    lib = torch if isinstance(rpy, torch.Tensor) else np
    r, p, y = rpy[..., 0] / 2, rpy[..., 1] / 2, rpy[..., 2] / 2
    cr, sr, cp, sp, cy, sy = lib.cos(r), lib.sin(r), lib.cos(p), lib.sin(p), lib.cos(y), lib.sin(y)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    yy = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    return lib.stack([w, x, yy, z], -1)


def euler_zyx_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """(..., 3) (roll, pitch, yaw) -> (..., 3, 3)."""
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    return torch.stack([
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    ], -1).reshape(rpy.shape[:-1] + (3, 3))


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def foot_contacts(kin: G1Kinematics, joint_pos, root_pos, root_quat, fps) -> np.ndarray:
    """(T, 2) left/right contact flags from ankle height and speed (ground-aligned input)."""
    from .fk import quat_wxyz_to_matrix

    with torch.no_grad():
        R, p = kin(torch.tensor(np.asarray(joint_pos), dtype=torch.float32),
                   torch.tensor(np.asarray(root_pos), dtype=torch.float32),
                   quat_wxyz_to_matrix(torch.tensor(np.asarray(root_quat), dtype=torch.float32)))
    feet = p[:, [kin.link_index["left_ankle_roll_link"], kin.link_index["right_ankle_roll_link"]]].numpy()
    vel = np.zeros(feet.shape[:2])
    if len(feet) > 1:
        sp = np.linalg.norm(np.diff(feet, axis=0), axis=-1) * fps
        vel[1:], vel[0] = sp, sp[0]
    return ((feet[..., 2] < CONTACT_HEIGHT) & (vel < CONTACT_SPEED)).astype(np.float32)


def encode(joint_pos, root_pos, root_quat, contacts) -> np.ndarray:
    """Frames -> (T, 56) float32 features (T >= 2; see the module table)."""
    joint_pos, root_pos = np.asarray(joint_pos, float), np.asarray(root_pos, float)
    rpy = quat_to_euler_zyx(np.asarray(root_quat, float))
    T = len(joint_pos)
    f = np.zeros((T, FEAT_DIM))
    f[:, 0], f[:, 1] = np.sin(rpy[:, 0]), np.cos(rpy[:, 0]) - 1
    f[:, 2], f[:, 3] = np.sin(rpy[:, 1]), np.cos(rpy[:, 1]) - 1
    f[1:, 4] = _wrap(np.diff(rpy[:, 2]))
    d = np.diff(root_pos[:, :2], axis=0)
    c, s = np.cos(rpy[:-1, 2]), np.sin(rpy[:-1, 2])
    f[1:, 5], f[1:, 6] = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    f[:, 7] = root_pos[:, 2]
    f[:, 8:10] = contacts
    q = joint_pos[:, MODELED]
    f[:, 10:33] = q
    f[1:, 33:56] = np.diff(q, axis=0)
    f[0, INCREMENTAL] = f[1, INCREMENTAL]
    return f.astype(np.float32)


def decode(feat: torch.Tensor, yaw0: torch.Tensor, xy0: torch.Tensor):
    """Features -> world-frame frames, differentiable.

    Args:
        feat: (B, T, 56) unnormalised features.
        yaw0: (B,) yaw of the frame before the first one, rad.
        xy0: (B, 2) pelvis xy of that frame, m.

    Returns:
        (q, root_pos, rpy): (B, T, 29) joint angles with wrists zero, (B, T, 3) m, (B, T, 3) rad.
    """
    roll = torch.atan2(feat[..., 0], feat[..., 1] + 1)
    pitch = torch.atan2(feat[..., 2], feat[..., 3] + 1)
    yaw = yaw0.unsqueeze(-1) + torch.cumsum(feat[..., 4], -1)
    prev_yaw = torch.cat([yaw0.unsqueeze(-1), yaw[..., :-1]], -1)
    c, s = prev_yaw.cos(), prev_yaw.sin()
    dx = c * feat[..., 5] - s * feat[..., 6]
    dy = s * feat[..., 5] + c * feat[..., 6]
    xy = xy0.unsqueeze(-2) + torch.cumsum(torch.stack([dx, dy], -1), -2)
    root = torch.cat([xy, feat[..., 7:8]], -1)
    q = feat.new_zeros(feat.shape[:-1] + (29,))
    q[..., list(MODELED)] = feat[..., 10:33]
    return q, root, torch.stack([roll, pitch, yaw], -1)


def history_features(kin: G1Kinematics, joint_pos, root_pos, root_quat, fps) -> np.ndarray:
    """(2, 56) features of the two history frames (first frame's increments copied from the second)."""
    return encode(joint_pos, root_pos, root_quat, foot_contacts(kin, joint_pos, root_pos, root_quat, fps))
