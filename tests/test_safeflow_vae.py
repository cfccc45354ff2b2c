"""The motion VAE's training objective (`examples.safeflow.vae.vae_loss`) against an independent float64 oracle."""

from __future__ import annotations

import torch

from examples.safeflow.vae import MotionVAE, vae_loss


def test_vae_loss_is_the_weighted_mean_error_plus_beta_times_the_summed_kl():
    """rec = mean over batch, frames and features of w_f (dec - x)^2; kl = batch mean of the sum over latent
    dimensions of KL(N(mu, exp(lv)) || N(0, 1)) (torch.distributions, not our formula); loss = rec + beta kl."""
    torch.manual_seed(0)
    vae = MotionVAE(latent_dim=5, hidden=16).double()
    window = torch.randn(3, 10, 56, dtype=torch.float64)
    weight = torch.rand(56, dtype=torch.float64) + 0.5
    noise = torch.randn(3, 5, dtype=torch.float64)
    for beta in (0.0, 1e-3, 1e-5, 2.0):
        loss, rec, kl, dec = vae_loss(vae, window, weight, beta, noise=noise)
        mu, lv = vae.encode(window)
        z = mu + (0.5 * lv).exp() * noise
        expected_dec = vae.decode(window[:, :2], z)
        expected_rec = (weight * (expected_dec - window[:, 2:]) ** 2).sum() / (3 * 8 * 56)
        q = torch.distributions.Normal(mu, (0.5 * lv).exp())
        p = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
        expected_kl = torch.distributions.kl_divergence(q, p).sum(1).mean()
        assert torch.allclose(dec, expected_dec)
        assert torch.allclose(rec, expected_rec, rtol=1e-12)
        assert torch.allclose(kl, expected_kl, rtol=1e-10)
        assert torch.allclose(loss, expected_rec + beta * expected_kl, rtol=1e-12)


def test_a_smaller_beta_lets_the_latent_carry_more():
    """Fitted on one batch, a lower KL weight ends with a larger KL (more information in z) and a smaller
    reconstruction error: the trade the --vae-beta option sets. Every row has the same history, so the
    future can only come through z."""
    window = torch.randn(64, 10, 56, generator=torch.Generator().manual_seed(2))
    window[:, :2] = 0.0
    weight = torch.ones(56)
    results = {}
    for beta in (1e-1, 1e-4):
        torch.manual_seed(0)
        vae = MotionVAE(latent_dim=8, hidden=32)
        opt = torch.optim.Adam(vae.parameters(), 3e-3)
        g = torch.Generator().manual_seed(1)
        for _ in range(150):
            loss, *_ = vae_loss(vae, window, weight, beta, noise=torch.randn(64, 8, generator=g))
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            _, rec, kl, _ = vae_loss(vae, window, weight, beta, noise=torch.zeros(64, 8))
        results[beta] = (rec.item(), kl.item())
    assert results[1e-4][1] > 2 * results[1e-1][1]
    assert results[1e-4][0] < results[1e-1][0]
