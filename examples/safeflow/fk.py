"""Differentiable forward kinematics and centre of mass of the G1, read from its URDF.

Written from the URDF rather than taken from a library so that it needs only torch and
runs batched on the CPU inside the guidance loop. ``tests/test_safeflow_fk.py`` checks it
against Pinocchio to 1e-5 m on random poses (float64).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from flowguard.errors import RobotModelError


def g1_urdf_path() -> Path:
    """Path of ``g1_29dof_rev_1_0.urdf`` from example-robot-data (env ``FLOWGUARD_G1_URDF`` wins)."""
    env = os.environ.get("FLOWGUARD_G1_URDF")
    if env:
        return Path(env)
    import sysconfig

    for base in {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}:
        p = Path(base) / "cmeel.prefix/share/example-robot-data/robots/g1_description/urdf/g1_29dof_rev_1_0.urdf"
        if p.exists():
            return p
    raise RobotModelError("G1 URDF not found: install example-robot-data or set FLOWGUARD_G1_URDF")


def _rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _origin(el) -> tuple[np.ndarray, np.ndarray]:
    if el is None:
        return np.eye(3), np.zeros(3)
    xyz = [float(v) for v in el.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in el.get("rpy", "0 0 0").split()]
    return _rpy_matrix(rpy), np.array(xyz)


@dataclass(frozen=True)
class _Tree:
    links: list            # link names, parents before children
    parent: list           # parent link index (-1 for the root)
    joint_index: list      # index into joint_names, or -1 for fixed
    origin_R: np.ndarray   # (L, 3, 3) joint origin rotation in the parent link frame
    origin_t: np.ndarray   # (L, 3)
    axis: np.ndarray       # (L, 3) joint axis in the child frame (zeros for fixed)
    mass: np.ndarray       # (L,) kg
    com: np.ndarray        # (L, 3) link CoM in the link frame, m
    joint_names: list
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray


def parse_urdf(path: Optional[Path] = None) -> _Tree:
    """Read the kinematic tree (revolute and fixed joints) and link inertials of a URDF."""
    root = ET.parse(str(path or g1_urdf_path())).getroot()
    link_el = {l.get("name"): l for l in root.findall("link")}
    joints = [j for j in root.findall("joint") if j.get("type") != "floating"]
    child_of = {j.find("child").get("link"): j for j in joints}
    roots = [n for n in link_el if n not in child_of and n != "world"]
    if len(roots) != 1:
        raise RobotModelError(f"URDF must have one root link below the floating base; got {roots}")
    children: dict = {}
    for j in joints:
        children.setdefault(j.find("parent").get("link"), []).append(j)
    links, parent, jidx, oR, ot, ax, mass, com = [], [], [], [], [], [], [], []
    jnames, lo, up, vel = [], [], [], []

    def add(name, par, joint):
        links.append(name)
        parent.append(par)
        if joint is None:
            R, t, a, ji = np.eye(3), np.zeros(3), np.zeros(3), -1
        else:
            R, t = _origin(joint.find("origin"))
            if joint.get("type") in ("revolute", "continuous"):
                a = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
                ji = len(jnames)
                jnames.append(joint.get("name"))
                lim = joint.find("limit")
                lo.append(float(lim.get("lower", "-inf")))
                up.append(float(lim.get("upper", "inf")))
                vel.append(float(lim.get("velocity", "inf")))
            elif joint.get("type") == "fixed":
                a, ji = np.zeros(3), -1
            else:
                raise RobotModelError(f"unsupported joint type {joint.get('type')!r}")
        oR.append(R)
        ot.append(t)
        ax.append(a)
        jidx.append(ji)
        inert = link_el[name].find("inertial")
        if inert is not None:
            mass.append(float(inert.find("mass").get("value")))
            com.append(_origin(inert.find("origin"))[1])
        else:
            mass.append(0.0)
            com.append(np.zeros(3))
        me = len(links) - 1
        for cj in children.get(name, []):
            add(cj.find("child").get("link"), me, cj)

    add(roots[0], -1, None)
    return _Tree(links, parent, jidx, np.array(oR), np.array(ot), np.array(ax), np.array(mass),
                 np.array(com), jnames, np.array(lo), np.array(up), np.array(vel))


def quat_wxyz_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions, scalar first -> (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


class G1Kinematics(torch.nn.Module):
    """Batched FK of all URDF links and the whole-body CoM, differentiable in every input.

    Args:
        urdf: URDF path (default: the G1 of example-robot-data).
        dtype: torch dtype of the stored constants.
    """

    def __init__(self, urdf: Optional[Path] = None, dtype=torch.float32):
        super().__init__()
        t = parse_urdf(urdf)
        self.tree = t
        self.links = t.links
        self.joint_names = t.joint_names
        self.link_index = {n: i for i, n in enumerate(t.links)}
        for name, arr in (("origin_R", t.origin_R), ("origin_t", t.origin_t), ("axis", t.axis),
                          ("mass", t.mass), ("com_local", t.com)):
            self.register_buffer(name, torch.as_tensor(arr, dtype=dtype))
        self.total_mass = float(t.mass.sum())

    def forward(self, q: torch.Tensor, root_pos: Optional[torch.Tensor] = None,
                root_rot: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Link frames in the world (or pelvis frame when no root pose is given).

        Args:
            q: (..., 29) joint angles, rad, URDF order.
            root_pos: (..., 3) pelvis position, m.
            root_rot: (..., 3, 3) pelvis rotation matrix.

        Returns:
            (R, p): (..., L, 3, 3) link rotations and (..., L, 3) link origins.
        """
        if q.shape[-1] != len(self.joint_names):
            raise RobotModelError(f"q must be (..., {len(self.joint_names)}); got {tuple(q.shape)}")
        batch = q.shape[:-1]
        q = q.reshape(-1, q.shape[-1])
        n = q.shape[0]
        oR, ot, ax = self.origin_R.to(q.dtype), self.origin_t.to(q.dtype), self.axis.to(q.dtype)
        Rs, ps = [None] * len(self.links), [None] * len(self.links)
        eye = torch.eye(3, dtype=q.dtype).expand(n, 3, 3)
        for i, (par, ji) in enumerate(zip(self.tree.parent, self.tree.joint_index)):
            if par < 0:
                Rs[i], ps[i] = eye, torch.zeros(n, 3, dtype=q.dtype)
                continue
            R = Rs[par] @ oR[i]
            p = ps[par] + (Rs[par] @ ot[i].unsqueeze(-1)).squeeze(-1)
            if ji >= 0:
                R = R @ _axis_angle(ax[i], q[:, ji])
            Rs[i], ps[i] = R, p
        R = torch.stack(Rs, 1)
        p = torch.stack(ps, 1)
        if root_rot is not None:
            rr = root_rot.reshape(n, 1, 3, 3)
            R = rr @ R
            p = (rr @ p.unsqueeze(-1)).squeeze(-1)
        if root_pos is not None:
            p = p + root_pos.reshape(n, 1, 3)
        return R.reshape(batch + R.shape[1:]), p.reshape(batch + p.shape[1:])

    def points(self, R: torch.Tensor, p: torch.Tensor, link_idx: torch.Tensor,
               offset: torch.Tensor) -> torch.Tensor:
        """World positions (..., K, 3) of K points ``offset`` (K, 3) fixed on links ``link_idx`` (K,)."""
        Rk = R[..., link_idx, :, :]
        return p[..., link_idx, :] + (Rk @ offset.to(R.dtype).unsqueeze(-1)).squeeze(-1)

    def com(self, R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Whole-body centre of mass (..., 3), m, from link frames of :meth:`forward`."""
        c = p + (R @ self.com_local.to(R.dtype).unsqueeze(-1)).squeeze(-1)
        m = self.mass.to(R.dtype)
        return (c * m.unsqueeze(-1)).sum(-2) / m.sum()


def _axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (N, 3, 3) about a fixed unit ``axis`` (3,) by ``angle`` (N,)."""
    x, y, z = axis.unbind()
    c, s = torch.cos(angle), torch.sin(angle)
    C = 1 - c
    return torch.stack([
        c + x * x * C, x * y * C - z * s, x * z * C + y * s,
        y * x * C + z * s, c + y * y * C, y * z * C - x * s,
        z * x * C - y * s, z * y * C + x * s, c + z * z * C,
    ], -1).reshape(-1, 3, 3)
