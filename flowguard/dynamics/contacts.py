"""The feet as sole points, and which of them touch the floor in each frame.

A foot is modelled by the contact spheres of its URDF link (the G1 has four 5 mm spheres
under each ``*_ankle_roll_link``, at the sole's corners); a sole point is the lowest point
of a sphere. A foot is in contact when its lowest sole point is within ``contact_height`` of the floor
and its sole centre moves horizontally slower than ``contact_speed``; all its sole points
then support (the foot is taken as laid flat).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowguard.errors import RobotModelError, require
from flowguard.robot import RobotSpec, collision_geometry

from .thresholds import DynamicsThresholds

#: Foot links of the Unitree G1 (29 DoF).
G1_FOOT_LINKS = ("left_ankle_roll_link", "right_ankle_roll_link")


@dataclass(frozen=True, eq=False)
class FootModel:
    """Sole points of each foot in its Pinocchio joint frame.

    Attributes:
        links: foot link names, ``(F,)``.
        joint_ids: Pinocchio joint that carries each foot, ``(F,)``.
        centres: sphere centres in the joint frame, ``(F, P, 3)`` m.
        radii: sphere radii, ``(F, P)`` m (a sole point is ``centre - radius * z_world``).
    """

    links: tuple
    joint_ids: tuple
    centres: np.ndarray
    radii: np.ndarray

    @classmethod
    def from_spec(cls, spec: RobotSpec, links=G1_FOOT_LINKS) -> "FootModel":
        """Read the sphere collision geometry of ``links`` from the spec's URDF (cached on the spec).

        Raises:
            RobotModelError: a link has no sphere geometry, or the feet differ in point count.
        """
        key = ("foot_model", tuple(links))
        if key in spec._cache:
            return spec._cache[key]
        model = spec.model()
        gm = collision_geometry(model, spec.resolved_urdf())
        centres, radii, joints = [], [], []
        for link in links:
            pts, rad, jid = [], [], None
            for g in gm.geometryObjects:
                if model.frames[g.parentFrame].name != link or not hasattr(g.geometry, "radius"):
                    continue
                if type(g.geometry).__name__ != "Sphere":
                    continue
                pts.append(np.asarray(g.placement.translation, float))
                rad.append(float(g.geometry.radius))
                jid = int(g.parentJoint)
            if not pts:
                raise RobotModelError(f"foot link {link!r} has no sphere collision geometry in "
                                      f"{spec.resolved_urdf().name}; the dynamic checks need sole spheres")
            centres.append(pts)
            radii.append(rad)
            joints.append(jid)
        if len({len(p) for p in centres}) != 1:
            raise RobotModelError(f"feet {links} have different numbers of sole spheres")
        out = cls(tuple(links), tuple(joints), np.array(centres), np.array(radii))
        spec._cache[key] = out
        return out


@dataclass(frozen=True)
class ContactState:
    """Per-frame contact information of ``T`` frames, ``F`` feet, ``P`` sole points each.

    Attributes:
        foot_height: lowest sole point of each foot above the floor, ``(T, F)`` m.
        foot_speed: horizontal speed of each foot's sole centre, ``(T, F)`` m/s.
        foot_contact: foot has at least one contact point, ``(T, F)``.
        point_contact: sole point in contact, ``(T, F, P)``.
    """

    foot_height: np.ndarray
    foot_speed: np.ndarray
    foot_contact: np.ndarray
    point_contact: np.ndarray

    @property
    def airborne(self) -> np.ndarray:
        """``(T,)`` True where no sole point is in contact."""
        return ~self.foot_contact.any(axis=1)


def horizontal_speed(points: np.ndarray, dt: float) -> np.ndarray:
    """Horizontal speed of trajectories ``(T, ..., 3)`` m -> ``(T, ...)`` m/s (central differences)."""
    if points.shape[0] < 2:
        return np.zeros(points.shape[:-1])
    vel = np.gradient(points[..., :2], dt, axis=0)
    return np.sqrt((vel * vel).sum(-1))


def infer_contacts(soles: np.ndarray, dt: float, th: DynamicsThresholds) -> ContactState:
    """Contacts from sole-point heights and foot speeds.

    Args:
        soles: world sole points, ``(T, F, P, 3)`` m.
        dt: frame period, s.
        th: thresholds (``floor_height``, ``contact_height``, ``contact_speed``).
    """
    height = soles[..., 2] - th.floor_height  # (T, F, P)
    speed = horizontal_speed(soles.mean(axis=2), dt)  # (T, F)
    foot = (height.min(axis=2) < th.contact_height) & (speed < th.contact_speed)
    # A contact foot supports with its whole sole: retargeted clips tilt standing feet by
    # 5-15 deg (the heel 2-4 cm up), and a tracker lays such a foot flat (examples/tracker).
    point = np.broadcast_to(foot[..., None], height.shape)
    return ContactState(height.min(axis=2), speed, foot, point)


def lowest_sole_heights(spec: RobotSpec, joint_pos: np.ndarray, root_pos: np.ndarray, root_quat_wxyz: np.ndarray,
                        feet: FootModel | None = None) -> np.ndarray:
    """``(T,)`` lowest sole point of any foot per frame, m (forward kinematics only)."""
    pin = require("pinocchio", "robot")
    feet = feet or FootModel.from_spec(spec)
    model = spec.model()
    data = model.createData()
    out = np.empty(len(joint_pos))
    for t in range(len(joint_pos)):
        pin.forwardKinematics(model, data, spec.full_configuration(joint_pos[t], root_pos[t], root_quat_wxyz[t]))
        low = np.inf
        for k, j in enumerate(feet.joint_ids):
            M = data.oMi[j]
            z = feet.centres[k] @ M.rotation[2] + M.translation[2] - feet.radii[k]
            low = min(low, float(z.min()))
        out[t] = low
    return out


def ground_offset(spec: RobotSpec, joint_pos: np.ndarray, root_pos: np.ndarray, root_quat_wxyz: np.ndarray,
                  percentile: float = 5.0) -> float:
    """Height of the floor a clip stands on, m: the ``percentile``-th percentile of its lowest sole point.

    ``../shared/motions/README.md``: ``asap_`` clips stand ~5 cm above z = 0; subtracting this from
    ``root_pos[:, 2]`` puts the feet on the floor. A percentile, not the minimum, so a few
    frames dipping below the floor do not lift the whole clip (as ``examples.tracker`` aligns).
    """
    return float(np.percentile(lowest_sole_heights(spec, joint_pos, root_pos, root_quat_wxyz), percentile))
