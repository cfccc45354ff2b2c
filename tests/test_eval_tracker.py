"""flowguard.eval.tracker: the reset/step/result protocol and the loop that drives it."""

from __future__ import annotations

import numpy as np
import pytest

from eval_fakes import FallingTracker, NotATracker
from flowguard.errors import ConfigError, InputValidationError
from flowguard.eval.tracker import TrackedMotion, Tracker, as_tracker, run_tracker


def _reference(T):
    return {"joint_pos": np.zeros((T, 29)), "root_pos": np.tile([0.0, 0.0, 0.75], (T, 1)),
            "root_quat_wxyz": np.tile([1.0, 0.0, 0.0, 0.0], (T, 1)), "fps": 50.0}


def test_run_tracker_stops_at_the_fall_and_at_the_end():
    assert isinstance(FallingTracker(), Tracker)
    out = run_tracker(FallingTracker(fall_at=7), _reference(20))
    assert out.executed["joint_pos"].shape == (8, 29) and out.executed["root_pos"][7, 2] == 0.2
    out = run_tracker(FallingTracker(fall_at=99), _reference(20))
    assert out.executed["joint_pos"].shape == (20, 29)


def test_a_tracker_that_never_ends_is_an_error():
    class Forever(FallingTracker):
        def step(self):
            return True

    with pytest.raises(InputValidationError, match="did not end"):
        run_tracker(Forever(), _reference(3))


def test_objects_without_the_protocol_are_refused_with_what_is_missing():
    with pytest.raises(ConfigError, match="reset.*step.*result"):
        as_tracker(NotATracker(), "tracker eval_fakes:NotATracker")


def test_tracked_motion_needs_the_motion_keys():
    with pytest.raises(InputValidationError, match="root_quat_wxyz"):
        TrackedMotion({"joint_pos": 0, "root_pos": 0}, _reference(2))
