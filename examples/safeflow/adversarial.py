"""A distribution-level term for the NFE-1 student: a conditional critic on decoded segments.

The pair regression asks the one-step student to reproduce the teacher's end point z1 = T(z0 | c)
for each noise z0. Where T jumps between modes as z0 moves (a squat started now or a little
later), a smooth student is pulled onto the ramp between them: a shallow squat, a step that does
not stop. No regression target says "that in-between segment is not one the teacher makes"; a
critic does (adversarial diffusion distillation, Sauer et al. 2023). :class:`SegmentCritic` tells the
teacher's decoded 8 frames from the student's, given the two history frames and the text, and the
student pays the non-saturating generator loss on its own decoded one-step samples.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.functional import softplus
from torch.nn.utils.parametrizations import spectral_norm

from .data import T_FUT, T_HIST
from .features import FEAT_DIM


class SegmentCritic(nn.Module):
    """D(future, history, text) -> (B,) logits: decoded normalised future (B, T_FUT, 56), history
    (B, T_HIST, 56), text embedding (B, 384). Spectrally normalised layers keep D Lipschitz, so its
    gradient to the student stays bounded (the usual GAN stabiliser; no gradient penalty needed)."""

    def __init__(self, text_dim: int = 384, hidden: int = 512, spectral: bool = True):
        super().__init__()
        width = (T_FUT + T_HIST) * FEAT_DIM + text_dim
        norm = spectral_norm if spectral else (lambda layer: layer)  # plain: a stronger, unbounded critic
        self.net = nn.Sequential(
            norm(nn.Linear(width, hidden)), nn.LeakyReLU(0.2),
            norm(nn.Linear(hidden, hidden)), nn.LeakyReLU(0.2),
            norm(nn.Linear(hidden, 1)),
        )

    def forward(self, fut: torch.Tensor, hist: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([fut.flatten(1), hist.flatten(1), text], 1)).squeeze(1)


def critic_loss(critic: SegmentCritic, real, fake, hist, text) -> torch.Tensor:
    """mean(softplus(-D(real))) + mean(softplus(D(fake))): the logistic loss of telling them apart."""
    return softplus(-critic(real, hist, text)).mean() + softplus(critic(fake, hist, text)).mean()


class Adversary:
    """The critic and its optimiser; :meth:`student_loss` first updates the critic once on the
    teacher's segments (real) against the student's (detached), then returns the student's
    non-saturating loss mean(softplus(-D(fake))) under the updated critic."""

    def __init__(self, critic: SegmentCritic, lr: float = 2e-4):
        self.critic = critic
        self.opt = torch.optim.Adam(critic.parameters(), lr, betas=(0.5, 0.999))
        self.last = {"critic": float("nan"), "student": float("nan")}

    def critic_loss(self, real, fake, hist, text) -> torch.Tensor:
        """:func:`critic_loss` of this adversary's critic."""
        return critic_loss(self.critic, real, fake, hist, text)

    def student_loss(self, real, fake, hist, text) -> torch.Tensor:
        self.critic.train()
        self.opt.zero_grad()
        loss_d = self.critic_loss(real.detach(), fake.detach(), hist, text)
        loss_d.backward()
        self.opt.step()
        for p in self.critic.parameters():  # the student's backward must not leave gradients here
            p.requires_grad_(False)
        try:
            loss_g = softplus(-self.critic(fake, hist, text)).mean()
        finally:
            for p in self.critic.parameters():
                p.requires_grad_(True)
        self.last = {"critic": loss_d.item(), "student": loss_g.detach().item()}
        return loss_g
