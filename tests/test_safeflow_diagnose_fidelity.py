"""Helpers of the fidelity diagnosis (examples/safeflow/diagnose_fidelity.py) and of the action
boost of the distillation (data.boost / prompt_actions): analytic answers, no checkpoint."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from examples.safeflow.data import Windows, boost, prompt_actions, window_actions
from examples.safeflow.diagnose_fidelity import distillation_gap, window_hit_rate
from safeflow_parts import RootDecoder


def test_window_hit_rate_counts_the_windows_that_walk():
    """600 frames: 6 s standing, then 6 s walking at 0.4 m/s. A 300-frame window starting at s
    walks for s frames: mean speed 0.4 s / 300 >= 0.15 m/s needs s >= 112.5 and >= 0.5 m forward
    needs s >= 62.5, so of the windows s = 0, 50, ..., 300 exactly 150, 200, 250, 300 walk."""
    T = 600
    x = np.where(np.arange(T) < 300, 0.0, (np.arange(T) - 300) * 0.4 / 50)
    root = np.c_[x, np.zeros(T), np.full(T, 0.8)]
    quat = np.tile([1.0, 0, 0, 0], (T, 1))
    rate = window_hit_rate("walk", np.zeros((T, 29)), root, quat, soles=np.zeros((T, 2)))
    assert rate == 4 / 7
    # shorter than one window: the whole motion is the one window
    assert window_hit_rate("walk", np.zeros((200, 29)), root[:200], quat[:200], soles=np.zeros((200, 2))) == 0.0


class _ConstantField(torch.nn.Module):
    """v(z, u) = a - k z (a fake velocity field; CFG 1 -> 1 calls it once per step)."""

    def __init__(self, a, k):
        super().__init__()
        self.a, self.k = a, k

    def forward(self, z, u, hist, text, mask=None, hist_mask=None):
        return self.a - self.k * z


class _CondField(torch.nn.Module):
    """v = a on conditional rows (mask True or None), 0 on the null-text rows: CFG scale s gives s a."""

    def __init__(self, a):
        super().__init__()
        self.a = a

    def forward(self, z, u, hist, text, mask=None, hist_mask=None):
        on = torch.ones(len(z), 1) if mask is None else mask[:, None].float()
        return on * self.a + 0 * z


def _gen(net, nfe, cfg=(1.0, 1.0)):
    return SimpleNamespace(model=None, net=net, nfe=nfe, guidance=None, cfg=cfg)


def test_distillation_gap_is_zero_for_a_copy_and_one_over_sqrt2_for_the_mean():
    a = torch.linspace(-1, 1, 8)
    cond = {"hist": torch.zeros(1, 2, 56), "text": torch.zeros(1, 384), "cfg": torch.ones(1, 2)}
    g = torch.Generator().manual_seed(0)
    z0, z0b = torch.randn(4000, 8, generator=g), torch.randn(4000, 8, generator=g)
    teacher = _gen(_ConstantField(a, 0.0), 10)  # z1 = z0 + a, exactly, at any NFE
    gap, spread = distillation_gap(teacher, _gen(_ConstantField(a, 0.0), 1), cond, z0, z0b)
    assert gap < 1e-6 and abs(spread - 1) < 1e-6
    # a student that ignores the noise (z1 = a, the teacher's mean): no spread, and its distance
    # to a teacher sample is |z0| against |z0 - z0'| between two teacher samples: 1 / sqrt(2)
    gap, spread = distillation_gap(teacher, _gen(_ConstantField(a, 1.0), 1), cond, z0, z0b)
    assert spread < 1e-6
    assert abs(gap - 2 ** -0.5) < 0.02


def test_distillation_gap_runs_the_teacher_at_its_cfg_and_the_student_at_one():
    """Teacher at CFG 2 gives z0 + 2a; a student that learnt 2a on its conditional rows matches it
    only when it runs at the condition's CFG 1 (at the teacher's CFG it would give z0 + 4a)."""
    a = torch.linspace(-1, 1, 8)
    cond = {"hist": torch.zeros(1, 2, 56), "text": torch.zeros(1, 384), "cfg": torch.ones(1, 2)}
    z0, z0b = torch.randn(64, 8), torch.randn(64, 8)
    gap, spread = distillation_gap(_gen(_CondField(a), 10, (2.0, 2.0)), _gen(_CondField(2 * a), 1), cond, z0, z0b)
    assert gap < 1e-5 and abs(spread - 1) < 1e-5


def test_boost_and_prompt_actions():
    assert boost(np.array(["jump", "walk", "stand"]), {"jump": 4}).tolist() == [4, 1, 1]
    assert boost(np.array([["jump", "walk"], ["walk", "walk"]]), {"jump": 4, "walk": 2}).tolist() == [4, 2]
    clips = [SimpleNamespace(action="walk"), SimpleNamespace(action="kick")]
    win = Windows(feat=np.zeros((3, 10, 56)), prompt_ids=np.array([[0, -1], [1, 2], [1, -1]]),
                  clip_ids=np.array([0, 1, -1]), stand=np.array([False, False, True]), prompts=["a", "b", "c"])
    assert window_actions(win, clips).tolist() == ["walk", "kick", "stand"]
    assert prompt_actions(win, clips) == {0: {"walk"}, 1: {"kick", "stand"}, 2: {"kick"}}


@pytest.mark.parametrize("bad", ["jump", "jump=", "jump=x", "jump=0", "jmup=4"])
def test_boost_factors_fail_closed(bad, capsys):
    from examples.safeflow.train import _boost_factors

    assert _boost_factors(["jump=4", "walk=0.5"], {"jump", "walk"}) == {"jump": 4.0, "walk": 0.5}
    with pytest.raises(SystemExit) as exc:
        _boost_factors([bad], {"jump", "walk"})
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv", [["--continue-flow"], ["--fresh-flow"],
                                  ["--continue-flow", "--fresh-flow", "--resume", "x.pt"]])
def test_flow_retraining_options_fail_closed(argv, capsys):
    """Keeping the VAE needs a checkpoint to keep it from, and one way of training its flow."""
    from examples.safeflow.train import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_pair_disagreement_is_zero_for_a_perfect_student_and_the_one_step_error_otherwise():
    """A student whose u = 0 velocity is exactly z1 - z0 copies its teacher (error 0); one that
    outputs 0 leaves the error |z1 - z0|^2 per latent element, computed here by hand."""
    from examples.safeflow.reflow import pair_disagreement

    g = torch.Generator().manual_seed(0)
    z0, z1 = torch.randn(9, 4, generator=g), torch.randn(9, 4, generator=g)
    pairs = {"z0": z0, "z1": z1, "hist": torch.zeros(9, 2, 3), "text": torch.arange(9.0)[:, None]}
    delta = (z1 - z0).double()

    def perfect(z, u, hist, text):
        assert bool((u == 0).all())
        return (delta[text[:, 0].long()] * 1).float()

    assert torch.allclose(pair_disagreement(perfect, pairs, batch=4), torch.zeros(9), atol=1e-6)
    lazy = pair_disagreement(lambda z, u, h, t: torch.zeros_like(z), pairs, batch=4)
    assert torch.allclose(lazy.double(), (delta ** 2).mean(1), atol=1e-6)
    # relative: a student that does not move misses the whole of the teacher's path (share 1)
    lazy_rel = pair_disagreement(lambda z, u, h, t: torch.zeros_like(z), pairs, batch=4, relative=True)
    assert torch.allclose(lazy_rel, torch.ones(9), atol=1e-5)
    half = pair_disagreement(lambda z, u, h, t: (0.5 * delta[t[:, 0].long()]).float(), pairs, batch=4, relative=True)
    assert torch.allclose(half, torch.full((9,), 0.25), atol=1e-5)


def test_hard_pair_weights_mix_uniform_and_disagreement():
    from examples.safeflow.reflow import hard_pair_weights

    err = torch.tensor([0.0, 1.0, 3.0, 0.0])
    assert torch.allclose(hard_pair_weights(err, 0.0), torch.full((4,), 0.25))
    assert torch.allclose(hard_pair_weights(err, 1.0), torch.tensor([0.0, 0.25, 0.75, 0.0]))
    w = hard_pair_weights(err, 0.5)
    assert torch.allclose(w, torch.tensor([0.125, 0.25, 0.5, 0.125])) and abs(float(w.sum()) - 1) < 1e-6
    assert torch.allclose(hard_pair_weights(torch.zeros(3), 1.0), torch.full((3,), 1 / 3))  # nothing to prioritise
    for bad_err, share in ((err, 1.5), (err, -0.1), (torch.tensor([1.0, float("nan")]), 0.5),
                           (torch.tensor([1.0, -1.0]), 0.5), (torch.zeros(0), 0.5)):
        with pytest.raises(ValueError):
            hard_pair_weights(bad_err, share)


@pytest.mark.parametrize("argv", [["--hard-pairs", "1.5"], ["--hard-pairs", "-0.1"], ["--hard-refresh", "0"]])
def test_hard_pair_options_fail_closed(argv, capsys):
    from examples.safeflow.train import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_root_motion_is_the_decoded_root_motion_in_mm_and_mrad():
    from examples.safeflow.reflow import root_motion

    z = torch.tensor([[1.0, 0, 0, 5.0], [0.0, 1, 1, -3.0], [0.0, 0, 0, 9.0]])
    got = root_motion(RootDecoder(), torch.zeros(3, 2, 56), z)
    assert torch.allclose(got, torch.tensor([4 / 3, 8 / 3, 0.0]), atol=1e-5)


def test_still_loss_adds_the_stand_rows_root_motion_only():
    """u0_frac = 1: every time is u = 0, so the one-step end point is z0 + v = z0 + a for the
    constant field v = a; the still term is still_weight * (share of stand rows) * their mean
    root_motion, by hand, and rows not commanded "stand" pay nothing."""
    from examples.safeflow.reflow import reflow_loss

    a = torch.tensor([0.5, 0.0, 0.0, 0.0])
    z0 = torch.zeros(4, 4)
    z1 = torch.ones(4, 4)
    net = _ConstantField(a, 0.0)
    args = (net, z0, z1, torch.zeros(4, 2, 56), torch.zeros(4, 384))
    base = reflow_loss(*args, u0_frac=1.0)
    assert torch.allclose(base, ((a - 1.0) ** 2).mean())
    mask = torch.tensor([True, False, False, False])
    with_still = reflow_loss(*args, u0_frac=1.0, decoder=RootDecoder(), still_mask=mask, still_weight=3.0)
    # the stand row's end point z0 + a = [0.5, 0, 0, 0]: root_motion (2 * 0.5)^2 / 3 = 1 / 3
    assert torch.allclose(with_still - base, torch.tensor(3.0 * 0.25 * (1 / 3)), atol=1e-6)
    none = reflow_loss(*args, u0_frac=1.0, decoder=RootDecoder(), still_mask=torch.zeros(4, dtype=torch.bool),
                       still_weight=3.0)
    assert torch.allclose(none, base)


class _RootAndJointDecoder(RootDecoder):
    """RootDecoder, and z[:, 3] as every joint's angle delta (features 33:56) at 2 mrad per unit."""

    def decode_latent(self, hist, z):
        f = super().decode_latent(hist, z)
        f[..., 33:56] = z[:, None, 3:4]
        return f


def test_joint_motion_is_the_decoded_joint_deltas_in_mrad():
    from examples.safeflow.reflow import joint_motion, root_motion

    z = torch.tensor([[1.0, 0, 0, 5.0], [0.0, 1, 1, -3.0], [0.0, 0, 0, 0.0]])
    got = joint_motion(_RootAndJointDecoder(), torch.zeros(3, 2, 56), z)
    assert torch.allclose(got, torch.tensor([100.0, 36.0, 0.0]), atol=1e-4)  # (2 mrad x z[3])^2
    # the root term reads features 4:7 only, whatever the joints do
    assert torch.allclose(root_motion(_RootAndJointDecoder(), torch.zeros(3, 2, 56), z), torch.tensor([4 / 3, 8 / 3, 0.0]))


def test_still_joint_term_adds_the_stand_rows_joint_motion_only():
    """As the root still term: still_joint_weight * (share of stand rows) * their joint_motion, by hand,
    added to the root term, and nothing for rows not commanded "stand"."""
    from examples.safeflow.reflow import reflow_loss

    a = torch.tensor([0.5, 0.0, 0.0, 1.5])
    net = _ConstantField(a, 0.0)
    z0 = torch.zeros(4, 4)
    z0[1:, 3] = 1.0  # the rows not commanded "stand" move their joints more (2.5 units)
    args = (net, z0, torch.ones(4, 4), torch.zeros(4, 2, 56), torch.zeros(4, 384))
    base = reflow_loss(*args, u0_frac=1.0)
    dec, mask = _RootAndJointDecoder(), torch.tensor([True, False, False, False])
    joints = reflow_loss(*args, u0_frac=1.0, decoder=dec, still_mask=mask, still_joint_weight=2.0)
    assert torch.allclose(joints - base, torch.tensor(2.0 * 0.25 * 9.0), atol=1e-5)  # (2 x 1.5)^2 = 9 mrad^2
    both = reflow_loss(*args, u0_frac=1.0, decoder=dec, still_mask=mask, still_weight=3.0, still_joint_weight=2.0)
    assert torch.allclose(both - base, torch.tensor(3.0 * 0.25 / 3 + 2.0 * 0.25 * 9.0), atol=1e-5)
    none = reflow_loss(*args, u0_frac=1.0, decoder=dec, still_mask=torch.zeros(4, dtype=torch.bool),
                       still_joint_weight=2.0)
    assert torch.allclose(none, base)


@pytest.mark.parametrize("argv", [["--dagger-rounds", "0"], ["--still-weight", "-1"], ["--still-weight", "nan"],
                                  ["--still-joint-weight", "-1"], ["--still-joint-weight", "nan"],
                                  ["--student-cost", "-1"], ["--student-cost", "nan"], ["--student-skate", "-1"],
                                  ["--student-skate", "nan"], ["--skate-filter", "0"], ["--skate-filter", "1.5"],
                                  ["--vae-foot-weight", "-1"], ["--vae-foot-weight", "nan"], ["--vae-beta", "0"],
                                  ["--vae-beta", "-0.001"], ["--vae-beta", "nan"], ["--vae-rollout-share", "1"],
                                  ["--vae-rollout-share", "-0.1"], ["--vae-rollout-share", "nan"]])
def test_dagger_and_still_options_fail_closed(argv, capsys):
    from examples.safeflow.train import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_teacher_cache_is_read_back_only_for_the_same_settings_and_teacher(tmp_path):
    from examples.safeflow.generator import SafeFlowModel
    from examples.safeflow.guidance import GuidanceConfig
    from examples.safeflow.train import _read_teacher_cache, _write_teacher_cache

    torch.manual_seed(0)
    model = SafeFlowModel(latent_dim=4, hidden=8, d_model=8, layers=1, heads=1)
    args = SimpleNamespace(seed=0, reflow_pairs=3, cfg=(3.0, 2.0), screen_pairs=True, distill_boost=(),
                           distill_boost_scope="both", rollout_pairs=0, teacher_cache=tmp_path / "pairs.npz",
                           unguided_teacher=False, pair_noises=1, action_cfg=[])
    z0, z1 = torch.randn(3, 4), torch.randn(3, 4)
    cond = {"hist": torch.randn(3, 2, 56), "text": torch.randn(3, 384)}
    g = GuidanceConfig()
    assert _read_teacher_cache(args, model, g, cond, print) is None  # nothing written yet
    _write_teacher_cache(args, model, g, cond, z0, z1, cond, np.array(["walk", "stand", "dance"]))
    got = _read_teacher_cache(args, model, g, cond, print)
    assert got is not None
    assert torch.equal(got[0], z0) and torch.equal(got[1], z1) and torch.equal(got[2]["hist"], cond["hist"])
    assert list(got[3]) == ["walk", "stand", "dance"]
    # another seed, other guidance, other conditions (data, prompts) or another teacher: recomputed, not read
    assert _read_teacher_cache(SimpleNamespace(**{**vars(args), "seed": 1}), model, g, cond, print) is None
    assert _read_teacher_cache(args, model, GuidanceConfig(lam_col=1.0), cond, print) is None
    # pairs of the unguided teacher (--unguided-teacher) are other pairs
    assert _read_teacher_cache(SimpleNamespace(**{**vars(args), "unguided_teacher": True}), model, g, cond, print) is None
    # nor are pairs labelled under several noises per condition (--pair-noises)
    assert _read_teacher_cache(SimpleNamespace(**{**vars(args), "pair_noises": 3}), model, g, cond, print) is None
    # nor pairs with a CFG scale of their own per action (--action-cfg); "--action-cfg" with no item is the default
    assert _read_teacher_cache(SimpleNamespace(**{**vars(args), "action_cfg": ["kick=5,3"]}), model, g, cond, print) is None
    assert _read_teacher_cache(SimpleNamespace(**{**vars(args), "action_cfg": ()}), model, g, cond, print) is not None
    other = {**cond, "text": cond["text"] + 1e-3}
    assert _read_teacher_cache(args, model, g, other, print) is None
    with torch.no_grad():
        next(model.flow.parameters()).add_(1e-3)
    assert _read_teacher_cache(args, model, g, cond, print) is None


class _JointDecoder:
    """decode_latent sets every modelled joint angle (features 10:33) of all 8 frames to z[:, 0]."""

    feat_mean = torch.zeros(56)
    feat_std = torch.ones(56)

    def decode_latent(self, hist, z):
        f = torch.zeros(z.shape[0], 8, 56)
        f[..., 10:33] = z[:, None, :1]
        return f


class _SquaredJoints(torch.nn.Module):
    """A stand-in physics cost: the sum of squared joint angles over the future frames."""

    def forward(self, q, root, rpy, n_hist: int = 2):
        return (q[:, n_hist:] ** 2).sum((1, 2))


def test_student_cost_is_the_physics_cost_of_the_students_own_decoded_sample():
    """u0_frac = 1 and v = a: the student's end point is z0 + a, whose decoded 8 frames hold 23
    modelled joints at angle (z0 + a)[0]; the added loss is cost_weight * mean(8 * 23 * angle^2)."""
    from examples.safeflow.reflow import reflow_loss

    a = torch.tensor([0.5, 0.0, 0.0, 0.0])
    z0 = torch.tensor([[0.0, 0, 0, 0], [1.0, 0, 0, 0]])
    z1 = torch.zeros(2, 4)
    cond = {"hist": torch.zeros(2, 2, 56), "hist_q": torch.zeros(2, 2, 29), "hist_root": torch.zeros(2, 2, 3),
            "hist_rpy": torch.zeros(2, 2, 3)}
    args = (_ConstantField(a, 0.0), z0, z1, cond["hist"], torch.zeros(2, 384))
    base = reflow_loss(*args, u0_frac=1.0)
    got = reflow_loss(*args, u0_frac=1.0, decoder=_JointDecoder(), cost=_SquaredJoints(), cost_cond=cond,
                      cost_weight=0.5)
    want = 0.5 * np.mean([8 * 23 * 0.5 ** 2, 8 * 23 * 1.5 ** 2])
    assert abs(float(got - base) - want) < 1e-3
    assert torch.allclose(reflow_loss(*args, u0_frac=1.0, decoder=_JointDecoder(), cost=_SquaredJoints(),
                                      cost_cond=cond, cost_weight=0.0), base)
