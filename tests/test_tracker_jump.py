"""EXAMPLE test (examples/tracker, ``flight="jump"``): the robot leaves the floor through a reference flight.

A synthetic vertical jump: the reference stands, crouches (knees +0.9 rad), extends, flies
16 frames with its pelvis on a ballistic arc (12 cm apex, legs tucked), lands and stands.
With ``flight="jump"`` the robot must take off (both feet off the floor for several frames),
land and stay up without QP failure and with at most a brief torque saturation at the landing; with ``flight="hold"`` (v4) it
must never leave the floor. In the robot's flight the QP has no contact force, so its
centroidal momentum may change by gravity only (checked with Pinocchio's centroidal map,
an oracle independent of the QP's floating-base rows).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("pinocchio")
pytest.importorskip("proxsuite")

from examples.tracker import reference as R  # noqa: E402
from examples.tracker import sim  # noqa: E402
from examples.tracker.tracker import GRAVITY, Tracker  # noqa: E402
from flowguard.errors import ConfigError  # noqa: E402

FPS = 50
APEX = 0.12  # m, pelvis rise of the reference's flight
CROUCH = 0.9  # rad, knee bend of the crouch before the jump


def _sole_lift(model, data, joints: np.ndarray) -> float:
    """Height (m) of the lowest sole point with the root at the origin, upright."""
    import pinocchio as pin

    pin.framesForwardKinematics(model, data, np.concatenate([[0, 0, 0], [0, 0, 0, 1], joints]))
    return min(float(np.min((data.oMf[model.getFrameId(f)].rotation @ sim.SOLE_POINTS.T)[2]
                            + data.oMf[model.getFrameId(f)].translation[2])) for f in sim.FOOT_FRAMES)


def _bend(base, idx, b):
    """Knees bent by ``b`` rad, hips and ankles by -b/2: the trunk stays upright and the feet flat."""
    q = base.copy()
    for side in ("left", "right"):
        q[idx[f"{side}_knee_joint"]] += b
        q[idx[f"{side}_hip_pitch_joint"]] -= b / 2
        q[idx[f"{side}_ankle_pitch_joint"]] -= b / 2
    return q


def jump_reference(apex: float = APEX, crouch: float = CROUCH, tuck: float = 0.3) -> tuple[list[np.ndarray], int]:
    """(frames (T, 36) MuJoCo order, first airborne frame) of the synthetic jump."""
    model = sim.build_pinocchio()
    data = model.createData()
    idx = {n: i for i, n in enumerate(sim.joint_names())}
    base = R.nominal_joint_pos()
    n_air = int(round(np.sqrt(8 * apex / GRAVITY) * FPS))
    v0 = GRAVITY * n_air / FPS / 2
    poses = [(_bend(base, idx, 0.0), None)] * 20
    poses += [(_bend(base, idx, crouch * 0.5 * (1 - np.cos(np.pi * (t + 1) / 20))), None) for t in range(20)]
    poses += [(_bend(base, idx, crouch * (1 - ((t + 1) / 10) ** 2)), None) for t in range(10)]  # fastest at takeoff
    z_take = -_sole_lift(model, data, base)
    for t in range(1, n_air + 1):
        s = t / FPS
        poses.append((_bend(base, idx, tuck * np.sin(np.pi * t / (n_air + 1))), z_take + v0 * s - 0.5 * GRAVITY * s * s))
    poses += [(_bend(base, idx, 0.3 * np.sin(np.pi * (t + 1) / 12)), None) for t in range(12)]
    poses += [(_bend(base, idx, 0.0), None)] * 40
    frames = [np.concatenate([[0, 0, -_sole_lift(model, data, q) if z is None else z], [1, 0, 0, 0], q]) for q, z in poses]
    return frames, 51


def _run(flight: str, record=None, frames=None, **options):
    frames = jump_reference()[0] if frames is None else frames
    tr = Tracker(flight=flight, **options)
    tr.reset(frames[0])
    tr.set_preview(frames)
    if record is not None:
        solve = tr.qp.solve

        def spy(q, v, target):
            out = solve(q, v, target)
            if tr.jump is not None and tr.jump["phase"] == "air" and not record:
                record.append((q.copy(), v.copy(), target, out))
            return out

        tr.qp.solve = spy
    return tr, [tr.step(f) for f in frames]


def _longest_run(flags) -> int:
    best = run = 0
    for f in flags:
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def test_the_robot_jumps_lands_and_stays_up():
    record = []
    tr, states = _run("jump", record)
    airborne = [s.airborne for s in states]
    assert _longest_run(airborne) >= 2  # both feet off the floor (> 1 cm) for >= 2 frames (40 ms)
    first = airborne.index(True)
    assert 45 <= first <= 56  # around the reference takeoff (frame 51), not anywhere
    assert not any(s.fallen for s in states)
    assert all(s.contact.all() for s in states[-20:]) and states[-1].q[2] > 0.7  # landed, standing
    assert sum(s.qp_failures for s in states) == 0
    # v6 soft_landing: the leg PD is compliant through the touchdown, so no torque sample is clipped
    # (v5's stiff PD clipped the landing impact; the QP's own torques stay within 0.95 effort)
    assert all(s.saturation == 0 for s in states)
    assert not any(s.flight for s in states)  # nothing was held
    # the QP's model in the robot's flight: no contact, no force, momentum changes by gravity only
    import pinocchio as pin

    q, v, target, (a, _, f, ok) = record[0]
    assert ok and not target.contact.any()
    assert np.abs(f).max() < 1e-5  # N (solver tolerance 1e-6 on the bounds f_z <= 0)
    m, d = tr.pin_model, tr.pin_model.createData()
    pin.computeCentroidalMapTimeVariation(m, d, q, v)
    dh = d.Ag @ a + d.dAg @ v
    mass = sum(i.mass for i in m.inertias)
    np.testing.assert_allclose(dh[:3], [0.0, 0.0, -mass * GRAVITY], atol=1e-5)
    np.testing.assert_allclose(dh[3:], 0.0, atol=1e-5)


def test_hold_never_leaves_the_floor():
    _, states = _run("hold")
    assert not any(s.airborne for s in states) and any(s.flight for s in states)
    assert not any(s.fallen for s in states)


def test_preview_takeoff_velocity_is_the_ballistic_one():
    # A rigid ballistic reference (no tuck, no crouch): its CoM is the pelvis parabola, so the
    # chord formula v0 = (c(td) - c(air)) / T + g T / 2 must give the parabola's velocity at
    # the first airborne frame exactly.
    model = sim.build_pinocchio()
    data = model.createData()
    base = R.nominal_joint_pos()
    z0 = -_sole_lift(model, data, base)
    vz, vx, n_air = 1.3, 0.4, 26  # m/s, m/s, frames of the arc (lands at t = 2 vz / g = 0.265 s)
    frames = []
    for t in range(60):
        s = min(max(t - 10, 0), n_air) / FPS
        z = max(z0, z0 + vz * s - 0.5 * GRAVITY * s * s)
        frames.append(np.concatenate([[vx * s, 0.0, z], [1, 0, 0, 0], base]))
    tr = Tracker(flight="jump", level_takeoff=False)  # the v5 cap (0.8 m/s) leaves vx = 0.4 uncapped
    tr.reset(frames[0])
    tr.set_preview(frames)
    assert len(tr.jumps) == 1
    j = tr.jumps[0]
    s_air = (j["air"] - 10) / FPS
    # 1e-4 m/s: the reference clean-up re-solves the ankles of feet near the floor, which moves the CoM by microns
    np.testing.assert_allclose(j["v0"], [vx, 0.0, vz - GRAVITY * s_air], atol=1e-4)
    assert j["air"] < j["td"] <= j["land"]


def test_unknown_flight_mode_is_a_config_error():
    with pytest.raises(ConfigError):
        Tracker(flight="fly")


def test_eval_clips_takes_the_flight_mode_and_rejects_an_unknown_one(tmp_path, capsys):
    from examples.tracker.eval_clips import main

    assert main(["--option", "flight=fly", "--motions", str(tmp_path)]) == 2
    assert "flight must be one of hold, jump" in capsys.readouterr().err
    # a known mode passes the option check and stops only at the (empty) motions folder
    assert main(["--option", "flight=jump", "--motions", str(tmp_path / "missing")]) == 2
    assert "not found" in capsys.readouterr().err


def test_foot_force_sensor_reads_the_robot_weight():
    # The touchdown sensor (MuJoCo contact normal forces per foot): standing at rest, the
    # two feet carry the whole weight (oracle: Pinocchio's total mass) and each a good part of it.
    frames, _ = jump_reference()
    tr = Tracker(flight="jump")
    tr.reset(frames[0])
    for f in frames[:10]:
        tr.step(f)
    mass = sum(i.mass for i in tr.pin_model.inertias)
    forces = tr._foot_forces()
    assert forces.min() > 0.3 * mass * GRAVITY
    np.testing.assert_allclose(forces.sum(), mass * GRAVITY, rtol=0.05)


def _arm_swing_reference():
    """The synthetic jump with both arms swung forward-up by 1.2 rad through the push (frames 40-50).

    An arm swing puts pitch momentum into the reference's push; a robot that copies it
    leaves the floor pitching."""
    frames, air = jump_reference()
    idx = {n: i for i, n in enumerate(sim.joint_names())}
    out = []
    for t, f in enumerate(frames):
        f = f.copy()
        s = float(np.clip((t - 40) / 10, 0.0, 1.0))
        for side in ("left", "right"):
            f[7 + idx[f"{side}_shoulder_pitch_joint"]] -= 1.2 * (0.5 - 0.5 * np.cos(np.pi * s))
        out.append(f)
    return out, air


def _takeoff_tilt_momentum(**options) -> float:
    """|L_xy| (N m s) of the robot at its first airborne QP tick on the arm-swing jump."""
    import pinocchio as pin

    record = []
    frames, _ = _arm_swing_reference()
    tr, states = _run("jump", record, frames=frames, **options)
    assert record, "the robot never took off"
    q, v, _, _ = record[0]
    d = tr.pin_model.createData()
    return float(np.linalg.norm(pin.computeCentroidalMomentum(tr.pin_model, d, q, v).angular[:2]))


def test_level_takeoff_leaves_the_floor_without_roll_or_pitch_momentum():
    # Roll/pitch momentum cannot change in the air: what the push leaves with, the robot
    # tumbles with. The level takeoff (W_ANG_LEVEL on the roll/pitch rows) must remove the
    # arm swing's pitch momentum that the v5 push (weight 200) lets through (0.45 N m s measured).
    level = _takeoff_tilt_momentum()
    assert level < 0.15  # N m s (0.07 measured)
    assert _takeoff_tilt_momentum(level_takeoff=False) > 3 * level


def test_landing_on_the_takeoff_stance_centres_the_feet_under_the_com():
    # land_on_takeoff: in the robot's flight the feet targets keep the takeoff stance's spread
    # but are centred under the CoM (plus the capture offset c_dot / omega once falling).
    import pinocchio as pin

    record = []
    tr, states = _run("jump", record)
    assert record and not any(s.fallen for s in states)
    q, v, target, _ = record[0]
    d = tr.pin_model.createData()
    c = pin.centerOfMass(tr.pin_model, d, q, v)
    dc = d.vcom[0]
    mid = target.foot_pos[:, :2].mean(axis=0)
    expect = c[:2] if dc[2] >= 0.0 else None
    assert expect is not None  # the first airborne tick is still rising
    np.testing.assert_allclose(mid, expect, atol=1e-9)
    assert all(np.allclose(R[:, 2], [0.0, 0.0, 1.0]) for R in target.foot_rot)  # flat feet


def test_flights_followed_counts_reference_flights_the_robot_was_airborne_in():
    from examples.tracker.tracker import TrackResult

    ref = np.zeros(40, bool)
    ref[5:10] = ref[20:25] = ref[35:38] = True  # three reference flights
    air = np.zeros(40, bool)
    air[12] = True  # 2 frames after the first flight ends: followed (slack 3)
    air[30] = True  # 5 frames after the second: not followed
    air[33] = True  # 2 frames before the third: followed
    res = TrackResult(None, {}, {}, np.zeros(40), np.zeros((40, 2), bool), np.zeros(40, bool), 0, 0.0, air, ref)
    assert res.flights_followed() == (2, 3)
    assert res.flights_followed(slack=0) == (0, 3)
    assert TrackResult(None, {}, {}, np.zeros(3), None, None, 0, 0.0).flights_followed() == (0, 0)


def _real_clip(name):
    import os
    from pathlib import Path

    motions = Path(os.environ.get("FLOWGUARD_MOTIONS", Path(__file__).resolve().parents[1].parent / "shared" / "motions"))
    path = motions / f"{name}.npz"
    if not path.is_file():
        pytest.skip(f"real clip {path} not found (set FLOWGUARD_MOTIONS)")
    return R.load_clip(str(path))


def test_real_jump_clip_is_jumped_landed_and_held_without_torque_clipping():
    # asap_jump_forward_level4 (a tuning clip; v5 "jump" fell at frame 153): the v6 jump leaves
    # the floor in the reference's first flight, lands and stays up, and no torque sample is
    # clipped. Without the compliant landing the touchdown clips the torque.
    from examples.tracker.tracker import track

    clip = _real_clip("asap_jump_forward_level4")
    res = track(clip, flight="jump")
    assert res.success and res.qp_failures == 0
    assert res.flights_followed()[0] >= 1 and res.airborne_frames >= 5  # 12 measured
    assert res.metrics.torque_saturation_rate == 0.0
    stiff = track(clip, flight="jump", soft_landing=False)
    assert stiff.metrics.torque_saturation_rate > 0.0
