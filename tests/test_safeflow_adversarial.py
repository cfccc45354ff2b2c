"""The student's adversarial term (`train.py --student-adv`): a conditional critic on decoded segments."""

from __future__ import annotations

import math

import pytest
import torch

from examples.safeflow.adversarial import Adversary, SegmentCritic
from examples.safeflow.reflow import reflow_loss
from safeflow_parts import student_case


def _segments(n: int, seed: int, shift: float = 0.0):
    g = torch.Generator().manual_seed(seed)
    fut = torch.randn(n, 8, 56, generator=g) * 0.3 + shift
    return fut, torch.randn(n, 2, 56, generator=g), torch.randn(n, 384, generator=g)


def test_the_critic_learns_to_tell_teacher_segments_from_student_segments():
    torch.manual_seed(0)
    adv = Adversary(SegmentCritic(hidden=64), lr=1e-3)
    real, hist, text = _segments(128, 1, shift=0.5)
    fake = _segments(128, 2, shift=-0.5)[0]
    start = adv.critic_loss(real, fake, hist, text).item()
    assert abs(start - 2 * math.log(2)) < 0.2  # an untrained critic cannot tell them apart
    for _ in range(200):
        adv.student_loss(real, fake, hist, text)
    assert adv.critic_loss(real, fake, hist, text).item() < 0.5 * start
    # and it tells them apart the right way round: real segments score higher
    with torch.no_grad():
        assert adv.critic(real, hist, text).mean() > adv.critic(fake, hist, text).mean() + 1.0


def test_the_student_loss_pulls_fake_segments_towards_the_teachers_and_leaves_no_critic_gradient():
    torch.manual_seed(0)
    adv = Adversary(SegmentCritic(hidden=64), lr=1e-3)
    real, hist, text = _segments(128, 1, shift=0.5)
    fake0 = _segments(128, 2, shift=-0.5)[0]
    for _ in range(200):
        adv.student_loss(real, fake0, hist, text)
    fake = fake0.clone().requires_grad_(True)
    adv.student_loss(real, fake, hist, text).backward()
    # a descent step on the student's loss moves its segments towards the teacher's
    assert float((-fake.grad * (real.mean(0) - fake0.mean(0))).sum()) > 0
    adv.opt.zero_grad()
    loss = adv.student_loss(real, fake0.clone().requires_grad_(True), hist, text)
    for p in adv.critic.parameters():
        p.grad = None
    loss.backward()
    assert all(p.grad is None for p in adv.critic.parameters())  # the student's backward reaches no critic weight
    assert all(p.requires_grad for p in adv.critic.parameters())  # and the critic still trains


def test_reflow_loss_adds_exactly_the_weighted_critic_term_on_the_one_step_rows():
    m, z0, z1, hist, text = student_case()
    torch.manual_seed(7)
    plain = reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.5, decoder=m)
    adv = Adversary(SegmentCritic(hidden=32))
    torch.manual_seed(7)
    zero = reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.5, decoder=m, adversary=adv, adv_weight=0.0)
    assert zero.item() == plain.item() and math.isnan(adv.last["student"])  # weight 0: the critic is not consulted
    torch.manual_seed(7)
    with_adv = reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.5, decoder=m, adversary=adv, adv_weight=0.3)
    assert with_adv.item() == pytest.approx(plain.item() + 0.3 * adv.last["student"], rel=1e-6)
    # only the u = 0 rows (the samples NFE 1 deploys) are judged: with none, the critic is not consulted
    adv2 = Adversary(SegmentCritic(hidden=32))
    reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.0, decoder=m, adversary=adv2, adv_weight=0.3)
    assert math.isnan(adv2.last["student"])


@pytest.mark.parametrize("extra", [["--student-adv", "-0.1"], ["--adv-lr", "0"]])
def test_train_refuses_a_negative_adversarial_weight_or_a_zero_critic_rate(tmp_path, capsys, extra):
    from examples.safeflow import train

    with pytest.raises(SystemExit) as exc:
        train.main(["--out", str(tmp_path / "out"), *extra])
    assert exc.value.code == 2 and "--student-adv" in capsys.readouterr().err


class _Recording(Adversary):
    def student_loss(self, real, fake, hist, text):
        self.seen = (real, hist)
        return super().student_loss(real, fake, hist, text)


def test_the_critic_judges_the_one_step_rows_against_the_teachers_decoded_segments_of_the_same_rows():
    m, z0, z1, hist, text = student_case()
    torch.manual_seed(7)
    torch.rand(len(z0))  # reflow_loss's times u
    one_step = torch.rand(len(z0)) < 0.5  # reflow_loss's own draw under the same seed
    assert 2 <= int(one_step.sum()) < len(z0)
    adv = _Recording(SegmentCritic(hidden=32))
    torch.manual_seed(7)
    reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.5, decoder=m, adversary=adv, adv_weight=0.3)
    real, seen_hist = adv.seen
    with torch.no_grad():
        expected = m.decode_latent(hist[one_step], z1[one_step])
    torch.testing.assert_close(real, expected)
    torch.testing.assert_close(seen_hist, hist[one_step], rtol=0, atol=0)


def test_the_spectral_critic_stays_near_1_lipschitz_while_it_trains_and_the_plain_one_does_not():
    real, hist, text = _segments(128, 1, shift=0.5)
    fake = _segments(128, 2, shift=-0.5)[0]
    bound = {}
    for spectral in (True, False):
        torch.manual_seed(0)
        adv = Adversary(SegmentCritic(hidden=64, spectral=spectral), lr=1e-3)
        for _ in range(200):
            adv.student_loss(real, fake, hist, text)
        adv.critic.eval()
        with torch.no_grad():  # the product of the layers' largest singular values bounds D's Lipschitz constant
            bound[spectral] = math.prod(float(torch.linalg.matrix_norm(layer.weight, 2))
                                        for layer in adv.critic.net if isinstance(layer, torch.nn.Linear))
    assert bound[True] <= 1.25  # power iteration lags the trained weights a little
    assert bound[False] > 1.5
