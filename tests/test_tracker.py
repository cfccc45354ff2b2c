"""The MuJoCo/Pinocchio G1 model, reference handling and a short closed-loop run."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pin = pytest.importorskip("pinocchio")
pytest.importorskip("proxsuite")

from examples.tracker import reference as R  # noqa: E402
from examples.tracker import sim  # noqa: E402
from examples.tracker.tracker import COP_MARGIN, Tracker, _clamp_to_polygon, _limit_lean, track  # noqa: E402
from flowguard.errors import InputValidationError  # noqa: E402

MOTIONS = Path(os.environ.get("FLOWGUARD_MOTIONS", Path(__file__).resolve().parents[1].parent / "shared" / "motions"))


@pytest.fixture(scope="module")
def models():
    return sim.build_mujoco(), sim.build_pinocchio()


def test_mujoco_and_pinocchio_share_the_model(models):
    m, pm = models
    assert (m.nq, m.nv, m.nu) == (36, 35, 29) and (pm.nq, pm.nv) == (36, 35)
    assert [m.joint(i).name for i in range(1, m.njnt)] == sim.joint_names() == list(pm.names[2:])
    assert sum(m.body_mass) == pytest.approx(sum(i.mass for i in pm.inertias), rel=1e-12)
    assert np.allclose(m.actuator_ctrlrange[:, 1], sim.effort_limits())
    assert m.opt.timestep == sim.PHYSICS_DT
    rng = np.random.default_rng(1)
    d, pd = mujoco.MjData(m), pm.createData()
    q = pin.randomConfiguration(pm, -0.5 * np.ones(36), 0.5 * np.ones(36))
    d.qpos[:] = sim.pin_to_mj_q(q)
    d.qvel[:] = sim.pin_to_mj_v(q, rng.standard_normal(35))
    mujoco.mj_forward(m, d)
    Mm = np.zeros((35, 35))
    mujoco.mj_fullM(m, d, Mm)
    Mp = pin.crba(pm, pd, q)
    Mp = np.triu(Mp) + np.triu(Mp, 1).T
    assert np.allclose(Mm[6:, 6:], Mp[6:, 6:], atol=1e-10)  # armature included in both
    assert np.allclose(d.subtree_com[1], pin.centerOfMass(pm, pd, q), atol=1e-10)


def test_quaternion_and_velocity_conversions_roundtrip():
    rng = np.random.default_rng(2)
    qpos = rng.standard_normal(36)
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    qvel = rng.standard_normal(35)
    assert np.allclose(sim.pin_to_mj_q(sim.mj_to_pin_q(qpos)), qpos)
    q = sim.mj_to_pin_q(qpos)
    assert np.allclose(q[3:7], qpos[[4, 5, 6, 3]])  # xyzw vs wxyz
    assert np.allclose(sim.pin_to_mj_v(q, sim.mj_to_pin_v(qpos, qvel)), qvel)


def test_resample_to_50fps():
    T = 31  # 1 s at 30 fps
    ref = {"joint_pos": np.linspace(0, 1, T)[:, None] * np.ones(29), "root_pos": np.zeros((T, 3)),
           "root_quat_wxyz": np.tile([1.0, 0, 0, 0], (T, 1)), "fps": 30.0}
    out = R.resample(ref)
    assert out["joint_pos"].shape == (51, 29) and out["fps"] == 50.0
    assert np.allclose(out["joint_pos"][:, 0], np.linspace(0, 1, 51))
    assert np.allclose(np.linalg.norm(out["root_quat_wxyz"], axis=1), 1.0)
    bad = dict(ref, joint_pos=np.full((T, 29), np.nan))
    with pytest.raises(InputValidationError):
        R.resample(bad)


def test_flatten_feet_and_nominal_pose_touch_the_floor(models):
    _, pm = models
    pd = pm.createData()
    ref = R.nominal_reference(0.1)
    q = R.frame_to_pin_q(ref["root_pos"][0], ref["root_quat_wxyz"][0], ref["joint_pos"][0])
    q[7 + 4] += 0.1  # tilt the left ankle pitch
    q = R.flatten_feet(pm, pd, q)
    pin.framesForwardKinematics(pm, pd, q)
    for name in sim.FOOT_FRAMES:
        Rf = pd.oMf[pm.getFrameId(name)].rotation
        assert abs(Rf[2, 2] - 1.0) < 1e-9  # sole normal vertical
    assert R.sole_heights(ref).min() == pytest.approx(0.0, abs=1e-9)


def test_clamp_to_polygon():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert np.allclose(_clamp_to_polygon(np.array([0.5, 0.5]), sq, 0.1), [0.5, 0.5])
    # The polygon is shrunk toward its centroid so that each vertex moves in by the margin.
    edge = 0.5 + 0.5 * (1 - 0.1 / np.sqrt(0.5))
    assert np.allclose(_clamp_to_polygon(np.array([2.0, 0.5]), sq, 0.1), [edge, 0.5])
    # A negative margin grows it the same way: a point just outside stays, one far out
    # lands on the grown boundary (not on the original one).
    assert np.allclose(_clamp_to_polygon(np.array([1.01, 0.5]), sq, -0.1), [1.01, 0.5])
    grown = 0.5 + 0.5 * (1 + 0.1 / np.sqrt(0.5))
    assert np.allclose(_clamp_to_polygon(np.array([2.0, 0.5]), sq, -0.1), [grown, 0.5])
    seg = np.array([[0, 0], [1, 0]], dtype=float)  # degenerate support: an edge
    assert np.allclose(_clamp_to_polygon(np.array([0.5, 1.0]), seg, 0.1), [0.5, 0.0])


def test_limit_lean_tilts_back_to_the_cap():
    R = pin.rpy.rpyToMatrix(0.0, np.radians(60.0), np.radians(40.0))  # 60 deg forward, yawed
    out = _limit_lean(R, np.radians(30.0))
    assert np.allclose(out.T @ out, np.eye(3), atol=1e-12)
    assert np.degrees(np.arccos(out[2, 2])) == pytest.approx(30.0, abs=1e-9)
    # The tilt back is about a horizontal axis: the heading of the z axis is kept.
    assert np.arctan2(out[1, 2], out[0, 2]) == pytest.approx(np.arctan2(R[1, 2], R[0, 2]), abs=1e-9)
    small = pin.rpy.rpyToMatrix(0.1, 0.2, 1.0)
    assert np.array_equal(_limit_lean(small, np.radians(30.0)), small)


def test_capture_point_law_asks_for_a_cop_at_most_cop_margin_outside_the_feet():
    tr = Tracker()
    ref = R.nominal_reference(0.1)
    tr.reset({k: ref[k][0] for k in ("root_pos", "root_quat_wxyz", "joint_pos")})
    q = sim.mj_to_pin_q(tr.mj_data.qpos)
    pm, pd = tr.pin_model, tr.pin_model.createData()
    pin.framesForwardKinematics(pm, pd, q)
    pts = np.vstack([(pd.oMf[f].rotation @ sim.SOLE_POINTS.T).T + pd.oMf[f].translation for f in tr.foot_ids])
    active = np.ones(8, bool)
    c = pin.centerOfMass(pm, pd, q)
    omega2 = 9.81 / (c[2] - pts[:, 2].min())
    rng = np.random.default_rng(0)
    outside = []
    for _ in range(20):
        v = np.zeros(35)
        v[:3] = rng.normal(scale=0.5, size=3)  # pelvis pushed: capture point anywhere
        target = c + np.array([*rng.normal(scale=0.3, size=2), 0.0])  # target far outside, too
        acc = tr._dcm_law(q, v, target, np.zeros(3), pts, active)
        cop = c[:2] - acc / omega2
        assert np.all(np.isfinite(acc))
        # Inside the soles grown by -COP_MARGIN (the bounded hip strategy), and no further.
        assert _clamp_to_polygon(cop, pts[:, :2], COP_MARGIN) == pytest.approx(cop, abs=1e-9)
        outside.append(not np.allclose(_clamp_to_polygon(cop, pts[:, :2], 0.0), cop, atol=1e-6))
    assert COP_MARGIN < 0 and any(outside)  # far targets do ask for a CoP beyond the soles


def test_streaming_interface_rejects_bad_frames():
    tr = Tracker()
    ref = R.nominal_reference(0.1)
    frame = {k: ref[k][0] for k in ("root_pos", "root_quat_wxyz", "joint_pos")}
    st = tr.reset(frame)
    assert st.q.shape == (36,) and not st.fallen
    with pytest.raises(InputValidationError):
        tr.step(np.zeros(30))
    bad = np.concatenate([frame["root_pos"], frame["root_quat_wxyz"], frame["joint_pos"]])
    bad[10] = np.inf
    with pytest.raises(InputValidationError):
        tr.step(bad)


def test_closed_loop_standing_2s_stays_up():
    res = track(R.nominal_reference(2.0))
    m = res.metrics
    assert m.success and m.fall_frame is None and m.frames == 100
    assert res.executed["root_pos"][:, 2].min() > 0.7
    assert m.e_dof_deg < 1.0 and m.e_mpjpe_mm < 10.0
    assert res.qp_failures == 0


def test_clip_start_is_tracked():
    path = MOTIONS / "asap_squat_level1.npz"
    if not path.exists():
        pytest.skip(f"real clips not found at {MOTIONS} (set FLOWGUARD_MOTIONS)")
    res = track(R.load_clip(path), seconds=2.0)
    assert res.metrics.success and res.metrics.frames == 100


@pytest.mark.parametrize("clip", ["asap_step_forward_back_level4", "asap_APT_level2"])
def test_quasi_static_clips_that_tipped_v2_over_stay_up(clip):
    # v2 fell on both (frames 138 and 127): a lunge whose CoM leaves the feet in double
    # support, and a stance on the toes of both feet. Each needs the capture-point law's
    # bounded hip strategy, the 5 cm CoM margin and the QP tolerances of v3.
    path = MOTIONS / f"{clip}.npz"
    if not path.exists():
        pytest.skip(f"real clips not found at {MOTIONS} (set FLOWGUARD_MOTIONS)")
    res = track(R.load_clip(path))
    assert res.metrics.success and res.metrics.fall_frame is None
    assert res.executed["root_pos"][:, 2].min() > 0.5 and res.qp_failures == 0
