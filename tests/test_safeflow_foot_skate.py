"""The foot-skating loss on the student's sample (``guidance.FootSkate``, ``train.py --student-skate``):
analytic cases on the G1's own kinematics (a planted, a sliding and a lifted pose), its gradient,
and its place in ``reflow_loss``."""

import numpy as np
import pytest
import torch

from examples.safeflow.data import SOLE_BELOW_ANKLE
from examples.safeflow.fk import G1Kinematics, quat_wxyz_to_matrix
from examples.safeflow.guidance import FootSkate

F = 8  # future frames after the 2 history frames


@pytest.fixture(scope="module")
def kin():
    return G1Kinematics()


def _frames(kin, speed_xy=(0.0, 0.0), lift: float = 0.0, fps: float = 50.0):
    """(q, root, rpy) of 10 frames of the zero pose whose soles touch the floor (+ ``lift`` m),
    the pelvis translating at ``speed_xy`` m/s."""
    q = torch.zeros(1, 10, 29)
    with torch.no_grad():
        _, p = kin(q[0, :1], torch.zeros(1, 3), quat_wxyz_to_matrix(torch.tensor([[1.0, 0, 0, 0]])))
    ankle = p[0, kin.link_index["left_ankle_roll_link"], 2]
    t = torch.arange(10.0) / fps
    root = torch.zeros(1, 10, 3)
    root[0, :, 0], root[0, :, 1] = speed_xy[0] * t, speed_xy[1] * t
    root[..., 2] = SOLE_BELOW_ANKLE - ankle + lift
    return q, root, torch.zeros(1, 10, 3)


def test_planted_feet_do_not_skate(kin):
    assert float(FootSkate(kin)(*_frames(kin))) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("speed", [(0.5, 0.0), (0.0, -0.3), (0.3, 0.4)])
def test_a_sliding_pose_pays_its_speed_above_the_tolerance_on_both_feet_every_frame(kin, speed):
    got = float(FootSkate(kin, speed_tol=0.1)(*_frames(kin, speed)))
    want = 2 * F * (np.hypot(*speed) - 0.1) ** 2
    assert got == pytest.approx(want, rel=2e-3)


def test_lifted_feet_move_freely_and_contact_fades_in_linearly(kin):
    sk = FootSkate(kin, speed_tol=0.1, contact_height=0.05)
    assert float(sk(*_frames(kin, (0.5, 0.0), lift=0.06))) == pytest.approx(0.0, abs=1e-6)   # a flight
    half = float(sk(*_frames(kin, (0.5, 0.0), lift=0.025)))                                  # half-way up
    assert half == pytest.approx(0.5 * 2 * F * 0.4 ** 2, rel=2e-3)
    assert float(sk(*_frames(kin, (0.09, 0.0)))) == pytest.approx(0.0, abs=1e-6)            # below tolerance


def test_the_gradient_is_the_analytic_one(kin):
    """At a constant 0.5 m/s slide each interior frame enters two equal displacements with opposite
    signs (zero net gradient); the last frame's forward position gets 2 feet x 2 (v - tol) x fps."""
    q, root, rpy = _frames(kin, (0.5, 0.0))
    root = root.clone().requires_grad_(True)
    FootSkate(kin, speed_tol=0.1)(q, root, rpy).sum().backward()
    g = root.grad[0, :, 0]
    assert float(g[-1]) == pytest.approx(2 * 2 * 0.4 * 50, rel=2e-3)
    assert float(g[1]) == pytest.approx(-2 * 2 * 0.4 * 50, rel=2e-3)  # the last history frame starts the first step
    assert g[2:-1].abs().max() < 1e-2 and float(g[0]) == 0.0           # the first history frame does not count


class _ForwardDecoder:
    """decode_latent: the pelvis moves z[:, 0] m forward per frame (feature 5), the pose and height
    held at the history's (features 7 and 10:33 from the history's last frame)."""

    feat_mean = torch.zeros(56)
    feat_std = torch.ones(56)

    def decode_latent(self, hist, z):
        f = hist[:, -1:].repeat(1, F, 1).clone()
        f[..., 5] = z[:, None, 0]
        return f


def test_reflow_loss_adds_the_skate_of_the_students_decoded_sample(kin):
    from examples.safeflow.reflow import reflow_loss

    class Field(torch.nn.Module):
        def forward(self, z, u, hist, text, *a):
            return torch.zeros_like(z)

    q, root, rpy = _frames(kin)
    hist = torch.zeros(1, 2, 56)
    hist[..., 7] = root[0, 0, 2]
    hist[..., 1] = 0.0
    cond = {"hist": hist, "hist_q": q[:, :2], "hist_root": root[:, :2], "hist_rpy": rpy[:, :2]}
    z0 = torch.tensor([[0.01, 0.0]])  # 0.01 m per frame = 0.5 m/s
    args = (Field(), z0, torch.zeros(1, 2), hist, torch.zeros(1, 384))
    base = reflow_loss(*args, u0_frac=1.0)
    got = reflow_loss(*args, u0_frac=1.0, decoder=_ForwardDecoder(), skate=FootSkate(kin), skate_weight=0.5, cost_cond=cond)
    assert float(got - base) == pytest.approx(0.5 * 2 * F * 0.4 ** 2, rel=5e-3)
    off = reflow_loss(*args, u0_frac=1.0, decoder=_ForwardDecoder(), skate=FootSkate(kin), skate_weight=0.0, cost_cond=cond)
    assert torch.allclose(off, base)


def test_least_skating_keeps_each_actions_cleanest_share():
    from examples.safeflow.reflow import least_skating

    skate = torch.tensor([5.0, 1.0, 3.0, 2.0, 0.1, 0.4, 9.0, 0.2])
    action = np.array(["walk", "walk", "walk", "walk", "squat", "squat", "squat", "squat"])
    keep = least_skating(skate, action, 0.5)
    # per action, not over the pool: the whole pool's cleanest half would be squats only
    assert keep.tolist() == [False, True, False, True, True, False, False, True]
    assert least_skating(skate, action, 1.0).all()


def test_pair_skate_decodes_each_teacher_sample_after_its_history(kin):
    from examples.safeflow.reflow import pair_skate

    q, root, rpy = _frames(kin)
    hist = torch.zeros(3, 2, 56)
    hist[..., 7] = root[0, 0, 2]
    cond = {"hist": hist, "hist_q": q[:, :2].repeat(3, 1, 1), "hist_root": root[:, :2].repeat(3, 1, 1),
            "hist_rpy": rpy[:, :2].repeat(3, 1, 1)}
    z1 = torch.tensor([[0.0], [0.01], [0.004]])  # 0, 0.5 and 0.2 m/s forward
    got = pair_skate(_ForwardDecoder(), FootSkate(kin), cond, z1, batch=2)
    want = torch.tensor([0.0, 2 * F * 0.4 ** 2, 2 * F * 0.1 ** 2])
    assert torch.allclose(got, want, rtol=5e-3, atol=1e-5)


def test_vae_foot_error_is_zero_for_the_true_future_and_the_squared_shift_in_cm(kin):
    """train.foot_error: a decoded future whose first root step is 1 cm longer puts both soles 1 cm
    off on all 8 frames (1 cm^2); a knee bend moves one sole only, by the FK of the URDF chain."""
    from examples.safeflow.train import foot_error

    rng = np.random.default_rng(0)
    fut = torch.zeros(2, F, 56)
    fut[..., 7] = 0.78
    fut[..., 10:33] = torch.from_numpy(rng.normal(size=(2, 1, 23)) * 0.1).float()
    fut[..., 5] = 0.01
    assert torch.allclose(foot_error(kin, fut, fut), torch.zeros(2))
    shifted = fut.clone()
    shifted[:, 0, 5] += 0.01
    assert torch.allclose(foot_error(kin, shifted, fut), torch.ones(2), rtol=1e-3)
    bent = fut.clone()
    bent[..., 10 + 3] += 0.2  # the left knee
    e = foot_error(kin, bent, fut)
    assert torch.all(e > 1.0) and torch.all(e < 400.0)
