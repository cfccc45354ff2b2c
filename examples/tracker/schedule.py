"""Flight phases of a reference, with hysteresis, and the SE(2) re-anchoring after a landing.

Retargeted jumps (asap_jump_degree, asap_jump_forward, asap_CR7) leave the floor with both
feet for 0.3-0.7 s, often turning 30-260 deg in the air. The v3 schedule had no flight phase:
with no reference foot in contact it kept the robot's touching feet as stance while every
target (CoM 35-45 cm up, pelvis yaw turning, legs tucked) followed the airborne reference;
the QP twisted and pushed a robot whose feet were held on the floor, the centroidal angular
momentum grew to 10-15 N m s and it fell sideways at landing (diagnosis in the README).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FlightSchedule:
    """Reference flight detection with hysteresis on the per-frame reference contacts.

    A flight starts once no reference foot has been in contact for ``enter_frames``
    consecutive frames and ends once some foot has been in contact for ``leave_frames``
    consecutive frames, so one noisy frame neither starts nor ends a flight. A flight starts
    from sole *heights* only (both feet above the contact height): the tracker's stance
    flags (low and slow) also drop on reference foot skate (a standing foot sliding
    > 0.5 m/s), which made 3-frame "flights" in asap_single_foot_balance_level4 and broke it.
    It ends on the stance flags (a foot low and slow again): ending on heights alone let the
    landing re-anchor on a foot still sliding in, which broke asap_single_foot_jump_level2
    and asap_CR7_level2.

    An airborne phase longer than ``max_frames`` is no ballistic flight (a 1 s flight rises
    1.2 m) but a motion resting on something other than the feet (holosoma_crawl_slope
    crawls on knees and hands): the flight is dropped (``in_flight`` False, no landing event)
    until a foot is back on the floor.

    Attributes:
        enter_frames: frames without any reference contact that start a flight (>= 1).
        leave_frames: frames with a reference contact that end it (>= 1).
        max_frames: longest flight, frames (50 fps).
    """

    enter_frames: int = 2
    leave_frames: int = 2
    max_frames: int = 50

    def __post_init__(self):
        if self.enter_frames < 1 or self.leave_frames < 1 or self.max_frames < 1:
            raise ValueError(f"enter_frames, leave_frames and max_frames must be >= 1; got "
                             f"{self.enter_frames}, {self.leave_frames}, {self.max_frames}")
        self.reset()

    def reset(self) -> None:
        self.in_flight = False
        self._run = 0
        self._length = 0
        self._expired = False

    def update(self, ref_contact, airborne=None) -> tuple[bool, bool]:
        """Advance one frame.

        Args:
            ref_contact: (2,) the reference's stance flags (foot low *and* slow); a flight
                ends once one of them has held for ``leave_frames``.
            airborne: (2,) both feet clearly off the floor (sole height only); a flight
                starts once both have been for ``enter_frames``. None: ``~ref_contact``.

        Returns:
            ``(in_flight, landed)``: whether this frame is in a flight phase, and whether
            a flight ended on this frame.
        """
        touching = bool(np.any(ref_contact))
        up = (not touching) if airborne is None else bool(np.all(airborne))
        if self._expired:
            if touching:
                self._expired, self._run = False, 0
            else:
                return False, False
        if self.in_flight:
            self._run = self._run + 1 if touching else 0
            self._length += 1
            if self._run >= self.leave_frames:
                self.in_flight, self._run = False, 0
                return False, True
            if self._length > self.max_frames:
                self.in_flight, self._run, self._expired = False, 0, True
                return False, False
            return True, False
        self._run = self._run + 1 if up else 0
        if self._run >= self.enter_frames:
            self.in_flight, self._run, self._length = True, 0, 0
        return self.in_flight, False


def flight_mask(ref_contact: np.ndarray, enter_frames: int = 2, leave_frames: int = 2, max_frames: int = 50) -> np.ndarray:
    """(T,) bool flight phase of a whole (T, 2) contact sequence (offline :class:`FlightSchedule`)."""
    s = FlightSchedule(enter_frames, leave_frames, max_frames)
    return np.array([s.update(c)[0] for c in np.asarray(ref_contact, bool)], dtype=bool)


def yaw_of(R: np.ndarray) -> float:
    """Heading (rad) of a rotation matrix (3, 3): the angle of its x axis in the floor plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def mean_yaw(yaws) -> float:
    """Circular mean of headings (rad)."""
    y = np.asarray(yaws, dtype=float)
    return float(np.arctan2(np.sin(y).mean(), np.cos(y).mean()))


def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return float(np.arctan2(np.sin(a), np.cos(a)))


def rotate_frame_z(qpos: np.ndarray, psi: float) -> np.ndarray:
    """Rotate a MuJoCo-order (36,) frame (root_pos, root_quat_wxyz, joints) by ``psi`` rad about world z.

    The root position rotates about the world origin; the xy offset of the tracker then
    moves the rotated reference onto the robot's feet.
    """
    out = np.array(qpos, dtype=np.float64).copy()
    c, s = np.cos(psi), np.sin(psi)
    x, y = out[0], out[1]
    out[0], out[1] = c * x - s * y, s * x + c * y
    # q_z(psi) * q, wxyz.
    hw, hz = np.cos(psi / 2), np.sin(psi / 2)
    w, qx, qy, qz = out[3:7]
    out[3:7] = [hw * w - hz * qz, hw * qx - hz * qy, hw * qy + hz * qx, hw * qz + hz * w]
    return out
