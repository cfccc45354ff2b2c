"""The student's distribution-matching term (`train.py --student-dmd`, distribution_matching.py)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from examples.safeflow.distribution_matching import DistributionMatcher, end_point
from examples.safeflow.reflow import reflow_loss
from safeflow_parts import student_case


class GaussianField(nn.Module):
    """The exact rectified-flow velocity of data N(mu, s^2 I) from N(0, I) noise: the clean end point
    E[x1 | x_u] = mu + u s^2 / (u^2 s^2 + (1 - u)^2) (x_u - u mu), v = (E[x1 | x_u] - x_u) / (1 - u)."""

    def __init__(self, mu: torch.Tensor, s: float):
        super().__init__()
        self.mu = nn.Parameter(mu.clone())  # a parameter, so the field can also serve as a (fixed, lr 0) fake
        self.s2 = s * s

    def forward(self, x, u, hist, text, text_mask=None, hist_mask=None):
        u = u[:, None]
        mean = self.mu + u * self.s2 / (u ** 2 * self.s2 + (1 - u) ** 2) * (x - u * self.mu)
        return (mean - x) / (1 - u)


class SmallField(nn.Module):
    """An MLP velocity field v(x, u) (the history and text are ignored): the fake field of the toy."""

    def __init__(self, dim: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim + 1, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, dim))

    def forward(self, x, u, hist, text, text_mask=None, hist_mask=None):
        return self.net(torch.cat([x, u[:, None]], 1))


def test_end_point_of_the_exact_gaussian_field_is_the_posterior_mean():
    mu = torch.tensor([1.0, -2.0])
    field = GaussianField(mu, 0.5)
    x_u = torch.tensor([[0.3, 0.1], [2.0, -1.0]])
    u = torch.tensor([0.25, 0.8])
    var = u ** 2 * 0.25 + (1 - u) ** 2
    expected = mu + (u * 0.25 / var)[:, None] * (x_u - u[:, None] * mu)
    torch.testing.assert_close(end_point(field, x_u, u, None, None), expected)
    # CFG 1 -> 1 is the conditional field itself (guided_cfg_velocity skips the unconditional pass)
    torch.testing.assert_close(end_point(field, x_u, u, None, None, cfg=(1.0, 1.0)), expected)


def test_a_fake_field_equal_to_the_teacher_gives_no_gradient():
    mu = torch.tensor([1.0, -2.0])
    teacher = GaussianField(mu, 0.5)
    matcher = DistributionMatcher(teacher, teacher, cfg=(1.0, 1.0), lr=0.0)  # lr 0: the fake stays the teacher
    x = torch.randn(64, 2, requires_grad=True)
    loss = matcher.student_loss(x, None, None)
    loss.backward()
    assert loss.item() == 0.0 and float(x.grad.abs().max()) == 0.0


def test_samples_moved_by_distribution_matching_alone_reach_the_teachers_distribution():
    """Particles start far from the teacher's N(mu, 0.3^2): the KL gradient (teacher end point against a
    fake field fitted to the particles) must carry their mean to mu and their spread towards 0.3. With
    the sign of g flipped they run away from mu."""
    torch.manual_seed(0)
    mu = torch.tensor([2.0, -1.0])
    teacher = GaussianField(mu, 0.3)
    x = torch.randn(256, 2).requires_grad_(True)
    fake_init = SmallField(2)
    matcher = DistributionMatcher(teacher, fake_init, cfg=(1.0, 1.0), lr=2e-3, fake_steps=2)
    opt = torch.optim.Adam([x], lr=0.05)
    start = float((x.detach().mean(0) - mu).norm())
    for _ in range(150):
        opt.zero_grad()
        matcher.student_loss(x, None, None).backward()
        opt.step()
    end_mean = float((x.detach().mean(0) - mu).norm())
    spread = float(x.detach().std(0).mean())
    assert start > 2.0 and end_mean < 0.1, (start, end_mean)  # measured 0.015 (start 2.2)
    assert 0.25 < spread < 0.5, spread  # measured 0.37: from 1.0 towards the teacher's 0.3
    assert math.isfinite(matcher.last["fake"]) and math.isfinite(matcher.last["student"])


def test_the_matcher_refuses_no_fake_updates_or_an_empty_time_range():
    teacher = GaussianField(torch.zeros(2), 1.0)
    with pytest.raises(ValueError):
        DistributionMatcher(teacher, SmallField(2), fake_steps=0)
    with pytest.raises(ValueError):
        DistributionMatcher(teacher, SmallField(2), u_range=(0.5, 0.5))


class _Recording(DistributionMatcher):
    def student_loss(self, x, hist, text):
        self.seen = (x.detach().clone(), hist)
        return super().student_loss(x, hist, text)


def test_reflow_loss_adds_exactly_the_weighted_matching_term_on_the_one_step_samples():
    m, z0, z1, hist, text = student_case()
    torch.manual_seed(7)
    plain = reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.5)
    matcher = _Recording(m.flow, m.flow, cfg=(3.0, 2.0))
    torch.manual_seed(7)
    zero = reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.5, matcher=matcher, dmd_weight=0.0)
    assert zero.item() == plain.item() and math.isnan(matcher.last["student"])  # weight 0: not consulted
    torch.manual_seed(7)
    torch.rand(len(z0))  # reflow_loss's times u
    one_step = torch.rand(len(z0)) < 0.5  # its own draw of the u = 0 rows under the same seed
    assert 2 <= int(one_step.sum()) < len(z0)
    torch.manual_seed(7)
    with_dmd = reflow_loss(m.reflow, z0, z1, hist, text, u0_frac=0.5, matcher=matcher, dmd_weight=0.3)
    assert with_dmd.item() == pytest.approx(plain.item() + 0.3 * matcher.last["student"], rel=1e-6)
    seen_x, seen_hist = matcher.seen
    with torch.no_grad():  # the samples judged are the one-step samples z0 + v(z0, 0) of those rows
        expected = z0[one_step] + m.reflow(z0[one_step], torch.zeros(int(one_step.sum())), hist[one_step], text[one_step])
    torch.testing.assert_close(seen_x, expected)
    torch.testing.assert_close(seen_hist, hist[one_step], rtol=0, atol=0)


@pytest.mark.parametrize("extra", [["--student-dmd", "-0.1"], ["--dmd-lr", "0"], ["--dmd-fake-steps", "0"]])
def test_train_refuses_a_negative_matching_weight_a_zero_rate_or_no_fake_steps(tmp_path, capsys, extra):
    from examples.safeflow import train

    with pytest.raises(SystemExit) as exc:
        train.main(["--out", str(tmp_path / "out"), *extra])
    assert exc.value.code == 2 and "--student-dmd" in capsys.readouterr().err
