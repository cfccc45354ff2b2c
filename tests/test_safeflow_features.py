"""Feature encode/decode, resampling and Euler helpers of the SafeFlow generator."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from examples.safeflow.data import FPS, default_motions_dir, load_clips, resample
from examples.safeflow.features import (MODELED, WRIST, decode, encode, euler_zyx_to_quat,
                                        quat_to_euler_zyx)


def _roundtrip(jp, rp, rq):
    f = encode(jp, rp, rq, np.zeros((len(jp), 2)))
    yaw0 = quat_to_euler_zyx(rq[:1])[0, 2]
    q, root, rpy = decode(torch.tensor(f[1:], dtype=torch.float64)[None],
                          torch.tensor([yaw0], dtype=torch.float64), torch.tensor(rp[None, 0, :2]))
    quat = euler_zyx_to_quat(rpy[0].numpy())
    return q[0].numpy(), root[0].numpy(), quat


def _synthetic(T=60, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / FPS
    jp = 0.3 * np.sin(2 * np.pi * rng.uniform(0.2, 2, 29) * t + rng.uniform(0, 6, 29))
    jp[:, list(WRIST)] = 0.0
    rp = np.c_[0.5 * t, 0.2 * np.sin(t), 0.75 + 0.02 * np.cos(3 * t)]
    rpy = np.c_[0.1 * np.sin(2 * t), 0.2 * np.cos(t), 3.0 * t - 2.0]  # yaw wraps through +-pi
    return jp, rp, euler_zyx_to_quat(rpy)


def test_roundtrip_synthetic():
    jp, rp, rq = _synthetic()
    q, root, quat = _roundtrip(jp, rp, rq)
    np.testing.assert_allclose(q, jp[1:], atol=1e-6)
    np.testing.assert_allclose(root, rp[1:], atol=1e-5)
    np.testing.assert_allclose(np.abs((quat * rq[1:]).sum(-1)), 1.0, atol=1e-6)


def test_roundtrip_real_clip():
    folder = default_motions_dir()
    if not (folder / "labels.tsv").exists():
        pytest.skip(f"real G1 clips not found at {folder} (set FLOWGUARD_MOTIONS)")
    clip = next(c for c in load_clips(folder) if c.name == "asap_walk_level1")
    q, root, quat = _roundtrip(clip.joint_pos, clip.root_pos, clip.root_quat)
    np.testing.assert_allclose(q[:, list(MODELED)], clip.joint_pos[1:, list(MODELED)], atol=1e-5)
    np.testing.assert_allclose(root, clip.root_pos[1:], atol=1e-4)  # float32 features, 250 frames
    np.testing.assert_allclose(np.abs((quat * clip.root_quat[1:]).sum(-1)), 1.0, atol=1e-5)


@settings(max_examples=50, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1))
def test_euler_quaternion_roundtrip(roll, pitch, yaw):
    q = euler_zyx_to_quat(np.array([[roll, pitch, yaw]]))
    np.testing.assert_allclose(quat_to_euler_zyx(q)[0], [roll, pitch, yaw], atol=1e-6)


def test_resample_identity_and_length():
    jp, rp, rq = _synthetic(T=31)
    a, b, c = resample(jp, rp, rq, FPS, FPS)
    np.testing.assert_allclose(a, jp)
    np.testing.assert_allclose(c, rq, atol=1e-12)
    a, _, c = resample(jp, rp, rq, 30.0, FPS)
    assert len(a) == 51  # 1 s of 30 fps -> 1 s of 50 fps
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 1.0)
