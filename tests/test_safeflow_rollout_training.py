"""Rollout training of the reference generator: the history it builds from sampled frames is the
one deployment builds, and its chains of primitives are consecutive frames of one clip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from examples.safeflow.data import FPS, T_FUT, T_HIST, Windows, default_motions_dir, load_clips
from examples.safeflow.features import decode, encode, euler_zyx_to_quat, foot_contacts, history_features
from examples.safeflow.fk import G1Kinematics
from examples.safeflow.rollout_training import chain_starts, next_history

MOTIONS = default_motions_dir()
needs_motions = pytest.mark.skipif(not (MOTIONS / "labels.tsv").exists(),
                                   reason=f"no G1 clips at {MOTIONS} (set FLOWGUARD_MOTIONS)")


@pytest.fixture(scope="module")
def kin():
    return G1Kinematics()


def _deployment_history(fut: np.ndarray, kin, yaw0=0.3, xy0=(1.0, -2.0)) -> np.ndarray:
    """The oracle: decode the 8 sampled frames to world frames (as SafeFlowGenerator.sample does)
    and re-encode the last two with history_features (as make_cond does)."""
    q, root, rpy = decode(torch.from_numpy(fut)[None].float(), torch.tensor([yaw0]), torch.tensor([xy0]))
    q, root, rpy = q[0].double().numpy(), root[0].double().numpy(), rpy[0].double().numpy()
    quat = euler_zyx_to_quat(rpy)
    return history_features(kin, q[-T_HIST:], root[-T_HIST:], quat[-T_HIST:], FPS)


@needs_motions
def test_next_history_is_the_history_deployment_re_encodes_from_the_executed_frames(kin):
    clips = load_clips(MOTIONS, kin)
    rng = np.random.default_rng(0)
    futs = []
    for c in rng.choice(clips, size=6, replace=False):
        f = encode(c.joint_pos, c.root_pos, c.root_quat, foot_contacts(kin, c.joint_pos, c.root_pos, c.root_quat, FPS))
        s = int(rng.integers(1, len(f) - T_FUT))
        fut = f[s:s + T_FUT].copy()
        # a sampled future is never exactly consistent: off-circle roll/pitch features and joint
        # deltas that disagree with the angles, as a network's output would be
        fut[:, 0:4] *= 1.03
        fut[:, 33:56] += rng.normal(0, 0.01, fut[:, 33:56].shape)
        futs.append(fut)
    got = next_history(torch.from_numpy(np.stack(futs)).float(), kin, FPS).numpy()
    for fut, g in zip(futs, got):
        want = _deployment_history(fut, kin)
        wrist_free = np.r_[0:8, 10:56]
        np.testing.assert_allclose(g[:, wrist_free], want[:, wrist_free], atol=2e-5)
        np.testing.assert_array_equal(g[:, 8:10], want[:, 8:10])


def _toy_windows(lengths, synthetic=()) -> Windows:
    """Stride-1 windows of clips of the given lengths (frame index stored in feature 0)."""
    feats, cids = [], []
    L = T_HIST + T_FUT
    for ci, n in enumerate(lengths):
        for s in range(n - L + 1):
            w = np.zeros((L, 56), np.float32)
            w[:, 0] = np.arange(s, s + L)
            feats.append(w)
            cids.append(ci)
    for _ in synthetic:
        feats.append(np.full((L, 56), -1, np.float32))
        cids.append(0)  # synthetic onsets carry their clip's id too
    n = len(feats)
    syn = np.r_[np.zeros(n - len(synthetic), bool), np.ones(len(synthetic), bool)]
    return Windows(np.stack(feats), np.zeros((n, 1), int), np.array(cids), np.zeros(n, bool), ["x"],
                   synthetic_onset=syn)


def test_chains_are_consecutive_primitives_of_one_clip():
    win = _toy_windows([40, 25, 12], synthetic=range(20))
    usable = np.ones(len(win.clip_ids), bool)
    for depth in (1, 2, 3):
        starts = chain_starts(win, usable, depth)
        assert len(starts) > 0
        for r in starts:
            for j in range(1, depth + 1):
                nxt = r + T_FUT * j
                assert win.clip_ids[nxt] == win.clip_ids[r] and not win.synthetic_onset[nxt]
                # the next primitive's history is the previous one's last two future frames
                assert win.feat[nxt, 0, 0] == win.feat[r + T_FUT * (j - 1), T_FUT, 0]
        # every chain that exists is found: clip lengths 40, 25, 12 have 31, 16, 3 windows
        expected = sum(max(0, w - T_FUT * depth) for w in (31, 16, 3))
        assert len(starts) == expected
    # an unusable (validation) window breaks every chain through it
    usable[5] = False
    assert not np.isin([5 - T_FUT, 5], chain_starts(win, usable, 1)).any()


class _PerfectVAE:
    """A VAE that returns exactly the future it was shown (latent = the future's features)."""

    def encode(self, window):
        return window[:, T_HIST:].flatten(1), None

    def decode(self, hist, z):
        return z.view(-1, T_FUT, 56)


@needs_motions
def test_a_perfect_vaes_rollout_windows_are_the_clips_own_windows(kin):
    """vae_rollout_windows streams the VAE from the true history, rebuilding each history as deployment does; a
    VAE that returns the true future must therefore land on the clip's own window `depth` primitives later (joint
    angles, deltas, root features), with FK contacts agreeing with the data's on nearly every foot-frame. A rollout
    that skipped the re-encoding, used the wrong primitive's future or the wrong depth fails this."""
    from examples.safeflow.features import INCREMENTAL
    from examples.safeflow.rollout_training import vae_rollout_windows

    clip = next(c for c in load_clips(MOTIONS, kin) if c.action == "kick")
    f = encode(clip.joint_pos, clip.root_pos, clip.root_quat,
               foot_contacts(kin, clip.joint_pos, clip.root_pos, clip.root_quat, FPS))
    L = T_HIST + T_FUT
    wins = np.stack([f[s:s + L].copy() for s in range(len(f) - L + 1)])
    wins[:, 0, INCREMENTAL] = wins[:, 1, INCREMENTAL]
    fn = torch.from_numpy(wins).float()
    rows = np.array([0, 5, 40])
    zero, one = torch.zeros(56), torch.ones(56)
    no_contacts = np.r_[0:8, 10:56]
    for depth in (1, 3):
        got = vae_rollout_windows(_PerfectVAE(), fn, rows, depth, kin, FPS, zero, one).numpy()
        want = wins[rows + T_FUT * depth]
        np.testing.assert_allclose(got[:, :, no_contacts], want[:, :, no_contacts], atol=1e-4)
        assert (got[:, :T_HIST, 8:10] == want[:, :T_HIST, 8:10]).mean() >= 0.9
        # the history is rebuilt, not copied: the primitive before's future is not the answer at depth 3
        if depth == 3:
            assert not np.allclose(got[:, T_HIST:], wins[rows + T_FUT * 2][:, T_HIST:], atol=1e-3)
