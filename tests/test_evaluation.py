"""Tracking metrics on hand-built cases (float64 references, analytic answers)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("pinocchio")

from flowguard import evaluation as ev  # noqa: E402
from flowguard.errors import InputValidationError  # noqa: E402

T = 12


def _motion(T=T, z=0.75, seed=0):
    rng = np.random.default_rng(seed)
    jp = 0.2 * rng.standard_normal((T, 29))
    rp = np.tile([0.1, -0.2, z], (T, 1)).astype(np.float64)
    rq = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    return {"joint_pos": jp, "root_pos": rp, "root_quat_wxyz": rq}


def test_perfect_track_gives_zero_error():
    ref = _motion()
    m = ev.tracking_metrics(ref, ref, saturation=np.zeros(T))
    assert m.success and m.fall_frame is None and m.valid_frames == T
    assert m.e_mpjpe_mm == 0.0 and m.e_gmpjpe_mm == 0.0 and m.e_dof_deg == 0.0
    assert m.torque_saturation_rate == 0.0


def test_known_joint_offset_gives_known_e_dof():
    ref = _motion()
    exe = {k: v.copy() for k, v in ref.items()}
    exe["joint_pos"][:, 3] += 0.1  # left knee, a non-wrist joint
    m = ev.tracking_metrics(exe, ref)
    assert m.e_dof_deg == pytest.approx(np.degrees(0.1) / 23, rel=1e-12)


def test_wrist_offset_is_not_in_e_dof():
    from flowguard.robots import get_robot

    names = get_robot("g1").joint_names
    wrists = [i for i, n in enumerate(names) if "wrist" in n]
    assert wrists == [19, 20, 21, 26, 27, 28]  # roll/pitch/yaw, left then right (URDF order)
    ref = _motion()
    exe = {k: v.copy() for k, v in ref.items()}
    exe["joint_pos"][:, wrists] += 0.3
    assert ev.tracking_metrics(exe, ref).e_dof_deg == pytest.approx(0.0, abs=1e-12)
    assert len(ev.e_dof_joints()) == 23
    # with nothing excluded the wrists count: 6 of 29 joints off by 0.3 rad
    every = ev.tracking_metrics(exe, ref, e_dof_exclude=())
    assert every.e_dof_deg == pytest.approx(np.degrees(0.3) * 6 / 29, rel=1e-12)


def test_pelvis_translation_offset_gives_known_mpjpe():
    ref = _motion()
    exe = {k: v.copy() for k, v in ref.items()}
    exe["root_pos"] = exe["root_pos"] + np.array([0.03, 0.0, 0.04])  # 50 mm
    m = ev.tracking_metrics(exe, ref)
    assert m.e_gmpjpe_mm == pytest.approx(50.0, rel=1e-9)
    assert m.e_mpjpe_mm == pytest.approx(0.0, abs=1e-9)  # root-relative convention


def test_single_joint_offset_moves_only_its_subtree():
    # Rotating the left knee by d moves the ankle-pitch body by |r| * 2 sin(d / 2),
    # with r the knee-to-ankle vector: check the MPJPE against that closed form.
    ref = _motion(T=1)
    ref["joint_pos"][:] = 0.0
    exe = {k: v.copy() for k, v in ref.items()}
    d = 0.2
    exe["joint_pos"][0, 3] = d
    pe = ev.body_positions(**exe)
    pr = ev.body_positions(**ref)
    err = np.linalg.norm(pe - pr, axis=2)[0]
    # Bodies: pelvis, l_hip_pitch, l_hip_roll, l_hip_yaw, l_knee, l_ankle_pitch, l_ankle_roll, ...
    assert np.allclose(err[:5], 0.0, atol=1e-12) and np.allclose(err[7:], 0.0, atol=1e-12)
    r = pr[0, 5] - pr[0, 4]
    assert err[5] == pytest.approx(np.linalg.norm(r) * 2 * np.sin(d / 2), rel=1e-6)
    assert ev.mpjpe_mm(pe, pr, root_relative=True) == pytest.approx(1000 * err.mean(), rel=1e-12)


def test_fall_is_detected_at_the_right_frame():
    ref = _motion()
    exe = {k: v.copy() for k, v in ref.items()}
    exe["root_pos"][7:, 2] = np.linspace(0.29, 0.1, T - 7)
    exe["joint_pos"][7:] += 1.0  # errors after the fall must not count
    m = ev.tracking_metrics(exe, ref, saturation=np.r_[np.zeros(7), np.ones(T - 7)])
    assert not m.success and m.fall_frame == 7 and m.valid_frames == 7
    assert m.e_dof_deg == pytest.approx(0.0, abs=1e-12)
    assert m.torque_saturation_rate == 0.0


def test_fall_at_exact_threshold_and_nan():
    assert ev.fall_frame(np.array([0.5, 0.3, 0.299])) == 2  # 0.3 m itself is still standing
    assert ev.fall_frame(np.array([0.5, np.nan, 0.6])) == 1
    assert ev.fall_frame(np.full(5, 0.7)) is None


def test_truncated_rollout_is_not_a_success():
    ref = _motion()
    exe = {k: v[:5] for k, v in ref.items()}
    m = ev.tracking_metrics(exe, ref)
    assert not m.success and m.fall_frame is None and m.valid_frames == 5 and m.frames == T


def test_fall_at_frame_zero_gives_nan_errors():
    ref = _motion()
    exe = {k: v.copy() for k, v in ref.items()}
    exe["root_pos"][:, 2] = 0.1
    m = ev.tracking_metrics(exe, ref)
    assert m.fall_frame == 0 and np.isnan(m.e_mpjpe_mm) and np.isnan(m.e_dof_deg)


@pytest.mark.parametrize("bad", ["shape", "nan", "missing", "longer"])
def test_bad_input_raises(bad):
    ref = _motion()
    exe = {k: v.copy() for k, v in ref.items()}
    if bad == "shape":
        exe["joint_pos"] = exe["joint_pos"][:, :23]
    elif bad == "nan":
        exe["joint_pos"][2, 4] = np.nan
    elif bad == "missing":
        del exe["root_quat_wxyz"]
    else:
        exe = _motion(T=T + 1)
    with pytest.raises(InputValidationError):
        ev.tracking_metrics(exe, ref)


def test_torque_saturation_rate_counts_samples_at_the_limit():
    lim = np.array([10.0, 5.0])
    tau = np.array([[10.0, 0.0], [-3.0, -5.0], [1.0, 1.0], [-12.0, 4.9]])
    assert ev.torque_saturation_rate(tau, lim) == pytest.approx(3 / 8)
    with pytest.raises(InputValidationError):
        ev.torque_saturation_rate(tau, lim[:1])


def test_joint_limit_violation_rate():
    jp = np.zeros((4, 29))
    jp[1, 3] = -1.0  # knee below its -0.087 rad limit
    jp[3, 0] = 10.0
    assert ev.joint_limit_violation_rate(jp) == pytest.approx(0.5)
    assert ev.joint_limit_violation_rate(np.zeros((3, 29))) == 0.0


@settings(max_examples=20, deadline=None)
@given(
    off=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-0.4, 1.0)),  # pelvis stays above 0.3 m
    dq=st.floats(-0.5, 0.5),
    j=st.sampled_from(ev.e_dof_joints()),
)
def test_properties_translation_invariance_and_e_dof(off, dq, j):
    ref = _motion(T=3)
    exe = {k: v.copy() for k, v in ref.items()}
    exe["root_pos"] = exe["root_pos"] + np.asarray(off)
    exe["joint_pos"][:, j] += dq
    m = ev.tracking_metrics(exe, ref)
    shifted = {k: v.copy() for k, v in exe.items()}
    shifted["joint_pos"] = ref["joint_pos"]
    assert ev.tracking_metrics(shifted, ref).e_mpjpe_mm == pytest.approx(0.0, abs=1e-7)
    assert m.e_dof_deg == pytest.approx(abs(np.degrees(dq)) / 23, rel=1e-9, abs=1e-12)
    assert m.e_mpjpe_mm >= 0.0
