"""The Unitree G1 (29 DoF) in MuJoCo and Pinocchio, built from one URDF string.

Both engines read the *same* preprocessed ``g1_29dof_rev_1_0.urdf`` from
example-robot-data, so masses, inertias, joint axes and the joint order agree by
construction (checked in ``tests/test_tracker.py``). Preprocessing drops every
visual and every mesh collision: the only contacts are the four sole spheres
per foot that the URDF itself declares (r = 5 mm, at x in [-0.05, 0.12] m,
y = +-0.025..0.03 m, z = -0.03 m in the ankle-roll frame). Falls are detected
from the pelvis height, so body/ground mesh contacts add cost without changing
any metric, and the model needs no mesh files.

Quaternions: MuJoCo's free joint stores ``w, x, y, z``; Pinocchio's free flyer
stores ``x, y, z, w``. :func:`mj_to_pin_q` / :func:`pin_to_mj_q` convert.
MuJoCo's free-joint linear velocity is in the world frame and its angular
velocity in the body frame; Pinocchio's are both in the body (local) frame;
:func:`mj_to_pin_v` converts.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path

import numpy as np

N_JOINTS = 29
PHYSICS_DT = 0.002  # s, 500 Hz

# Reflected rotor inertia (armature) per motor type, kg m^2, from
# HybridRobotics/whole_body_tracking (BeyondMimic) robots/g1.py, commit dcecabd:
# ARMATURE_5020, ARMATURE_7520_14, ARMATURE_7520_22, ARMATURE_4010. The ankle
# and waist roll/pitch are driven by two 5020 motors through a linkage, hence 2x.
_A5020, _A7520_14, _A7520_22, _A4010 = 0.003609725, 0.010177520, 0.025101925, 0.00425
_ARMATURE_BY_SUFFIX = {
    "hip_pitch": _A7520_14, "hip_yaw": _A7520_14, "waist_yaw": _A7520_14,
    "hip_roll": _A7520_22, "knee": _A7520_22,
    "ankle_pitch": 2 * _A5020, "ankle_roll": 2 * _A5020,
    "waist_roll": 2 * _A5020, "waist_pitch": 2 * _A5020,
    "shoulder_pitch": _A5020, "shoulder_roll": _A5020, "shoulder_yaw": _A5020,
    "elbow": _A5020, "wrist_roll": _A5020, "wrist_pitch": _A4010, "wrist_yaw": _A4010,
}
# Passive joint damping, N m s/rad. Menagerie's unitree_g1/g1.xml (commit 95659f9)
# sets damping 0.5 on every joint; we keep that value but not its frictionloss 0.1,
# which the inverse-dynamics model cannot represent (values quoted from that file,
# read offline; no download).
JOINT_DAMPING = 0.5

# Sole contact points (ankle-roll frame, m), the URDF's four collision spheres
# lowered by their 5 mm radius so that z = 0 is the sole surface.
SOLE_POINTS = np.array(
    [[-0.05, 0.025, -0.035], [-0.05, -0.025, -0.035], [0.12, 0.03, -0.035], [0.12, -0.03, -0.035]]
)
FOOT_FRAMES = ("left_ankle_roll_link", "right_ankle_roll_link")


def urdf_path() -> Path:
    """Path of ``g1_29dof_rev_1_0.urdf`` (``$FLOWGUARD_G1_URDF`` or example-robot-data's)."""
    from flowguard.robot import default_g1_urdf

    return default_g1_urdf()


@lru_cache(maxsize=1)
def urdf_string() -> str:
    """The URDF without visuals and mesh collisions (sphere collisions kept)."""
    text = urdf_path().read_text()
    text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    text = re.sub(r"<collision>(?:(?!</collision>).)*?<mesh[^>]*/>.*?</collision>", "", text, flags=re.S)
    return text


def joint_names() -> list[str]:
    """The 29 actuated joints in URDF order (the motion clips' column order)."""
    return re.findall(r'<joint name="([^"]+)" type="revolute"', urdf_string())


def armature() -> np.ndarray:
    """(29,) armature per joint, kg m^2, in :func:`joint_names` order."""
    out = []
    for name in joint_names():
        key = name.replace("left_", "").replace("right_", "").replace("_joint", "")
        out.append(_ARMATURE_BY_SUFFIX[key])
    return np.asarray(out)


def effort_limits() -> np.ndarray:
    """(29,) URDF effort limits, N m."""
    text = urdf_string()
    out = []
    for name in joint_names():
        block = re.search(rf'<joint name="{name}".*?</joint>', text, flags=re.S).group(0)
        out.append(float(re.search(r'effort="([^"]+)"', block).group(1)))
    return np.asarray(out)


def build_mujoco():
    """MuJoCo model: free-floating pelvis, floor, motors clipped at effort limits.

    Returns:
        ``mujoco.MjModel`` with ``nq = 36`` (free joint first), ``nu = 29``.
    """
    import mujoco

    spec = mujoco.MjSpec.from_string(urdf_string())
    spec.option.timestep = PHYSICS_DT
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.body("pelvis").add_freejoint(name="floating_base_joint")
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
        friction=[1.0, 0.005, 0.0001], contype=0, conaffinity=2,
    )
    arm = armature()
    lim = effort_limits()
    for i, name in enumerate(joint_names()):
        j = spec.joint(name)
        j.armature = arm[i]
        j.damping = [JOINT_DAMPING, 0.0, 0.0]  # MuJoCo 4: (linear, ...) coefficients
        spec.add_actuator(
            name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrllimited=1, ctrlrange=[-lim[i], lim[i]],
        )
    for g in spec.geoms:
        if g.name != "floor":
            # Sole spheres touch only the floor (no self-collision between feet).
            g.contype, g.conaffinity = 2, 0
    model = spec.compile()
    return model


def build_pinocchio():
    """Pinocchio model of the same URDF with a free flyer and the same armature.

    Returns:
        ``pinocchio.Model`` with ``nq = 36`` (xyz, quat xyzw, 29 joints), ``nv = 35``.
    """
    import pinocchio as pin

    model = pin.buildModelFromXML(urdf_string(), pin.JointModelFreeFlyer())
    model.armature[6:] = armature()
    return model


def mj_to_pin_q(qpos: np.ndarray) -> np.ndarray:
    """MuJoCo ``qpos`` (wxyz) -> Pinocchio ``q`` (xyzw)."""
    q = np.array(qpos, dtype=np.float64)
    q[3:7] = qpos[[4, 5, 6, 3]]
    return q


def pin_to_mj_q(q: np.ndarray) -> np.ndarray:
    """Pinocchio ``q`` (xyzw) -> MuJoCo ``qpos`` (wxyz)."""
    qpos = np.array(q, dtype=np.float64)
    qpos[3:7] = q[[6, 3, 4, 5]]
    return qpos


def _quat_wxyz_to_mat(qw: np.ndarray) -> np.ndarray:
    w, x, y, z = qw
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def mj_to_pin_v(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """MuJoCo ``qvel`` (world linear, local angular) -> Pinocchio ``v`` (local, local)."""
    v = np.array(qvel, dtype=np.float64)
    R = _quat_wxyz_to_mat(qpos[3:7])
    v[0:3] = R.T @ qvel[0:3]
    return v


def pin_to_mj_v(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pinocchio ``v`` -> MuJoCo ``qvel``."""
    qvel = np.array(v, dtype=np.float64)
    R = _quat_wxyz_to_mat(q[[6, 3, 4, 5]])
    qvel[0:3] = R @ v[0:3]
    return qvel
