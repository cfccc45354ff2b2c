"""Reference motions for the tracker: clip loading, 50 fps resampling, ground alignment, nominal pose.

A reference is a dict ``joint_pos (T, 29) rad, root_pos (T, 3) m,
root_quat_wxyz (T, 4), fps`` (the ``/work/shared/motions`` npz layout).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flowguard.errors import InputValidationError

from . import sim

CONTROL_FPS = 50.0



def validate(ref: dict) -> dict:
    """Check shapes and finiteness; returns float64 copies.

    Raises:
        InputValidationError: wrong keys, shapes, non-finite values or fps <= 0.
    """
    try:
        jp = np.asarray(ref["joint_pos"], dtype=np.float64)
        rp = np.asarray(ref["root_pos"], dtype=np.float64)
        rq = np.asarray(ref["root_quat_wxyz"], dtype=np.float64)
        fps = float(ref["fps"])
    except KeyError as e:
        raise InputValidationError(f"reference is missing key {e}; need joint_pos, root_pos, root_quat_wxyz, fps") from e
    T = jp.shape[0] if jp.ndim == 2 else -1
    if jp.ndim != 2 or jp.shape[1] != sim.N_JOINTS or T < 1:
        raise InputValidationError(f"joint_pos must be (T>=1, 29); got {jp.shape}")
    if rp.shape != (T, 3) or rq.shape != (T, 4):
        raise InputValidationError(f"root_pos/root_quat_wxyz must be ({T}, 3)/({T}, 4); got {rp.shape}/{rq.shape}")
    if not (np.all(np.isfinite(jp)) and np.all(np.isfinite(rp)) and np.all(np.isfinite(rq)) and np.isfinite(fps) and fps > 0):
        raise InputValidationError("reference holds NaN/inf or fps <= 0; clean the motion before tracking")
    n = np.linalg.norm(rq, axis=1, keepdims=True)
    if np.any(n < 1e-6):
        raise InputValidationError("root_quat_wxyz has a zero quaternion")
    return {"joint_pos": jp, "root_pos": rp, "root_quat_wxyz": rq / n, "fps": fps}


def load_clip(path: str | Path) -> dict:
    """Load an npz clip (``allow_pickle=False``) and validate it."""
    with np.load(path, allow_pickle=False) as d:
        ref = {k: d[k] for k in ("joint_pos", "root_pos", "root_quat_wxyz", "fps")}
    return validate(ref)


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot).clip(-1, 1)
    th = np.arccos(dot)
    s = np.sin(th)
    small = s < 1e-6
    w0 = np.where(small, 1 - u, np.sin((1 - u) * th) / np.where(small, 1, s))
    w1 = np.where(small, u, np.sin(u * th) / np.where(small, 1, s))
    out = w0[:, None] * q0 + w1[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def resample(ref: dict, fps: float = CONTROL_FPS) -> dict:
    """Resample to ``fps`` (linear for positions and joints, slerp for the root)."""
    ref = validate(ref)
    T = ref["joint_pos"].shape[0]
    if T == 1 or abs(ref["fps"] - fps) < 1e-9:
        return {**ref, "fps": fps}
    dur = (T - 1) / ref["fps"]
    t = np.arange(int(np.floor(dur * fps + 1e-9)) + 1) / fps
    s = t * ref["fps"]
    i0 = np.minimum(np.floor(s).astype(int), T - 2)
    u = s - i0
    lerp = lambda x: x[i0] * (1 - u)[:, None] + x[i0 + 1] * u[:, None]  # noqa: E731
    return {
        "joint_pos": lerp(ref["joint_pos"]),
        "root_pos": lerp(ref["root_pos"]),
        "root_quat_wxyz": _slerp(ref["root_quat_wxyz"][i0], ref["root_quat_wxyz"][i0 + 1], u),
        "fps": fps,
    }


def sole_heights(ref: dict, model=None) -> np.ndarray:
    """(T, 2) lowest sole-point height of the left/right foot per frame, m."""
    import pinocchio as pin

    model = model or sim.build_pinocchio()
    data = model.createData()
    fids = [model.getFrameId(n) for n in sim.FOOT_FRAMES]
    out = np.zeros((ref["joint_pos"].shape[0], 2))
    for t in range(out.shape[0]):
        q = frame_to_pin_q(ref["root_pos"][t], ref["root_quat_wxyz"][t], ref["joint_pos"][t])
        pin.framesForwardKinematics(model, data, q)
        for k, fid in enumerate(fids):
            M = data.oMf[fid]
            out[t, k] = np.min((M.rotation @ sim.SOLE_POINTS.T).T[:, 2] + M.translation[2])
    return out


def ground_align(ref: dict, percentile: float = 5.0, model=None) -> dict:
    """Shift z so the lowest foot touches the floor.

    The floor is the ``percentile``-th percentile of the per-frame lowest sole point,
    not the minimum, so that a few frames dipping below the floor (known quirk of
    ``gmt_crouchwalk_stand``, ``gmt_kick_walk``) do not lift the whole clip.
    """
    h = sole_heights(ref, model).min(axis=1)
    dz = float(np.percentile(h, percentile))
    rp = ref["root_pos"].copy()
    rp[:, 2] -= dz
    return {**ref, "root_pos": rp}


def frame_to_pin_q(root_pos, root_quat_wxyz, joint_pos) -> np.ndarray:
    """One frame -> Pinocchio (36,) configuration (quaternion xyzw)."""
    w, x, y, z = root_quat_wxyz
    return np.concatenate([root_pos, [x, y, z, w], joint_pos])


def nominal_joint_pos() -> np.ndarray:
    """(29,) nominal standing pose of :meth:`flowguard.RobotSpec.g1` (flowguard/robots/g1/g1_29dof.toml),
    in the simulator's joint order."""
    from flowguard.robot import RobotSpec

    spec = RobotSpec.g1()
    pose = dict(zip(spec.joint_names, np.asarray(spec.nominal_q, dtype=float)))
    return np.array([pose[n] for n in sim.joint_names()])


def nominal_reference(seconds: float, fps: float = CONTROL_FPS) -> dict:
    """A ground-aligned reference that holds the nominal pose for ``seconds``."""
    T = max(1, int(round(seconds * fps)))
    jp = np.tile(nominal_joint_pos(), (T, 1))
    rp = np.tile([0.0, 0.0, 0.8], (T, 1))
    rq = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    return ground_align({"joint_pos": jp, "root_pos": rp, "root_quat_wxyz": rq, "fps": fps}, percentile=0.0)


PLANT_HEIGHT = 0.04  # m, feet this close to the floor at reset are planted on it
FLAT_FULL_HEIGHT = 0.03  # m, sole height below which a foot is laid fully flat
FLAT_NONE_HEIGHT = 0.08  # m, sole height above which the reference ankle is kept


def flatten_feet(model, data, q: np.ndarray) -> np.ndarray:
    """Lay the feet of one reference configuration flat when they are near the floor.

    Retargeted mocap tilts feet that stand on the floor by 5-15 deg (measured on the
    asap_ and gmt_ clips); a robot copying that would stand on an edge. For each foot
    the ankle pitch/roll that make the sole horizontal given the shank are solved in
    closed form and blended in with weight 1 below 3 cm sole height, 0 above 8 cm.

    Args:
        model, data: Pinocchio model/data from :func:`sim.build_pinocchio`.
        q: (36,) Pinocchio configuration.

    Returns:
        (36,) configuration with corrected ankle angles (same root).
    """
    import pinocchio as pin

    q = q.copy()
    pin.framesForwardKinematics(model, data, q)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for side, frame in zip(("left", "right"), sim.FOOT_FRAMES):
        M = data.oMf[model.getFrameId(frame)]
        h = float(np.min((M.rotation @ sim.SOLE_POINTS.T)[2] + M.translation[2]))
        w = np.clip((FLAT_NONE_HEIGHT - h) / (FLAT_NONE_HEIGHT - FLAT_FULL_HEIGHT), 0.0, 1.0)
        if w == 0.0:
            continue
        jp = model.getJointId(f"{side}_ankle_pitch_joint")
        jr = model.getJointId(f"{side}_ankle_roll_joint")
        R_parent = data.oMi[model.parents[jp]].rotation @ model.jointPlacements[jp].rotation
        a = R_parent.T[:, 2]  # world z in the ankle-pitch parent frame
        # Ry(p) Rx(r) e_z = (cos r sin p, -sin r, cos r cos p) must equal a.
        roll = -np.arcsin(np.clip(a[1], -1, 1))
        pitch = np.arctan2(a[0], a[2])
        ip, ir = model.joints[jp].idx_q, model.joints[jr].idx_q
        q[ip] = (1 - w) * q[ip] + w * np.clip(pitch, lo[ip], hi[ip])
        q[ir] = (1 - w) * q[ir] + w * np.clip(roll, lo[ir], hi[ir])
    return q


def plant_feet(model, data, q: np.ndarray, max_height: float = PLANT_HEIGHT, iters: int = 100) -> np.ndarray:
    """Move each foot whose sole is below ``max_height`` (m) flat onto z = 0 by leg IK.

    Used once at reset so the robot does not start on one foot while the other
    hovers a centimetre above the floor (frequent in retargeted clips). The pelvis
    pose is kept; each leg's 6 joints are solved by damped least squares.

    Args:
        q: (36,) Pinocchio configuration, already ground-aligned.

    Returns:
        (36,) configuration.
    """
    import pinocchio as pin

    q = q.copy()
    pin.framesForwardKinematics(model, data, q)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for side, frame in zip(("left", "right"), sim.FOOT_FRAMES):
        fid = model.getFrameId(frame)
        M = data.oMf[fid]
        h = float(np.min((M.rotation @ sim.SOLE_POINTS.T)[2] + M.translation[2]))
        if h > max_height:
            continue
        yaw = np.arctan2(M.rotation[1, 0], M.rotation[0, 0])
        target = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, yaw), np.array([*M.translation[:2], -sim.SOLE_POINTS[0, 2]]))
        first = model.joints[model.getJointId(f"{side}_hip_pitch_joint")]
        iq, iv = first.idx_q, first.idx_v
        for _ in range(iters):
            pin.framesForwardKinematics(model, data, q)
            err = pin.log6(data.oMf[fid].actInv(target)).vector
            if np.linalg.norm(err) < 1e-6:
                break
            J = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL)[:, iv: iv + 6]
            # Strong damping and a step cap: standing legs are nearly straight (singular).
            dq = np.linalg.solve(J.T @ J + 1e-5 * np.eye(6), J.T @ err)
            dq *= min(1.0, 0.02 / max(np.abs(dq).max(), 1e-12))
            q[iq: iq + 6] = np.clip(q[iq: iq + 6] + dq, lo[iq: iq + 6], hi[iq: iq + 6])
    return q
