"""EXAMPLE test (examples/tracker): a synthetic jump with a quarter turn in the air.

The reference stands, jumps 20 cm (both feet off the floor for 16 frames) turning 90 deg,
and lands. The tracker must flag the flight frames (with the schedule's debounce), keep
the robot standing on its takeoff stance, and re-anchor the reference's heading on the
robot's feet at landing instead of twisting the planted robot by 90 deg.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("pinocchio")
pytest.importorskip("proxsuite")

from examples.tracker import reference as R  # noqa: E402
from examples.tracker.schedule import rotate_frame_z, wrap  # noqa: E402
from examples.tracker.tracker import Tracker  # noqa: E402

TAKEOFF, LANDING, END = 15, 31, 60  # frames: airborne on [TAKEOFF, LANDING)
TURN = np.pi / 2


def _jump_reference() -> list[np.ndarray]:
    ref = R.nominal_reference(END / 50.0)
    frames = []
    for t in range(END):
        f = np.concatenate([ref["root_pos"][t], ref["root_quat_wxyz"][t], ref["joint_pos"][t]])
        if TAKEOFF <= t < LANDING:
            f[2] += 0.2
        turn = TURN * np.clip((t - TAKEOFF) / (LANDING - TAKEOFF), 0.0, 1.0)
        frames.append(rotate_frame_z(f, turn))
    return frames


def _heading(qpos) -> float:
    w, x, y, z = qpos[3:7]
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def test_flight_is_held_and_the_landing_re_anchors_the_heading():
    frames = _jump_reference()
    tr = Tracker()
    tr.reset(frames[0])
    states = [tr.step(f) for f in frames]
    flight = np.array([s.flight for s in states])
    # debounce: the second airborne frame starts the flight; it ends on the second stance
    # frame (foot low and slow), and the first landed frame is not one (the feet drop 20 cm
    # in one frame: 10 m/s), so the flight ends at LANDING + 1
    expected = np.zeros(END, bool)
    expected[TAKEOFF + 1: LANDING + 2] = True
    np.testing.assert_array_equal(flight, expected)
    assert not any(s.fallen for s in states)
    assert all(s.contact.all() for s in states)  # the robot never left the floor
    assert sum(s.qp_failures for s in states) == 0 and max(s.saturation for s in states) == 0.0
    # the reference landed turned by 90 deg; the robot did not turn, so the heading offset is -90 deg
    assert wrap(tr.yaw_offset + TURN) == pytest.approx(0.0, abs=np.radians(5))
    assert abs(wrap(_heading(states[-1].q))) < np.radians(10)


def test_without_the_flight_hold_nothing_is_flagged():
    frames = _jump_reference()[: LANDING + 3]
    tr = Tracker(flight_hold=False)
    tr.reset(frames[0])
    states = [tr.step(f) for f in frames]
    assert not any(s.flight for s in states) and tr.yaw_offset == 0.0


def test_a_reference_pivoting_on_its_standing_feet_is_turned_back():
    # The whole standing reference turns 90 deg about the origin in 0.6 s, feet on the floor:
    # a flat robot foot cannot pivot, so pivot_cancel turns the reference back by its stance
    # feet's own turn, and the robot's heading stays put.
    ref = R.nominal_reference(1.0)
    frames = []
    for t in range(50):
        f = np.concatenate([ref["root_pos"][t], ref["root_quat_wxyz"][t], ref["joint_pos"][t]])
        frames.append(rotate_frame_z(f, TURN * min(1.0, max(0.0, (t - 10) / 30))))
    tr = Tracker(pivot_cancel=True)
    tr.reset(frames[0])
    states = [tr.step(f) for f in frames]
    assert not any(s.fallen for s in states)
    assert wrap(tr.yaw_offset + TURN) == pytest.approx(0.0, abs=np.radians(5))
    assert abs(wrap(_heading(states[-1].q))) < np.radians(10)
