"""EXAMPLE test (examples/tracker/schedule.py): flight phases with hysteresis, heading helpers, held-out list."""

from __future__ import annotations

import numpy as np
import pytest

from examples.tracker.heldout import HELD_OUT_PER_KIND, choose, held_out, kind_of
from examples.tracker.schedule import FlightSchedule, flight_mask, mean_yaw, rotate_frame_z, wrap, yaw_of


def _contacts(pattern: str) -> np.ndarray:
    """'B' both feet, 'L'/'R' one foot, '-' none -> (T, 2) bool."""
    table = {"B": (1, 1), "L": (1, 0), "R": (0, 1), "-": (0, 0)}
    return np.array([table[c] for c in pattern], dtype=bool)


def test_flight_starts_and_ends_after_the_debounce():
    # A synthetic jump: stand, take off from the left foot, 6 frames in the air, land.
    c = _contacts("BBBL------BBBB")
    got = flight_mask(c, enter_frames=2, leave_frames=2)
    # the second airborne frame starts the flight; the second landed frame ends it
    assert got.tolist() == [False] * 5 + [True] * 6 + [False] * 3


def test_one_noisy_frame_neither_starts_nor_ends_a_flight():
    assert not flight_mask(_contacts("BB-BB-BB")).any()
    got = flight_mask(_contacts("BB----R----BBB"))
    # the single touch inside the flight does not end it
    assert got[3:12].all() and not got[12:].any()


def test_landed_is_reported_once_per_flight():
    s = FlightSchedule(1, 1)
    events = [s.update(c) for c in _contacts("B--B--B")]
    assert [landed for _, landed in events] == [False, False, False, True, False, False, True]
    assert [f for f, _ in events] == [False, True, True, False, True, True, False]


def test_schedule_rejects_zero_debounce():
    with pytest.raises(ValueError):
        FlightSchedule(0, 2)


def test_rotate_frame_z_turns_root_and_heading():
    import pinocchio as pin

    rng = np.random.default_rng(3)
    q = np.concatenate([rng.normal(size=3), pin.Quaternion(pin.exp3(rng.normal(size=3))).coeffs()[[3, 0, 1, 2]], rng.normal(size=29)])
    psi = 2.4
    out = rotate_frame_z(q, psi)
    Rz = pin.rpy.rpyToMatrix(0.0, 0.0, psi)
    np.testing.assert_allclose(out[:3], Rz @ q[:3], atol=1e-12)
    w, x, y, z = q[3:7]
    R = pin.Quaternion(w, x, y, z).toRotationMatrix()
    w2, x2, y2, z2 = out[3:7]
    np.testing.assert_allclose(pin.Quaternion(w2, x2, y2, z2).toRotationMatrix(), Rz @ R, atol=1e-12)
    np.testing.assert_array_equal(out[7:], q[7:])
    assert wrap(yaw_of(Rz @ R) - yaw_of(R) - psi) == pytest.approx(0.0, abs=1e-9)


def test_mean_yaw_is_circular():
    # the arithmetic mean of these two headings is 0, the circular one is pi
    assert wrap(mean_yaw([np.pi - 0.1, -np.pi + 0.1]) - np.pi) == pytest.approx(0.0, abs=1e-9)
    assert mean_yaw([0.2, 0.4]) == pytest.approx(0.3)
    assert wrap(3 * np.pi) == pytest.approx(np.pi)


def test_held_out_list_follows_its_rule():
    names = ["asap_jump_a", "asap_jump_b", "asap_jump_c", "asap_jump_d", "x_kick_1", "x_kick_2", "x_kick_3",
             "walk_1", "walk_2", "walk_3", "dance_1", "dance_2", "dance_3", "dance_4"]
    got = choose(names)
    assert len(got) == sum(HELD_OUT_PER_KIND.values())
    for kind, k in HELD_OUT_PER_KIND.items():
        assert sum(kind_of(n) == kind for n in got) == k
    assert choose(list(reversed(names))) == got  # by hash, not by order
    committed = held_out()
    assert len(committed) == sum(HELD_OUT_PER_KIND.values())
    assert not any(n.startswith("#") for n in committed)


def test_an_airborne_phase_longer_than_a_ballistic_flight_is_dropped():
    # 10 frames airborne with max_frames 5: the flight starts, expires, and no landing is reported
    s = FlightSchedule(2, 2, max_frames=5)
    events = [s.update(c) for c in _contacts("BB" + "-" * 10 + "BBBB" + "--" + "-" * 3 + "BB")]
    flights = [f for f, _ in events]
    assert flights[3:9] == [True] * 6 and not any(flights[9:12])
    assert not any(landed for _, landed in events[:16])
    # after the feet are back the schedule detects the next (short) flight again
    assert any(flights[16:]) and events[-1][1]
