"""Tests of flowguard.robot: the G1 data files, from_urdf, FK, the derivations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flowguard.errors import RobotModelError
from flowguard.robot import RobotSpec, SphereModel, default_g1_urdf

pin = pytest.importorskip("pinocchio")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def g1():
    return RobotSpec.g1()


def test_g1_loads_consistent_limits(g1):
    assert g1.n_joints == 29
    assert g1.joint_names[0] == "left_hip_pitch_joint" and g1.joint_names[-1] == "right_wrist_yaw_joint"
    assert (g1.q_min < g1.q_max).all() and (g1.v_max > 0).all() and (g1.a_max > 0).all()
    assert ((g1.nominal_q >= g1.q_min) & (g1.nominal_q <= g1.q_max)).all()
    assert 0.70 < g1.nominal_root_pos[2] < 0.80  # Unitree spawns the knees-bent pose at 0.76 m
    with pytest.raises(ValueError):
        g1.q_min[0] = 0.0  # read-only


def test_g1_matches_urdf(g1):
    """The shipped TOML equals a fresh derivation from the URDF (regenerate if this fails)."""
    fresh = RobotSpec.from_urdf(default_g1_urdf(), nominal_q=dict(zip(g1.joint_names, g1.nominal_q)))
    assert fresh.joint_names == g1.joint_names
    np.testing.assert_allclose(fresh.q_min, g1.q_min, atol=1e-6)
    np.testing.assert_allclose(fresh.q_max, g1.q_max, atol=1e-6)
    np.testing.assert_allclose(fresh.v_max, g1.v_max)
    np.testing.assert_allclose(fresh.effort_max, g1.effort_max)
    model = g1.model()
    assert model.nq == 36 and model.nv == 35


def test_acceleration_derivation_single_pendulum(tmp_path):
    """effort * (M^-1)_jj on a free-floating two-body URDF equals the analytic reduced inertia."""
    urdf = tmp_path / "two.urdf"
    urdf.write_text("""<robot name="two">
  <link name="base"><inertial><mass value="2"/><origin xyz="0 0 0"/>
    <inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="arm"><inertial><mass value="1e-9"/><origin xyz="0 0 0"/>
    <inertia ixx="0.05" iyy="0.05" izz="0.05" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
    <origin xyz="0 0 0"/><limit lower="-1" upper="1" effort="10" velocity="5"/></joint>
</robot>""")
    spec = RobotSpec.from_urdf(urdf, armature=[0.01])
    # both bodies spin about the same axis through their CoMs: reduced inertia I1 I2 / (I1 + I2) + armature
    i_red = 1.0 / (1.0 / 0.1 + 1.0 / 0.05)
    # armature adds to the joint diagonal of M before inversion
    M = np.array([[0.15, 0.05], [0.05, 0.05 + 0.01]])
    expected = 10.0 * np.linalg.inv(M)[1, 1]
    assert spec.a_max[0] == pytest.approx(expected, rel=1e-6)
    assert spec.a_max[0] > 10.0 / (0.05 + 0.01) and spec.a_max[0] < 10.0 / (i_red + 0.01) * 1.01
    assert spec.q_min[0] == -1 and spec.v_max[0] == 5 and spec.effort_max[0] == 10


def test_fk_quaternion_order(g1):
    """Root quaternion is w, x, y, z in flowguard and converted for Pinocchio."""
    q = g1.nominal_q
    p0 = g1.fk(q, ["left_ankle_roll_link"])[0]
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)  # 90 deg about z
    p1 = g1.fk(q, ["left_ankle_roll_link"], root_pos=[1, 0, 0], root_quat_wxyz=[c, 0, 0, s])[0]
    np.testing.assert_allclose(p1, [1 - p0[1], p0[0], p0[2]], atol=1e-9)


def test_missing_limits_dir_raises(tmp_path):
    with pytest.raises(RobotModelError, match="g1_29dof.toml"):
        RobotSpec.g1(tmp_path)


def test_env_override(tmp_path, monkeypatch):
    monkeypatch.setenv("FLOWGUARD_G1_LIMITS", str(tmp_path))
    with pytest.raises(RobotModelError):
        RobotSpec.g1()


def test_sphere_model_schema(g1):
    sm = g1.spheres
    assert isinstance(sm, SphereModel)
    assert len(sm.pairs) == 14 and sm.margin == pytest.approx(0.03)
    assert sm.radii.min() >= 0.03 and sm.radii.max() <= 0.10
    model = g1.model()
    assert all(model.existFrame(link) for link in sm.links)


def test_bad_sphere_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('margin = 0.03\n[[sphere]]\nname="a"\nlink="pelvis"\nradius=0.1\n[[pair]]\na="a"\nb="zzz"\n')
    with pytest.raises(RobotModelError, match="malformed"):
        SphereModel.from_toml(p)


def test_allowed_pairs_cover_adjacent(g1):
    assert ("left_hip_pitch_link", "pelvis_contour_link") in g1.allowed_pairs
    assert ("pelvis_contour_link", "torso_link") in g1.allowed_pairs  # through the geometry-less waist links
    assert ("left_knee_link", "right_knee_link") not in g1.allowed_pairs
