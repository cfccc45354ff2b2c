"""Distribution matching for the NFE-1 student: the teacher's velocity against a field fitted to the student.

The pair regression asks the one-step student for the teacher's end point z1 = T(z0 | c) of each noise
z0. Where T jumps between modes as z0 moves (a squat started now or one segment later), a smooth student
lands between them, and the share of noises that start the action shrinks. Distribution matching
distillation (DMD, Yin et al. 2024; DMD2, 2024) instead compares *distributions* of end points under one
condition: the student's samples x are noised to x_u = u x + (1 - u) n, and two fields predict their
clean end point, the teacher's (the distribution the student should have) and a "fake" field trained
online on the student's own samples (the distribution it has). Their difference is the gradient of the
KL divergence between the two, so the student moves its samples where the teacher's distribution has
more mass than its own, whatever noise produced them; the rows' pair regression stays beside it (DMD's
anchor against mode collapse).

In this rectified flow's convention (u = 0 noise, u = 1 data, v ~ data - noise) the end point predicted
from x_u is x_u + (1 - u) v(x_u, u).
"""

from __future__ import annotations

import copy

import torch

from .flow import FlowEnsemble, VelocityField, guided_cfg_velocity


def end_point(field, x_u: torch.Tensor, u: torch.Tensor, hist, text, cfg: tuple | None = None) -> torch.Tensor:
    """The clean end point x_u + (1 - u) v(x_u, u) a field predicts; ``cfg`` (start, end): its
    classifier-free-guided velocity (flow.guided_cfg_velocity), None: the conditional one."""
    if cfg is None:
        v = field(x_u, u, hist, text)
    else:
        B = x_u.shape[0]
        v = guided_cfg_velocity(field, x_u, u, hist, text, torch.full((B,), float(cfg[0])), torch.full((B,), float(cfg[1])))
    return x_u + (1 - u)[:, None] * v


class DistributionMatcher:
    """The teacher (frozen, CFG ``cfg``) and the fake field (a copy of ``fake_init``, trained here).

    :meth:`student_loss` first fits the fake field ``fake_steps`` times to the student's detached samples
    (the flow-matching loss on straight paths from fresh noise), then returns
    0.5 mean((x - sg(x - g))^2) with g = (x1_fake - x1_teacher) / mean|x - x1_teacher| per row (DMD's
    normalisation): its gradient on x is g / numel, the KL direction scaled to the rows' own distance.
    """

    def __init__(self, teacher: VelocityField | FlowEnsemble, fake_init: VelocityField, cfg: tuple = (3.0, 2.0),
                 lr: float = 1e-4, fake_steps: int = 1, u_range: tuple = (0.02, 0.98)):
        if fake_steps < 1 or not 0.0 <= u_range[0] < u_range[1] <= 1.0:
            raise ValueError("fake_steps must be >= 1 and u_range a sub-interval of [0, 1]")
        self.teacher, self.cfg, self.fake_steps, self.u_range = teacher, tuple(cfg), fake_steps, u_range
        self.fake = copy.deepcopy(fake_init)
        for p in self.fake.parameters():
            p.requires_grad_(True)
        self.opt = torch.optim.Adam(self.fake.parameters(), lr)
        self.last = {"fake": float("nan"), "student": float("nan")}

    def _times(self, n: int) -> torch.Tensor:
        lo, hi = self.u_range
        return lo + (hi - lo) * torch.rand(n)

    def fake_loss(self, x: torch.Tensor, hist, text) -> torch.Tensor:
        """Flow matching of the fake field on samples ``x`` (detached): straight paths from fresh noise."""
        n = torch.randn_like(x)
        u = self._times(len(x))
        x_u = u[:, None] * x + (1 - u[:, None]) * n
        return ((self.fake(x_u, u, hist, text) - (x - n)) ** 2).mean()

    def student_loss(self, x: torch.Tensor, hist, text) -> torch.Tensor:
        self.fake.train()
        for _ in range(self.fake_steps):
            self.opt.zero_grad()
            loss_f = self.fake_loss(x.detach(), hist, text)
            loss_f.backward()
            self.opt.step()
        with torch.no_grad():
            self.fake.eval()
            n = torch.randn_like(x)
            u = self._times(len(x))
            x_u = u[:, None] * x + (1 - u[:, None]) * n
            real = end_point(self.teacher, x_u, u, hist, text, self.cfg)
            fake = end_point(self.fake, x_u, u, hist, text)
            scale = (x - real).abs().mean(1, keepdim=True).clamp_min(1e-4)
            g = (fake - real) / scale
            target = x - g
        loss = 0.5 * ((x - target) ** 2).mean()
        self.last = {"fake": loss_f.item(), "student": loss.detach().item()}
        return loss
