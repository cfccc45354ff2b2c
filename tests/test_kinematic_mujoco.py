"""The convex self-collision screen against MuJoCo's own contacts on the same URDF.

MuJoCo is an independent implementation (its own URDF import, hulls, kinematics and
narrow phase), so agreement on hand-built poses, on a small random sample and in the
forward kinematics checks the pose mapping and the hull construction of the screen.
The full study is ``python g1_limits/agreement.py``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio")
pytest.importorskip("coal")
mujoco = pytest.importorskip("mujoco")

from flowguard.kinematic import KinematicScreen  # noqa: E402
from flowguard.robot import RobotSpec, collision_geometry, convex_collision_model  # noqa: E402

AGREEMENT = Path(__file__).resolve().parents[1] / "g1_limits" / "agreement.py"


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("g1_agreement", AGREEMENT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def g1():
    return RobotSpec.g1()


@pytest.fixture(scope="module")
def mj(study, g1):
    return study.mujoco_model(g1)


@pytest.fixture(scope="module")
def screen(g1):
    return KinematicScreen(g1, checks=("self_collision",), collision="convex")


def pose(g1, **joints):
    q = g1.nominal_q.copy()
    for k, v in joints.items():
        q[g1.joint_names.index(k + "_joint")] = v
    return q


HAND_BUILT = {  # name -> (joint offsets from nominal, a link every colliding pair set must touch or None)
    "nominal": ({}, None),
    "forearm_through_torso": (dict(left_shoulder_roll=-1.2, left_elbow=1.5, left_shoulder_pitch=-0.6), "torso_link"),
    "knees_crossed": (dict(left_hip_roll=-0.5, right_hip_roll=0.5), "knee"),
}


@pytest.mark.parametrize("name", list(HAND_BUILT))
def test_hand_built_poses_agree_pair_by_pair(name, study, g1, mj, screen):
    joints, link = HAND_BUILT[name]
    q = pose(g1, **joints)[None]
    ours = study.convex_pairs(screen, q)[0]
    theirs = set(study.mujoco_pairs(g1, mj, q)[0])
    assert ours == theirs, f"convex-only {ours - theirs}, MuJoCo-only {theirs - ours}"
    if link is None:
        assert not ours
    else:
        assert ours and any(link in a or link in b for a, b in ours), ours


def test_random_poses_agree_pair_by_pair(study, g1, mj, screen):
    """Poses around the nominal one: many collide, and both sides name the same pairs."""
    rng = np.random.default_rng(3)
    qs = np.clip(g1.nominal_q + rng.normal(0, 0.5, (40, g1.n_joints)), g1.q_min, g1.q_max)
    ours = study.convex_pairs(screen, qs)
    theirs = [set(h) for h in study.mujoco_pairs(g1, mj, qs)]
    assert sum(bool(s) for s in theirs) >= 5  # the sample must exercise the collision path
    diff = {t: (o - m, m - o) for t, (o, m) in enumerate(zip(ours, theirs)) if o != m}
    assert not diff, f"pose: (convex-only, MuJoCo-only) {diff}"


def test_body_poses_match_pinocchio(g1, mj):
    """Same joint order, root quaternion w first: every body frame agrees to 1e-9."""
    import pinocchio as pin

    rng = np.random.default_rng(0)
    q = rng.uniform(g1.q_min, g1.q_max)
    root_pos = np.array([0.3, -0.2, 0.8])
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)  # w, x, y, z; a non-identity root catches xyzw/wxyz swaps
    d = mujoco.MjData(mj)
    d.qpos[:3], d.qpos[3:7], d.qpos[7:] = root_pos, quat, q
    mujoco.mj_kinematics(mj, d)
    model = g1.model()
    data = model.createData()
    pin.framesForwardKinematics(model, data, g1.full_configuration(q, root_pos, quat))
    for b in range(1, mj.nbody):
        oMf = data.oMf[model.getFrameId(mj.body(b).name)]
        np.testing.assert_allclose(oMf.translation, d.xpos[b], atol=1e-9, err_msg=mj.body(b).name)
        np.testing.assert_allclose(oMf.rotation, d.xmat[b].reshape(3, 3), atol=1e-9, err_msg=mj.body(b).name)


def test_screen_meshes_are_true_convex_hulls(g1):
    """Each mesh becomes its hull: exactly the vertices scipy's Qhull keeps.

    A mesh merely relabelled as convex (Coal's buildConvexRepresentation) keeps all its
    vertices and fails the count; GJK then climbs its non-convex graph and misses contacts.
    """
    from scipy.spatial import ConvexHull

    gm, *_ = convex_collision_model(g1)
    raw = collision_geometry(g1.model(), g1.resolved_urdf())
    n_mesh = 0
    for g, r in zip(gm.geometryObjects, raw.geometryObjects):
        if not hasattr(r.geometry, "vertices"):
            continue
        n_mesh += 1
        v = np.asarray(r.geometry.vertices())
        pts = np.asarray(g.geometry.points())
        ref = v[ConvexHull(v).vertices]
        assert pts.shape == ref.shape, g.name
        np.testing.assert_allclose(pts[np.lexsort(pts.T)], ref[np.lexsort(ref.T)], atol=1e-12, err_msg=g.name)
    assert n_mesh >= 20
