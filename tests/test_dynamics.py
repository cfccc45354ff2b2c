"""Tests of flowguard.dynamics: analytic balance, flight and torque cases against independent
oracles (Pinocchio's own CoM and gravity terms, scipy's Qhull), the support polygon under
hypothesis, fail-closed input, and the hook into KinematicScreen."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

pin = pytest.importorskip("pinocchio")
pytest.importorskip("proxsuite")  # torque check: extra "control"
from scipy.spatial import ConvexHull, Delaunay  # noqa: E402

from flowguard.dynamics import DYNAMIC_CHECKS, DynamicsThresholds  # noqa: E402
from flowguard.dynamics import synthetic  # noqa: E402
from flowguard.dynamics.contacts import FootModel  # noqa: E402
from flowguard.dynamics.screen import DynamicScreen  # noqa: E402
from flowguard.dynamics.support import convex_hull_2d, signed_distance  # noqa: E402
from flowguard.errors import ConfigError, InputValidationError  # noqa: E402
from flowguard.kinematic import KinematicScreen  # noqa: E402
from flowguard.robot import RobotSpec  # noqa: E402


@pytest.fixture(scope="module")
def spec():
    return RobotSpec.g1()


@pytest.fixture(scope="module")
def screen(spec):
    return DynamicScreen(spec)


def run(screen, seg):
    return screen.check(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz, 1.0 / seg.fps)


# ---------------------------------------------------------------- oracles
def oracle_margin(point, pts):
    """Signed distance of ``point`` to the hull of ``pts`` from Qhull: facet equations inside,
    nearest hull edge outside (a dense sampling of the edges, not the code under test)."""
    hull = ConvexHull(pts)
    inside = Delaunay(pts[hull.vertices]).find_simplex(point) >= 0
    if inside:
        return float(-(hull.equations[:, :2] @ point + hull.equations[:, 2]).max())
    v = pts[hull.vertices]
    s = np.linspace(0.0, 1.0, 20001)[:, None, None]
    edge = v[None] + s * (np.roll(v, -1, axis=0)[None] - v[None])
    return -float(np.sqrt(((edge - point) ** 2).sum(-1)).min())


def static_com_and_soles(spec, seg, t=0):
    model = spec.model()
    data = model.createData()
    q = spec.full_configuration(seg.joint_pos[t], seg.root_pos[t], seg.root_quat_wxyz[t])
    com = pin.centerOfMass(model, data, q)
    feet = FootModel.from_spec(spec)
    soles = []
    for k, j in enumerate(feet.joint_ids):
        M = data.oMi[j]
        soles.append(feet.centres[k] @ M.rotation.T + M.translation)
    return com, np.concatenate(soles)


# ---------------------------------------------------------------- balance, analytic
def test_a_static_pose_with_the_com_over_both_feet_balances_with_the_oracle_margin(spec, screen):
    seg = synthetic.stand(spec, frames=10)
    rep = run(screen, seg)
    assert rep.ok, rep.reason
    com, soles = static_com_and_soles(spec, seg)
    margin = rep.results["balance"].values
    assert np.allclose(margin, oracle_margin(com[:2], soles[:, :2]), atol=1e-6)
    assert margin.min() > 0.05  # the nominal CoM is well inside the feet


@pytest.mark.parametrize("angle", [12.0, 20.0])
def test_a_static_lean_past_the_toes_is_flagged_on_every_frame_with_the_oracle_margin(spec, screen, angle):
    seg = synthetic.lean_past_toes(spec, angle, frames=10)
    rep = run(screen, seg)
    bal = rep.results["balance"]
    assert bal.flags.all() and "ZMP outside" in bal.reason
    com, soles = static_com_and_soles(spec, seg)
    assert np.allclose(bal.values, oracle_margin(com[:2], soles[:, :2]), atol=1e-6)
    assert bal.values.max() < screen.thresholds.zmp_margin


def test_a_small_lean_whose_com_stays_over_the_feet_passes(spec, screen):
    rep = run(screen, synthetic.lean_past_toes(spec, 3.0, frames=10))
    assert not rep.results["balance"].flags.any(), rep.reason


def test_the_zmp_margin_threshold_moves_the_verdict_exactly_at_the_oracle_margin(spec):
    seg = synthetic.lean_past_toes(spec, 12.0, frames=6)
    com, soles = static_com_and_soles(spec, seg)
    m = oracle_margin(com[:2], soles[:, :2])
    lenient = DynamicScreen(spec, ("balance",), DynamicsThresholds(zmp_margin=m - 1e-3))
    strict = DynamicScreen(spec, ("balance",), DynamicsThresholds(zmp_margin=m + 1e-3))
    assert run(lenient, seg).ok and not run(strict, seg).ok


def test_free_fall_is_ballistic_and_neither_unbalanced_nor_floating(spec, screen):
    seg = synthetic.free_fall(spec, height=0.5, frames=12)
    rep = run(screen, seg)
    for name in ("balance", "float", "penetration", "torque"):
        assert not rep.results[name].flags.any(), rep.results[name].reason
    assert np.allclose(rep.results["balance"].details["ballistic_residual"], 0.0, atol=1e-6)


def test_levitation_is_unbalanced_and_floating_on_every_frame(spec, screen):
    rep = run(screen, synthetic.levitation(spec, 0.3, frames=12))
    assert rep.results["balance"].flags.all() and rep.results["float"].flags.all()
    assert "not ballistic" in rep.results["balance"].reason
    assert np.allclose(rep.results["float"].values, rep.results["float"].values[0])
    assert rep.results["float"].values[0] > 0.29


def test_a_motion_accelerating_down_faster_than_gravity_needs_the_floor_to_pull(spec):
    """Feet on the floor, pelvis accelerating down at a (m/s^2): F_z = m (g - a) < 0 iff a > g."""
    seg = synthetic.stand(spec, frames=6)
    t = np.arange(6) / seg.fps
    screen = DynamicScreen(spec, ("balance",))
    for a, pulls in ((8.0, False), (12.0, True)):
        rp = seg.root_pos - np.c_[0 * t, 0 * t, 0.5 * a * t**2]  # sinks 1.5 cm at most: still in contact
        rep = screen.check(seg.joint_pos, rp, seg.root_quat_wxyz, 1 / seg.fps)
        ratio = rep.results["balance"].details["normal_force_ratio"]
        assert np.allclose(ratio, 1.0 - a / 9.81, atol=1e-9)
        assert ("floor must pull" in rep.reason) == pulls


def test_the_required_normal_force_of_a_static_pose_is_the_weight(spec, screen):
    rep = run(screen, synthetic.stand(spec, frames=6))
    assert np.allclose(rep.results["balance"].details["normal_force_ratio"], 1.0, atol=1e-9)


def test_a_rotating_root_has_the_finite_difference_angular_velocity_in_the_pelvis_frame(spec, screen):
    from flowguard.dynamics.trajectory import build_trajectory

    seg = synthetic.stand(spec, frames=9)
    w = 2.0  # rad/s about world z
    t = np.arange(9) / seg.fps
    rq = np.stack([np.cos(w * t / 2), 0 * t, 0 * t, np.sin(w * t / 2)], axis=1)
    tr = build_trajectory(screen._model, screen._data, screen.feet, seg.joint_pos, seg.root_pos, rq, 1 / seg.fps)
    assert np.allclose(tr.v[:, 3:6], [0.0, 0.0, w], atol=2e-3)
    assert np.allclose(tr.v[:, :3], 0.0, atol=1e-12)


# ---------------------------------------------------------------- torque, analytic
def test_a_torque_above_effort_by_a_known_factor_gives_that_ratio(spec):
    """Static pose, arms stretched sideways: the shoulder-roll torque is the arm's gravity moment
    (Pinocchio's generalised gravity, no contact enters it). With that joint's effort set to
    tau / 2.5 and the others out of reach, the torque check reports 2.5 at that joint."""
    seg = synthetic.stand(spec, frames=6)
    q = seg.joint_pos.copy()
    names = list(spec.joint_names)
    j = names.index("left_shoulder_roll_joint")
    q[:, j] = 1.5
    model = spec.model()
    data = model.createData()
    gvec = pin.computeGeneralizedGravity(model, data, spec.full_configuration(q[0], seg.root_pos[0], seg.root_quat_wxyz[0]))
    tau_j = abs(float(gvec[6 + j]))
    assert tau_j > 1.0
    effort = np.full(spec.n_joints, 1e6)
    effort[j] = tau_j / 2.5
    weak = dataclasses.replace(spec, effort_max=effort)
    rep = DynamicScreen(weak, ("torque",)).check(q, seg.root_pos, seg.root_quat_wxyz, 1 / seg.fps)
    tq = rep.results["torque"]
    assert tq.flags.all()
    assert np.allclose(tq.values, 2.5, rtol=1e-6)
    assert (tq.details["worst_joint"] == j).all()
    effort[j] = tau_j * 1.01
    assert DynamicScreen(dataclasses.replace(spec, effort_max=effort), ("torque",)).check(
        q, seg.root_pos, seg.root_quat_wxyz, 1 / seg.fps).ok


def test_the_contact_forces_realise_the_wrench_of_a_feasible_pose(spec, screen):
    rep = run(screen, synthetic.stand(spec, frames=6))
    assert rep.results["torque"].details["base_residual_N"].max() < 0.5  # of 327 N weight
    assert rep.results["torque"].values.max() < 0.5


def test_wrench_distribution_forces_are_inside_the_friction_pyramids():
    from flowguard.dynamics.torque import WrenchDistribution

    rng = np.random.default_rng(0)
    pts = np.array([[x, y, 0.0] for x in (-0.05, 0.12) for y in (-0.15, -0.1, 0.1, 0.15)])
    qp = WrenchDistribution(0.6 / np.sqrt(2))
    for _ in range(20):
        F = np.array([0, 0, 320.0]) + rng.normal(0, 60, 3)
        f = qp.solve(pts, np.array([0.0, 0.0, 0.7]), F, rng.normal(0, 20, 3), 320.0)
        assert (f[:, 2] >= -1e-2).all()  # eps_abs 1e-5 body weights = 3 mN
        assert (np.abs(f[:, :2]) <= qp.slope * f[:, 2:3] + 2e-2).all()


# ---------------------------------------------------------------- ground
def test_penetration_reports_the_depth_of_a_sunk_pose(spec, screen):
    seg = synthetic.levitation(spec, -0.05, frames=6)
    rep = run(screen, seg)
    pen = rep.results["penetration"]
    assert pen.flags.all() and np.allclose(pen.values, 0.05, atol=1e-3)


def test_a_foot_sliding_on_the_floor_skates_and_a_planted_one_does_not(spec, screen):
    seg = synthetic.stand(spec, frames=10)
    assert not run(screen, seg).results["skate"].flags.any()
    rp = seg.root_pos.copy()
    rp[:, 0] += 1.0 * np.arange(10) / seg.fps  # the whole robot glides at 1 m/s, feet on the floor
    rep = screen.check(seg.joint_pos, rp, seg.root_quat_wxyz, 1 / seg.fps)
    assert rep.results["skate"].flags.all() and np.allclose(rep.results["skate"].values, 1.0, atol=1e-6)


def test_a_time_compressed_motion_is_flagged_where_the_original_passes(spec, screen):
    seg = synthetic.stand(spec, frames=30, fps=50.0)
    t = np.arange(30) / 50.0
    rp = seg.root_pos.copy()
    rp[:, 1] += 0.03 * np.sin(2 * np.pi * 0.5 * t)  # a slow 3 cm sway
    slow = type(seg)(seg.joint_pos, rp, seg.root_quat_wxyz, 50.0)
    assert not run(screen, slow).results["balance"].flags.any()
    fast = synthetic.time_compressed(slow, 12.0)
    assert run(screen, fast).results["balance"].flags.mean() > 0.5


# ---------------------------------------------------------------- support polygon (hypothesis)
coords = st.floats(-0.5, 0.5, allow_nan=False, width=64)


@settings(max_examples=120, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(3, 8), st.just(2)), elements=coords),
       hnp.arrays(np.float64, (2,), elements=st.floats(-0.7, 0.7, width=64)))
def test_signed_distance_matches_qhull_inside_and_out(pts, p):
    from hypothesis import assume

    try:
        hull = ConvexHull(pts)
    except Exception:  # noqa: BLE001 - degenerate (collinear) sets: Qhull refuses them
        assume(False)
        return
    assume(hull.volume > 1e-4)
    d = signed_distance(p, convex_hull_2d(pts))
    ref = oracle_margin(p, pts)
    assume(abs(ref) > 1e-4)  # the sampled edge oracle is exact to ~1e-5 only
    assert np.sign(d) == np.sign(ref)
    assert abs(d - ref) < 1e-4


def test_degenerate_supports_are_points_and_segments():
    assert signed_distance([0.0, 0.0], []) == -np.inf
    assert signed_distance([0.3, 0.4], convex_hull_2d([[0.0, 0.0]] * 3)) == pytest.approx(-0.5)
    seg = convex_hull_2d([[0.0, 0.0], [1.0, 0.0], [0.5, 0.0]])
    assert len(seg) == 2
    assert signed_distance([0.5, 0.2], seg) == pytest.approx(-0.2)
    assert signed_distance([0.5, 0.0], seg) == pytest.approx(0.0)


# ---------------------------------------------------------------- bad input, configuration
def test_bad_input_fails_closed_with_a_reason(spec, screen):
    seg = synthetic.stand(spec, frames=5)
    q, rp, rq = seg.joint_pos, seg.root_pos, seg.root_quat_wxyz
    bad_root = rp.copy()
    bad_root[2, 0] = np.nan
    cases = {"NaN": (q, bad_root, rq, 0.02), "not unit": (q, rp, 2 * rq, 0.02), "need root_pos": (q, None, rq, 0.02),
             "dt must": (q, rp, rq, 0.0), "joints": (q[:, :5], rp, rq, 0.02), "empty": (q[:0], rp[:0], rq[:0], 0.02),
             "must be (5, 3)": (q, rp[:3], rq, 0.02)}
    for what, args in cases.items():
        rep = screen.check(*args)
        assert not rep.ok and rep.frame_flags.all() and what.split()[0] in rep.reason, (what, rep.reason)
    with pytest.raises(InputValidationError):
        screen.check(q[0], rp[0], rq[0], 0.02)


def test_a_short_segment_is_judged_as_a_static_pose(spec, screen):
    seg = synthetic.stand(spec, frames=2)
    assert run(screen, seg).ok
    assert not run(screen, synthetic.lean_past_toes(spec, 20.0, frames=2)).ok


def test_thresholds_and_check_names_are_validated(spec):
    with pytest.raises(ConfigError):
        DynamicsThresholds(friction=0.0)
    with pytest.raises(ConfigError):
        DynamicsThresholds(contact_height=float("nan"))
    with pytest.raises(ConfigError):
        DynamicScreen(spec, ("balance", "wobble"))
    with pytest.raises(ConfigError):
        KinematicScreen(spec, checks=("position", "wobble"))


# ---------------------------------------------------------------- the hook in KinematicScreen
def test_kinematic_screen_runs_the_dynamic_checks_next_to_the_limit_checks(spec):
    ks = KinematicScreen(spec, checks=("position", "velocity", "acceleration") + DYNAMIC_CHECKS)
    seg = synthetic.lean_past_toes(spec, 20.0, frames=8)
    rep = ks.check(seg.joint_pos, 1 / seg.fps, root_pos=seg.root_pos, root_quat_wxyz=seg.root_quat_wxyz)
    assert not rep.ok and rep.frame_flags.all() and "balance" in rep.reason
    assert set(DYNAMIC_CHECKS) <= set(rep.kind_flags) and set(rep.values) == set(DYNAMIC_CHECKS)
    assert rep.joint_limit_violation_rate == 0.0  # JV keeps its meaning
    v = rep.violations
    bal = v[v["kind"] == "balance"]
    assert len(bal) == 8 and (bal["excess"] > 0).all() and (bal["joint"] == "zmp_margin_m").all()
    ok = ks.check(*(lambda s: (s.joint_pos, 1 / s.fps))(synthetic.stand(spec, 8)),
                  root_pos=spec.nominal_root_pos, root_quat_wxyz=spec.nominal_root_quat_wxyz)
    assert ok.ok, ok.reason


def test_kinematic_screen_fails_closed_without_a_root_for_dynamic_checks(spec):
    ks = KinematicScreen(spec, checks=("position", "balance"))
    seg = synthetic.stand(spec, 8)
    rep = ks.check(seg.joint_pos, 1 / seg.fps)
    assert not rep.ok and rep.frame_flags.all() and "root_pos" in rep.reason
    with pytest.raises(ConfigError):
        ks.check_batch([seg.joint_pos], 0.02)


def test_default_kinematic_screen_has_no_dynamic_checks(spec):
    ks = KinematicScreen(spec)
    assert not set(ks.checks) & set(DYNAMIC_CHECKS)
    seg = synthetic.levitation(spec, 0.3, 8)
    rep = ks.check(seg.joint_pos, 1 / seg.fps, root_pos=seg.root_pos, root_quat_wxyz=seg.root_quat_wxyz)
    assert rep.ok and rep.values == {}


# ---------------------------------------------------------------- plausibility metrics
def test_plausibility_metrics_of_known_motions(spec):
    from flowguard.dynamics.plausibility import jerk, plausibility_metrics

    st_ = synthetic.stand(spec, 20)
    m = plausibility_metrics(st_.joint_pos, st_.root_pos, st_.root_quat_wxyz, st_.fps, spec)
    assert m["penetration_mm"] < 1e-2 and m["float_mm"] == 0 and m["skate_ratio"] == 0 and m["jerk_joint"] == 0
    sunk = synthetic.levitation(spec, -0.03, 20)
    assert plausibility_metrics(sunk.joint_pos, sunk.root_pos, sunk.root_quat_wxyz, 50.0, spec)["penetration_mm"] == pytest.approx(30, abs=1)
    up = synthetic.levitation(spec, 0.3, 20)
    assert plausibility_metrics(up.joint_pos, up.root_pos, up.root_quat_wxyz, 50.0, spec)["float_mm"] == pytest.approx(220, abs=2)
    t = np.arange(10) * 0.1
    assert np.allclose(jerk(t**3, 0.1), 6.0)
    with pytest.raises(InputValidationError):
        plausibility_metrics(st_.joint_pos, st_.root_pos, st_.root_quat_wxyz, 0.0, spec)
