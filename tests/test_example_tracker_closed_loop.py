"""EXAMPLE test (examples/tracker/closed_loop.py): the harness's MujocoTracker runs exactly what track() runs.

track() itself repeats only to ~3e-13 rad from run to run (the QP solver's floating-point order),
so "exactly" means to 1e-9 here.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("pinocchio")
pytest.importorskip("proxsuite")

from examples.tracker import reference as R  # noqa: E402
from examples.tracker.closed_loop import MujocoTracker  # noqa: E402
from examples.tracker.tracker import track  # noqa: E402
from flowguard.eval.tracker import Tracker, run_tracker  # noqa: E402
from flowguard.evaluation import tracking_metrics  # noqa: E402

MOTIONS = Path(os.environ.get("FLOWGUARD_MOTIONS", Path(__file__).resolve().parents[1].parent / "shared" / "motions"))


def _squat():
    clip = MOTIONS / "asap_squat_level1.npz"
    if not clip.is_file():
        pytest.skip(f"real clips not found at {MOTIONS} (set FLOWGUARD_MOTIONS)")
    ref = R.load_clip(clip)
    n = int(round(0.5 * ref["fps"]))  # the first half second
    return {**ref, **{k: ref[k][:n] for k in ("joint_pos", "root_pos", "root_quat_wxyz")}}


def test_mujoco_tracker_equals_track_frame_for_frame():
    ref = _squat()
    expected = track(ref)
    tracker = MujocoTracker()
    assert isinstance(tracker, Tracker)
    got = run_tracker(tracker, ref)
    for k in ("joint_pos", "root_pos", "root_quat_wxyz"):
        np.testing.assert_allclose(got.executed[k], expected.executed[k], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(got.reference[k], expected.reference[k])
    np.testing.assert_array_equal(got.saturation, expected.saturation)
    m, e = tracking_metrics(got.executed, got.reference, saturation=got.saturation), expected.metrics
    assert (m.success, m.fall_frame, m.frames, m.valid_frames) == (e.success, e.fall_frame, e.frames, e.valid_frames)
    assert m.e_mpjpe_mm == pytest.approx(e.e_mpjpe_mm, rel=1e-9) and m.e_dof_deg == pytest.approx(e.e_dof_deg, rel=1e-9)
    # a second rollout on the same object starts fresh: the same motion again
    again = run_tracker(tracker, ref)
    np.testing.assert_allclose(again.executed["joint_pos"], got.executed["joint_pos"], rtol=0, atol=1e-9)
