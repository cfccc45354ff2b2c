"""The SafeFlow generator's torch FK and CoM against Pinocchio (float64)."""

import numpy as np
import pytest
import torch

from examples.safeflow.fk import G1Kinematics, g1_urdf_path, quat_wxyz_to_matrix

pin = pytest.importorskip("pinocchio")


@pytest.fixture(scope="module")
def models():
    kin = G1Kinematics(dtype=torch.float64)
    model = pin.buildModelFromUrdf(str(g1_urdf_path()), pin.JointModelFreeFlyer())
    return kin, model, model.createData()


def test_joint_order_matches_pinocchio(models):
    kin, model, _ = models
    assert list(kin.joint_names) == [model.names[i] for i in range(2, model.njoints)]
    assert kin.total_mass == pytest.approx(sum(i.mass for i in model.inertias), abs=1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_link_positions_and_com_match_pinocchio(models, seed):
    kin, model, data = models
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.lowerPositionLimit[7:], model.upperPositionLimit[7:])
    root = rng.normal(size=3)
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    full = np.concatenate([root, quat[[1, 2, 3, 0]], q])
    pin.forwardKinematics(model, data, full)
    pin.updateFramePlacements(model, data)
    com = pin.centerOfMass(model, data, full)
    R, p = kin(torch.tensor(q), torch.tensor(root), quat_wxyz_to_matrix(torch.tensor(quat)))
    for i, name in enumerate(kin.links):
        frame = data.oMf[model.getFrameId(name)]
        np.testing.assert_allclose(p[i].numpy(), frame.translation, atol=1e-5)
        np.testing.assert_allclose(R[i].numpy(), frame.rotation, atol=1e-6)
    np.testing.assert_allclose(kin.com(R, p).numpy(), com, atol=1e-5)


def test_com_gradient_matches_finite_differences(models):
    kin = models[0]
    q = torch.tensor(np.random.default_rng(3).uniform(-0.5, 0.5, (2, 29)), requires_grad=True)

    def f(x):
        R, p = kin(x)
        return kin.com(R, p)

    assert torch.autograd.gradcheck(f, (q,), eps=1e-6, atol=1e-6)


def test_wrong_joint_count_is_rejected(models):
    from flowguard.errors import RobotModelError

    with pytest.raises(RobotModelError):
        models[0](torch.zeros(3, 28, dtype=torch.float64))
