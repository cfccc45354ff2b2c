"""Rollout (scheduled-sampling) training of the velocity field against exposure bias (DART, TextOp).

At deployment every history after the first is the model's *own* output, re-encoded from the
executed frames. Trained only on ground-truth histories, the field never learns what to do from
the slightly-off states it visits itself, and its streamed rollouts wander off the data (median
history distance 4.0 normalised units from the nearest training history, against 0.12 between
training histories: ``results/diagnosis_round2.txt``), where the text no longer steers anything.

DART's remedy, implemented here: take a chain of consecutive primitives of one real clip
(windows at frames s, s + 8, s + 16, ...), sample the first ``d`` primitives with the current
model from the ground-truth history, build the next history from the sampled frames exactly as
:meth:`SafeFlowGenerator.make_cond` builds it at deployment (re-encoded features, contacts by
forward kinematics), and train the field on (that history, the clip's *true* next future): the
target latent is re-encoded from (predicted history, true future), so the field learns to steer
back onto the data from its own states.

Sampling every training row would triple the step cost on a CPU, so rollout windows come from a
pool regenerated every ``refresh`` steps with the model as it is then (slightly stale, as in
scheduled sampling with a lagged sampler).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .data import T_FUT, T_HIST, Windows
from .features import CONTACT_HEIGHT, CONTACT_SPEED, INCREMENTAL, decode, euler_zyx_to_quat
from .fk import G1Kinematics, quat_wxyz_to_matrix
from .flow import condition_row
from .generator import integrate

__all__ = ["chain_starts", "next_history", "RolloutPool", "vae_rollout_windows"]


def chain_starts(win: Windows, usable: np.ndarray, depth: int) -> np.ndarray:
    """Rows r whose windows r, r + 8, ..., r + 8 * depth are real windows of one clip, all usable.

    Real-clip windows are stored clip by clip with stride 1 (:func:`data.make_windows`), so row
    r + 8 starts 8 frames after row r when both belong to the same clip; synthetic windows
    (onsets, stands) have no successor.
    """
    n = len(win.clip_ids)
    real = (win.clip_ids >= 0) & usable
    if win.synthetic_onset is not None:
        real &= ~win.synthetic_onset
    ok = real.copy()
    for j in range(1, depth + 1):
        nxt = np.zeros(n, bool)
        lo = n - T_FUT * j
        if lo > 0:
            nxt[:lo] = real[T_FUT * j:] & (win.clip_ids[T_FUT * j:] == win.clip_ids[:lo])
        ok &= nxt
    return np.flatnonzero(ok)


def next_history(fut: torch.Tensor, kin: G1Kinematics, fps: float) -> torch.Tensor:
    """The next primitive's history (B, 2, 56), unnormalised, from sampled future features (B, 8, 56).

    Mirrors deployment, where the history is re-encoded from the executed frames
    (:func:`features.history_features`): roll and pitch projected onto the unit circle, joint
    deltas recomputed from the two frames' angles, contacts from forward kinematics (ankle below
    ``CONTACT_HEIGHT`` and slower than ``CONTACT_SPEED``), and the first frame's increments copied
    from the second's.
    """
    h = fut[:, -T_HIST:].clone()
    B = h.shape[0]
    q, root, rpy = decode(h, torch.zeros(B), torch.zeros(B, 2))
    h[..., 0], h[..., 1] = rpy[..., 0].sin(), rpy[..., 0].cos() - 1
    h[..., 2], h[..., 3] = rpy[..., 1].sin(), rpy[..., 1].cos() - 1
    h[:, 1, 33:56] = h[:, 1, 10:33] - h[:, 0, 10:33]
    R = quat_wxyz_to_matrix(euler_zyx_to_quat(rpy.reshape(-1, 3)))
    _, p = kin(q.reshape(-1, 29), root.reshape(-1, 3), R)
    feet = p[:, [kin.link_index["left_ankle_roll_link"], kin.link_index["right_ankle_roll_link"]]].reshape(B, 2, 2, 3)
    speed = (feet[:, 1] - feet[:, 0]).norm(dim=-1) * fps           # (B, 2 feet), frame 1 vs frame 0
    contact = (feet[..., 2] < CONTACT_HEIGHT) & (speed[:, None] < CONTACT_SPEED)
    h[..., 8:10] = contact.to(h.dtype)
    h[:, 0, INCREMENTAL] = h[:, 1, INCREMENTAL]
    return h


@dataclass
class RolloutPool:
    """Rollout training windows: (predicted history, true future) pairs from chains of real clips.

    Args:
        model: the SafeFlowModel being trained (its ``flow`` samples, its VAE decodes).
        fn: (N, 10, 56) normalised windows; ``prompt_ids`` (N, K) as in :class:`data.Windows`.
        starts: per depth d (1..max), the chain starts of :func:`chain_starts`.
        weights: (N,) sampling weights of the windows (the chain's *last* window's weight is used).
        clock: (N,) the windows' prompt clocks (:class:`data.Windows`) for a clocked field, else None.
    """

    model: torch.nn.Module
    kin: G1Kinematics
    fn: torch.Tensor
    prompt_ids: np.ndarray
    emb: torch.Tensor
    starts: dict
    weights: np.ndarray
    fps: float
    nfe: int = 5
    cfg: tuple = (5.0, 3.0)
    clock: torch.Tensor | None = None

    def _text(self, rows: np.ndarray, rng: np.random.Generator, pick_prompts) -> torch.Tensor:
        text = self.emb[pick_prompts(self.prompt_ids[rows], rng)]
        return condition_row(text, None if self.clock is None else self.clock[torch.from_numpy(rows)])

    def generate(self, n: int, rng: np.random.Generator, pick_prompts) -> tuple:
        """n rollout windows: (windows (n, 10, 56) normalised, condition rows (n, 384 [+ 1]), depth (n,))."""
        m = self.model
        depths = rng.integers(1, max(self.starts) + 1, size=n)
        wins, texts, ds = [], [], []
        for d in np.unique(depths):
            k = int((depths == d).sum())
            cand = self.starts[int(d)]
            w = self.weights[cand + T_FUT * int(d)]
            rows = cand[rng.choice(len(cand), size=k, p=w / w.sum())]
            hist = self.fn[rows, :T_HIST]
            for j in range(int(d)):
                text = self._text(rows + T_FUT * j, rng, pick_prompts)
                z0 = torch.randn(k, m.config["latent_dim"])
                cond = {"hist": hist, "text": text, "cfg": torch.tensor([list(self.cfg)]).expand(k, 2)}
                z = integrate(m, m.flow, z0, cond, self.nfe)  # the flow variant's sampler, unguided
                with torch.no_grad():
                    fut = m.decode_latent(hist, z) * m.feat_std + m.feat_mean
                    hist = (next_history(fut, self.kin, self.fps) - m.feat_mean) / m.feat_std
            last = rows + T_FUT * int(d)
            wins.append(torch.cat([hist, self.fn[last, T_HIST:]], 1))
            texts.append(self._text(last, rng, pick_prompts))
            ds.append(np.full(k, d))
        return torch.cat(wins), torch.cat(texts), np.concatenate(ds)


def vae_rollout_windows(vae, fn: torch.Tensor, rows: np.ndarray, depth: int, kin: G1Kinematics, fps: float,
                        feat_mean: torch.Tensor, feat_std: torch.Tensor) -> torch.Tensor:
    """The VAE's own rollout windows (k, 10, 56), normalised: for chain starts ``rows`` (:func:`chain_starts`
    at ``depth``), the VAE streams ``depth`` primitives from the true history as deployed in the autoregressive
    round trip (latent = posterior mean of (own history, true next 8 frames), history rebuilt by
    :func:`next_history`), and the window pairs that history with the clip's *true* next future. Trained on
    them, the VAE learns to return a clip's motion from the slightly-off histories it produces itself (DART
    rollout-trains its VAE so); computed without gradient, like the flow's rollout pool."""
    hist = fn[rows, :T_HIST]
    with torch.no_grad():
        for j in range(depth):
            window = torch.cat([hist, fn[rows + T_FUT * j, T_HIST:]], 1)
            mu, _ = vae.encode(window)
            fut = vae.decode(hist, mu) * feat_std + feat_mean
            hist = (next_history(fut, kin, fps) - feat_mean) / feat_std
    return torch.cat([hist, fn[rows + T_FUT * depth, T_HIST:]], 1)
