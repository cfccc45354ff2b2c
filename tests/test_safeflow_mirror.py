"""Left-right mirror augmentation of the G1 clips (``train.py --mirror``): the joint-space mirror
map against the URDF (Pinocchio as the oracle), the prompts' sides, and the windows built from it."""

import numpy as np
import pytest

from examples.safeflow.data import (MIRROR_PERM, MIRROR_SIGN, VAL_CLIPS, Clip, base_name, make_windows,
                                    mirror_clip, mirror_motion, swap_sides, with_mirrored)
from examples.safeflow.features import euler_zyx_to_quat
from examples.safeflow.fk import G1Kinematics, g1_urdf_path

pin = pytest.importorskip("pinocchio")
M = np.diag([1.0, -1.0, 1.0])
# fixed sensor frames mounted off the sagittal plane (camera, IMU, lidar): no mirror partner
ASYMMETRIC = ("d435", "imu", "mid360")


def _other_side(name: str) -> str:
    return name.replace("left", "@").replace("right", "left").replace("@", "right")


@pytest.fixture(scope="module")
def g1():
    model = pin.buildModelFromUrdf(str(g1_urdf_path()), pin.JointModelFreeFlyer())
    return model, model.createData()


def _placements(model, data, q, root, quat_wxyz) -> dict:
    full = np.concatenate([root, np.asarray(quat_wxyz)[[1, 2, 3, 0]], q])
    pin.framesForwardKinematics(model, data, full)
    return {model.frames[i].name: (data.oMf[i].rotation.copy(), data.oMf[i].translation.copy())
            for i in range(model.nframes) if not any(k in model.frames[i].name for k in ASYMMETRIC)}


@pytest.mark.parametrize("seed", range(6))
def test_mirrored_configuration_places_every_link_at_the_reflection_of_its_partner(g1, seed):
    """URDF oracle: for a random pose and pelvis placement, each link of the mirrored
    configuration sits at M p of its left/right partner, oriented M R M."""
    model, data = g1
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.lowerPositionLimit[7:], model.upperPositionLimit[7:])
    root = rng.normal(size=(1, 3))
    quat = euler_zyx_to_quat(rng.uniform(-0.6, 0.6, 3))[None]
    qm, rm, quatm = mirror_motion(q[None], root, quat)
    a = _placements(model, data, q, root[0], quat[0])
    b = _placements(model, data, qm[0], rm[0], quatm[0])
    assert len(a) > 60
    for name, (R, p) in a.items():
        Rm, pm = b[_other_side(name)]
        np.testing.assert_allclose(pm, M @ p, atol=2e-4, err_msg=name)
        np.testing.assert_allclose(Rm, M @ R @ M, atol=2e-3, err_msg=name)


def test_the_mirror_maps_the_urdf_joint_limits_onto_themselves(g1):
    """A motion inside the limits stays inside them once mirrored (the G1's limits are symmetric)."""
    model, _ = g1
    lo, hi = model.lowerPositionLimit[7:], model.upperPositionLimit[7:]
    mlo = np.where(MIRROR_SIGN > 0, lo[MIRROR_PERM], -hi[MIRROR_PERM])
    mhi = np.where(MIRROR_SIGN > 0, hi[MIRROR_PERM], -lo[MIRROR_PERM])
    np.testing.assert_allclose(mlo, lo, atol=1e-6)
    np.testing.assert_allclose(mhi, hi, atol=1e-6)


def test_mirroring_twice_is_the_identity_and_swaps_the_prompt_sides():
    rng = np.random.default_rng(0)
    T = 30
    clip = Clip("asap_kick_level2", rng.normal(size=(T, 29)), rng.normal(size=(T, 3)),
                euler_zyx_to_quat(rng.normal(size=(T, 3)) * 0.3), ["kick with the right leg", "kick"], "kick")
    m = mirror_clip(clip)
    assert m.mirrored and m.action == "kick" and base_name(m.name) == clip.name
    assert m.prompts == ["kick with the left leg", "kick"]
    np.testing.assert_allclose(m.root_pos[:, 1], -clip.root_pos[:, 1])
    mm = mirror_motion(m.joint_pos, m.root_pos, m.root_quat)
    for got, want in zip(mm, (clip.joint_pos, clip.root_pos, clip.root_quat)):
        np.testing.assert_allclose(got, want)
    assert len(with_mirrored(with_mirrored([clip]))) == 2  # mirror images are not mirrored again


@pytest.mark.parametrize("prompt, want", [
    ("leap to the left", "leap to the right"), ("Right leg up", "Left leg up"),
    ("hop on the left leg, then right", "hop on the right leg, then left"), ("stand upright", "stand upright"),
    ("walk forward", "walk forward")])
def test_swap_sides_swaps_whole_words_only(prompt, want):
    assert swap_sides(prompt) == want


def _side_step_clip(name: str, T: int = 70) -> Clip:
    """Standing 20 frames, then the pelvis moves +y (to the robot's left) with a lifted left knee."""
    t = np.arange(T)
    jp = np.zeros((T, 29))
    jp[:, 3] = np.where(t >= 20, 0.6, 0.2)
    y = np.where(t >= 20, (t - 20) * 0.01, 0.0)
    root = np.c_[np.zeros(T), y, np.full(T, 0.78)]
    quat = np.tile(euler_zyx_to_quat(np.zeros(3)), (T, 1))
    return Clip(name, jp, root, quat, ["leap to the left"], "side_jump")


def test_mirrored_windows_carry_swapped_prompts_and_paraphrases_and_the_opposite_lateral_velocity():
    kin = G1Kinematics()
    clips = with_mirrored([_side_step_clip(VAL_CLIPS[0])])
    win = make_windows(clips, kin, extra_prompts={"side_jump": ["jump sideways to the left"]})
    by_clip = {ci: {win.prompts[p] for p in win.prompt_ids[i] if p >= 0}
               for i, ci in enumerate(win.clip_ids) if not win.stand[i]}
    assert by_clip[0] == {"leap to the left", "jump sideways to the left"}
    assert by_clip[1] == {"leap to the right", "jump sideways to the right"}
    # the lateral pelvis velocity feature (heading frame) flips sign, the knee does not
    moving = [(win.feat[(win.clip_ids == c) & ~win.stand][:, -1]) for c in (0, 1)]
    np.testing.assert_allclose(moving[1][:, 6], -moving[0][:, 6], atol=1e-6)
    assert np.abs(moving[0][:, 6]).max() > 0.005
    # the left knee (joint 3) of the original is the right knee (joint 9) of the mirror image
    np.testing.assert_allclose(moving[1][:, 10 + 9], moving[0][:, 10 + 3])
    assert moving[0][:, 10 + 3].max() > 0.5 and moving[1][:, 10 + 3].max() < 1e-6
    # a mirrored validation clip stays out of training with its original
    assert all(base_name(clips[c].name) in VAL_CLIPS for c in (0, 1))
