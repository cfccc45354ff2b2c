"""Training-data pieces added for issue 11: synthetic onsets (stand -> action), their sampling
share, the paraphrase list, and the soft nearest-prompt reading of the text."""


import numpy as np
import pytest
import torch

from examples.safeflow.data import (Clip, StandPose, onset_trajectory, read_paraphrases, sampling_weights)
from examples.safeflow.features import euler_zyx_to_quat, quat_to_euler_zyx
from examples.safeflow.fidelity import read_prompt_set
from examples.safeflow.fidelity_eval import SETS
from examples.safeflow.flow import VelocityField
from examples.safeflow.train import PARAPHRASES


def _walk_clip(T=80, yaw=0.8, speed=0.5):
    """A clip walking along heading ``yaw`` with a swinging left knee (joint 3)."""
    t = np.arange(T) / 50.0
    jp = np.zeros((T, 29))
    jp[:, 3] = 0.4 + 0.3 * np.sin(2 * np.pi * t)
    root = np.c_[1.0 + speed * t * np.cos(yaw), -2.0 + speed * t * np.sin(yaw), np.full(T, 0.78)]
    quat = np.tile(euler_zyx_to_quat(np.array([0.0, 0.05, yaw])), (T, 1))
    return Clip("walk", jp, root, quat, ["walk"], "walk")


def test_onset_starts_at_the_standing_pose_and_joins_the_clip_smoothly():
    pose = StandPose(np.full(29, 0.1), 0.81, 0.0, 0.1)
    clip = _walk_clip()
    k, lead, blend = 20, 3, 15
    jp, rp, rq = onset_trajectory(clip, k, pose, lead, blend)
    assert len(jp) == lead + len(clip.joint_pos) - k
    # standing lead: the data's pose, at the clip's position and heading of frame k
    np.testing.assert_allclose(jp[:lead], np.tile(pose.joint_pos, (lead, 1)))
    np.testing.assert_allclose(rp[:lead, :2], np.tile(clip.root_pos[k, :2], (lead, 1)))
    np.testing.assert_allclose(rp[:lead, 2], pose.height)
    rpy = quat_to_euler_zyx(rq[:lead])
    np.testing.assert_allclose(rpy, np.tile([0.0, 0.1, 0.8], (lead, 1)), atol=1e-9)
    # after the blend: exactly the clip from frame k + blend on
    np.testing.assert_allclose(jp[lead + blend:], clip.joint_pos[k + blend:], atol=1e-12)
    np.testing.assert_allclose(rp[lead + blend:, 2], clip.root_pos[k + blend:, 2], atol=1e-12)
    np.testing.assert_allclose(np.diff(rp[lead + blend:, :2], axis=0), np.diff(clip.root_pos[k + blend:, :2], axis=0),
                               atol=1e-12)
    # smooth: no frame-to-frame step larger than the clip's own steps plus the blend's share
    step = np.abs(np.diff(jp[:, 3]))
    assert step.max() < np.abs(np.diff(clip.joint_pos[:, 3])).max() + 0.4 / blend * 1.6
    assert np.linalg.norm(np.diff(rp[:, :2], axis=0), axis=1).max() <= 0.5 / 50 + 1e-9  # never faster than the clip


def test_synthetic_onsets_get_their_share_of_each_action():
    actions = np.array(["walk"] * 10 + ["squat"] * 30 + ["stand"] * 5)
    onset = np.zeros(45, bool)
    onset[[0, 10]] = True
    syn = np.zeros(45, bool)
    syn[[1, 2, 11]] = True
    w = sampling_weights(actions, onset, stand_share=0.2, onset_boost=8.0, synthetic_onset=syn, onset_share=0.4)
    assert w.sum() == pytest.approx(1.0)
    assert w[actions == "stand"].sum() == pytest.approx(0.2)
    for a in ("walk", "squat"):
        m = actions == a
        assert w[m].sum() == pytest.approx(0.4)
        assert w[m & syn].sum() == pytest.approx(0.4 * 0.4)
    # a real onset still counts onset_boost times a plain window of its action
    assert w[0] / w[3] == pytest.approx(8.0)


def test_paraphrases_are_out_of_the_prompt_sets_and_the_labels():
    extra = read_paraphrases(PARAPHRASES)
    phrasings = {p for ps in extra.values() for p in ps}
    assert len(phrasings) >= 20 and "stand" in extra
    for path in SETS.values():
        assert not phrasings & {p for _, p in read_prompt_set(path)}


def test_text_retrieval_reads_an_unseen_prompt_as_its_nearest_training_prompts():
    torch.manual_seed(0)
    f = VelocityField(adaln=True, text_bank=3, text_tau=0.05)
    bank = torch.nn.functional.normalize(torch.randn(3, 384), dim=-1)
    f.text_bank.copy_(bank)
    # a training prompt reads as itself (the others are ~orthogonal at 384 dims)
    np.testing.assert_allclose(f.retrieve(bank).numpy(), bank.numpy(), atol=1e-3)
    # an unseen prompt near bank[1] reads as (nearly) bank[1], not as itself
    e = torch.nn.functional.normalize(bank[1] + 0.5 * torch.nn.functional.normalize(torch.randn(384), dim=0), dim=0)
    r = f.retrieve(e[None])[0]
    assert torch.dot(r, bank[1]) > 0.99 and torch.dot(r, e) < 0.95
    # equidistant between two: the mean of the two
    mid = torch.nn.functional.normalize(bank[0] + bank[2], dim=0)
    np.testing.assert_allclose(f.retrieve(mid[None])[0].numpy(), ((bank[0] + bank[2]) / 2).numpy(), atol=2e-2)
