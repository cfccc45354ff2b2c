"""Tests of flowguard.kinematic: limit screen (property-based), boundary differences,
bad input, self-collision in both models, real clips."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from flowguard.errors import ConfigError, InputValidationError
from flowguard.kinematic import KinematicScreen
from flowguard.robot import RobotSpec

LIMITS = ("position", "velocity", "acceleration")
MOTIONS = Path(os.environ.get("FLOWGUARD_MOTIONS", Path(__file__).resolve().parents[1].parent / "shared" / "motions"))


def toy_spec(lo, hi, vmax, amax) -> RobotSpec:
    n = len(lo)
    return RobotSpec(name="toy", joint_names=tuple(f"j{i}" for i in range(n)), q_min=lo, q_max=hi, v_max=vmax,
                     a_max=amax, effort_max=np.ones(n), nominal_q=(np.asarray(lo) + np.asarray(hi)) / 2,
                     nominal_root_pos=[0, 0, 1], nominal_root_quat_wxyz=[1, 0, 0, 0], urdf_path=Path("none"))


def reference_violates(spec, q, dt, prev=None) -> bool:
    """Independent float64 loop over frames: does any bound break?"""
    full = q if prev is None else np.concatenate([prev, q])
    k = 0 if prev is None else len(prev)
    for t in range(len(q)):
        g = t + k
        if np.any(full[g] < spec.q_min) or np.any(full[g] > spec.q_max):
            return True
        if g >= 1 and np.any(np.abs((full[g] - full[g - 1]) / dt) > spec.v_max):
            return True
        if g >= 2 and np.any(np.abs((full[g] - 2 * full[g - 1] + full[g - 2]) / dt**2) > spec.a_max):
            return True
    return False


@st.composite
def limits_and_segment(draw):
    n = draw(st.integers(1, 4))
    T = draw(st.integers(1, 10))
    fl = st.floats(-3, 3, allow_nan=False)
    lo = np.array(draw(st.lists(fl, min_size=n, max_size=n)))
    width = np.array(draw(st.lists(st.floats(0.1, 3), min_size=n, max_size=n)))
    vmax = np.array(draw(st.lists(st.floats(0.5, 50), min_size=n, max_size=n)))
    amax = np.array(draw(st.lists(st.floats(5, 2000), min_size=n, max_size=n)))
    spec = toy_spec(lo, lo + width, vmax, amax)
    q = draw(hnp.arrays(np.float64, (T, n), elements=st.floats(-4, 7, allow_nan=False)))
    k = draw(st.integers(0, 3))
    prev = draw(hnp.arrays(np.float64, (k, n), elements=st.floats(-4, 7, allow_nan=False))) if k else None
    dt = draw(st.sampled_from([0.02, 0.01, 1 / 30]))
    return spec, q, prev, dt


@settings(max_examples=300, deadline=None)
@given(limits_and_segment())
def test_ok_iff_reference_bound_breaks(case):
    spec, q, prev, dt = case
    r = KinematicScreen(spec, checks=LIMITS).check(q, dt, prev=prev)
    assert r.ok == (not reference_violates(spec, q, dt, prev))
    assert r.ok == r.violations.empty
    assert r.ok == (r.reason == "")


@settings(max_examples=150, deadline=None)
@given(limits_and_segment(), st.floats(0.0, 0.99))
def test_strictly_inside_never_triggers(case, frac):
    """A constant-velocity ramp strictly inside every bound passes."""
    spec, q, _, dt = case
    T = len(q)
    centre = (spec.q_min + spec.q_max) / 2
    half = (spec.q_max - spec.q_min) / 2
    step = np.minimum(frac * spec.v_max * dt, frac * 2 * half / max(T, 1))
    seg = centre - half * frac + np.arange(T)[:, None] * step
    seg = np.clip(seg, centre - half * 0.999, centre + half * 0.999)
    prev = np.stack([seg[0] - 2 * step, seg[0] - step]) if np.all(np.abs(seg[0] - 2 * step - centre) < half) else None
    r = KinematicScreen(spec, checks=LIMITS).check(seg, dt, prev=prev)
    assert r.ok, r.reason


@settings(max_examples=150, deadline=None)
@given(limits_and_segment(), st.floats(1.0, 5.0))
def test_scaling_a_violation_out_never_passes(case, scale):
    spec, q, prev, dt = case
    screen = KinematicScreen(spec, checks=LIMITS)
    if screen.check(q, dt, prev=prev).ok:
        return
    centre = (spec.q_min + spec.q_max) / 2  # scale about the centre of the box, including prev
    # q + (q - centre) * (scale - 1) only adds a term of the sign of the excess, so float
    # rounding cannot carry a frame that is out of bounds by one ulp back inside.
    q2 = q + (q - centre) * (scale - 1)
    p2 = None if prev is None else prev + (prev - centre) * (scale - 1)
    assert not screen.check(q2, dt, prev=p2).ok


def test_prev_boundary_differences():
    spec = toy_spec([-10.0], [10.0], [1.0], [10.0])
    s = KinematicScreen(spec, checks=LIMITS)
    seg = np.zeros((3, 1))
    assert s.check(seg, 0.1).ok
    r = s.check(seg, 0.1, prev=[[0.5]])  # jump 0.5 rad in 0.1 s = 5 rad/s at frame 0
    assert not r.ok and r.kind_flags["velocity"].tolist() == [True, False, False]
    v = r.violations
    assert v.loc[v.kind == "velocity", "value"].iloc[0] == pytest.approx(-5.0)
    # acceleration across the boundary only: prev (0, 0.01), seg 0.02: v=0.1 rad/s ok, a = 0 ok
    assert s.check([[0.02], [0.03]], 0.1, prev=[[0.0], [0.01]]).ok
    r = s.check([[0.0], [0.0]], 0.1, prev=[[0.0], [0.1]])  # q0 - 2 q-1 + q-2 = -0.2 -> -20 rad/s^2
    assert r.kind_flags["acceleration"].tolist() == [True, False]
    assert r.kind_flags["velocity"].tolist() == [False, False]
    # only the last two prev frames matter
    assert s.check(seg, 0.1, prev=[[9.0], [0.0], [0.0]]).ok


def test_rates_and_frame_flags():
    spec = toy_spec([-1.0], [1.0], [100.0], [1e6])
    r = KinematicScreen(spec, checks=LIMITS).check([[0.0], [2.0], [0.0], [0.0]], 0.1)
    assert r.frame_flags.tolist() == [False, True, False, False]
    assert r.joint_limit_violation_rate == pytest.approx(0.25)
    assert np.isnan(r.self_collision_rate)


@pytest.mark.parametrize("bad, kw, match", [
    (np.zeros((4, 3)), {}, "joints"),
    (np.full((4, 2), np.nan), {}, "NaN"),
    (np.zeros((0, 2)), {}, "empty"),
    (np.zeros((4, 2)), {"dt": 0.0}, "dt"),
    (np.zeros((4, 2)), {"dt": float("nan")}, "dt"),
    (np.zeros((4, 2)), {"root_quat_wxyz": [1, 0, 0, 0.5]}, "unit"),
    (np.zeros((4, 2)), {"root_pos": [0, np.inf, 0]}, "root_pos"),
    (np.zeros((4, 2)), {"prev": np.full((1, 2), np.inf)}, "prev"),
])
def test_bad_input_fails_closed(bad, kw, match):
    s = KinematicScreen(toy_spec([-1.0, -1.0], [1.0, 1.0], [5.0, 5.0], [50.0, 50.0]), checks=LIMITS)
    dt = kw.pop("dt", 0.02)
    r = s.check(bad, dt, **kw)
    assert not r.ok and match in r.reason


def test_programming_errors_raise():
    s = KinematicScreen(toy_spec([-1.0], [1.0], [5.0], [50.0]), checks=LIMITS)
    with pytest.raises(InputValidationError):
        s.check(np.zeros(3), 0.02)
    with pytest.raises(ConfigError):
        KinematicScreen(s.spec, checks=("speed",))
    with pytest.raises(ConfigError):
        KinematicScreen(s.spec, collision="mesh")


def test_batch_matches_single():
    rng = np.random.default_rng(0)
    spec = toy_spec([-1.0, -2.0], [1.0, 2.0], [3.0, 3.0], [40.0, 40.0])
    s = KinematicScreen(spec, checks=LIMITS)
    seqs = [np.cumsum(rng.normal(0, 0.05, (T, 2)), 0) for T in (1, 5, 20, 40)]
    seqs.append(np.full((3, 2), np.nan))
    b = s.check_batch(seqs, 0.02)
    singles = [s.check(q, 0.02) for q in seqs]
    assert b.ok.tolist() == [r.ok for r in singles]
    good = [r for r in singles[:-1]]
    n_bad = sum(int(r.frame_flags.sum()) for r in good) + 3
    assert b.joint_limit_violation_rate == pytest.approx(n_bad / sum(b.lengths))
    arr = np.stack([seqs[2], seqs[2]])
    assert s.check_batch(arr, 0.02).ok.tolist() == [singles[2].ok] * 2


# ---------------------------------------------------------------- self-collision (G1)
pytest.importorskip("pinocchio")


@pytest.fixture(scope="module")
def g1():
    return RobotSpec.g1()


@pytest.fixture(scope="module", params=["spheres", "convex"])
def col_screen(request, g1):
    pytest.importorskip("coal")
    return KinematicScreen(g1, checks=("self_collision",), collision=request.param)


def pose(g1, **joints):
    q = g1.nominal_q.copy()
    for k, v in joints.items():
        q[g1.joint_names.index(k + "_joint")] = v
    return q[None]


def test_nominal_pose_is_free(col_screen, g1):
    r = col_screen.check(pose(g1), 0.02)
    assert r.ok, r.reason


def test_forearm_through_torso_collides(col_screen, g1):
    q = pose(g1, left_shoulder_roll=-1.2, left_elbow=1.5, left_shoulder_pitch=-0.6)
    r = col_screen.check(q, 0.02)
    assert not r.ok and "torso" in r.reason


def test_knees_crossed_collide(col_screen, g1):
    q = pose(g1, left_hip_roll=-0.5, right_hip_roll=0.5)
    r = col_screen.check(q, 0.02)
    assert not r.ok and r.self_collision_rate == 1.0


def test_sphere_convex_agreement_small_sample(g1):
    """Small sample of poses near the nominal one; the full study is g1_limits/agreement.py."""
    pytest.importorskip("coal")
    rng = np.random.default_rng(1)
    qs = np.clip(g1.nominal_q + rng.normal(0, 0.5, (40, 29)), g1.q_min, g1.q_max)
    sph = KinematicScreen(g1, checks=("self_collision",)).check_batch(list(qs[:, None]), 0.02).ok
    cvx = KinematicScreen(g1, checks=("self_collision",), collision="convex").check_batch(list(qs[:, None]), 0.02).ok
    assert (sph == cvx).mean() >= 0.6  # measured in agreement.py; a sanity floor, not a precise claim


def test_real_clips_pass_position_screen(g1):
    files = sorted(MOTIONS.glob("*.npz"))
    if not files:
        pytest.skip(f"no motion clips under {MOTIONS} (set FLOWGUARD_MOTIONS)")
    s = KinematicScreen(g1, checks=("position",))
    seqs = [np.load(f, allow_pickle=False)["joint_pos"].astype(float) for f in files]
    b = s.check_batch(seqs, 0.02)
    assert b.ok.all(), [f.name for f, ok in zip(files, b.ok) if not ok]
    assert b.joint_limit_violation_rate == 0.0


def test_held_frames_get_the_distances_of_their_own_forward_kinematics(g1):
    # Holds and braking stops repeat frames; the screen computes FK once per distinct run of
    # frames. Oracle: every frame on its own.
    col_screen = KinematicScreen(g1, checks=("self_collision",), collision="spheres")
    rng = np.random.default_rng(5)
    distinct = g1.nominal_q + rng.uniform(-0.4, 0.4, (4, g1.nominal_q.shape[0]))
    q = distinct[[0, 0, 1, 2, 2, 2, 3, 1, 1]]  # repeats, and a frame that comes back later
    got = col_screen.sphere_distances(q)
    want = np.stack([col_screen.sphere_distances(row[None])[0] for row in q])
    np.testing.assert_array_equal(got, want)
    assert not np.array_equal(got[0], got[2])  # the frames do differ


def _same_report(a, b):
    assert (a.ok, a.reason) == (b.ok, b.reason)
    np.testing.assert_array_equal(a.frame_flags, b.frame_flags)
    assert set(a.kind_flags) == set(b.kind_flags)
    for kind in a.kind_flags:
        np.testing.assert_array_equal(a.kind_flags[kind], b.kind_flags[kind], err_msg=kind)
    np.testing.assert_equal((a.joint_limit_violation_rate, a.self_collision_rate),
                            (b.joint_limit_violation_rate, b.self_collision_rate))
    assert a.violations.equals(b.violations)


@pytest.mark.parametrize("seed", range(12))
def test_segment_and_stop_in_one_pass_give_the_two_separate_reports(g1, seed):
    # Oracle: check() on the segment, then check() on the stop after the segment's last two frames
    # (what the Gate did before the one-pass screen). Random segments near the limits, so every kind
    # of violation lands in either part; with and without prev; one-frame segments too.
    rng = np.random.default_rng(seed)
    screen = KinematicScreen(g1, collision="spheres")
    n = g1.nominal_q.shape[0]
    T, S = int(rng.choice([1, 2, 8])), int(rng.integers(1, 6))
    # a quiet segment (mostly passing) then a stop that is quiet, fast or far out (position, collision);
    # every fourth case a segment that is itself out
    seg_scale = 0.3 if seed % 4 == 3 else 0.002
    seg = g1.nominal_q + np.cumsum(rng.normal(0, seg_scale, (T, n)), axis=0)
    stop = seg[-1] + np.cumsum(rng.normal(0, [0.002, 0.15, 0.5][seed % 3], (S, n)), axis=0)
    prev = None if seed % 2 == 0 else g1.nominal_q + rng.normal(0, 0.001, (2, n))
    root, quat = np.tile([0.0, 0.0, 0.79], (T, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    first, second = screen.check_with_stop(seg, stop, 0.02, prev=prev, root_pos=root, root_quat_wxyz=quat,
                                           stop_root_pos=root[-1], stop_root_quat_wxyz=quat[-1])
    want_first = screen.check(seg, 0.02, prev=prev, root_pos=root, root_quat_wxyz=quat)
    _same_report(first, want_first)
    if not want_first.ok:
        assert second is None  # a rejected segment's stop is never needed
        return
    before = (seg if prev is None else np.concatenate([prev, seg]))[-2:]
    _same_report(second, screen.check(stop, 0.02, prev=before, root_pos=root[-1], root_quat_wxyz=quat[-1]))


def test_one_pass_screen_reports_a_violation_in_the_stop_at_the_stops_own_frame(g1):
    screen = KinematicScreen(g1, checks=("position", "velocity", "acceleration"))
    seg = np.repeat(g1.nominal_q[None], 4, 0)
    stop = np.repeat(g1.nominal_q[None], 3, 0)
    j = 5
    stop[2, j] = g1.q_max[j] + 0.01  # out of range at stop frame 2 (and too fast getting there)
    first, second = screen.check_with_stop(seg, stop, 0.02)
    assert first.ok and not first.frame_flags.any()
    assert not second.ok and list(np.flatnonzero(second.frame_flags)) == [2]
    assert "first at frame 2" in second.reason and g1.joint_names[j] in second.reason
    assert second.violations["frame"].tolist()[0] == 2


def test_one_pass_screen_with_a_bad_stop_root_fails_the_stop_not_the_segment(g1):
    screen = KinematicScreen(g1, checks=("position",))
    seg = np.repeat(g1.nominal_q[None], 4, 0)
    first, second = screen.check_with_stop(seg, seg[:2], 0.02, stop_root_quat_wxyz=np.array([2.0, 0, 0, 0]))
    assert first.ok and second is not None and not second.ok and "not unit" in second.reason
