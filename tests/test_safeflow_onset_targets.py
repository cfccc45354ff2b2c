"""What the synthetic-onset distillation pairs carry (`train.py --onset-targets teacher|data|agree`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from examples.safeflow.reflow import (ONSET_AGREEMENT, data_latents, kept_rows, onset_agreement, onset_motion,
                                      onset_pairs, still_history)
from safeflow_parts import small_model


def _drawn(n: int, seed: int = 5) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"hist": torch.randn(n, 2, 56, generator=g), "text": torch.randn(n, 384, generator=g)}


def test_kept_rows_finds_the_screened_rows_in_order_and_refuses_rows_that_were_never_drawn():
    drawn = _drawn(7)
    keep = torch.tensor([True, False, True, True, False, False, True])
    assert torch.equal(kept_rows(drawn, {k: v[keep] for k, v in drawn.items()}), keep)
    assert torch.equal(kept_rows(drawn, {k: v[:0] for k, v in drawn.items()}), torch.zeros(7, dtype=torch.bool))
    foreign = {k: torch.cat([v[:2], _drawn(1, seed=9)[k]]) for k, v in drawn.items()}
    with pytest.raises(ValueError, match="not in the drawn"):
        kept_rows(drawn, foreign)
    swapped = {k: v[[3, 1]] for k, v in drawn.items()}  # out of order: not what a screen returns
    with pytest.raises(ValueError):
        kept_rows(drawn, swapped)


def test_agreement_is_the_projection_on_the_data_motion_and_a_still_future_is_not_judged():
    data = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 2.0], [0.01, 0.0]])
    teacher = torch.tensor([[0.6, 5.0],            # along by 0.6 of the data's length (sideways ignored): kept
                            [ONSET_AGREEMENT - 1e-3, 0.0],  # just short of the share: dropped
                            [-1.0, 0.0],           # backwards: dropped
                            [0.0, 0.9],            # 0.45 of 2: dropped
                            [-3.0, 0.0]])          # the data barely moves: nothing to judge, kept
    assert onset_agreement(teacher, data).tolist() == [True, False, False, False, True]
    assert onset_agreement(teacher, data, share=0.4).tolist() == [True, True, False, True, True]


def test_onset_motion_reads_the_decoded_pose_change_and_the_summed_root_steps():
    model = small_model().eval()
    hist, z = _drawn(3)["hist"], torch.randn(3, model.config["latent_dim"])
    moved = onset_motion(model, hist, z)
    fut = model.decode_latent(hist, z).detach()
    assert moved.shape == (3, 27)
    torch.testing.assert_close(moved[:, 0], fut[:, -1, 7] - hist[:, -1, 7])                # pelvis height
    torch.testing.assert_close(moved[:, 1:24], fut[:, -1, 10:33] - hist[:, -1, 10:33])     # joint angles
    torch.testing.assert_close(moved[:, 24:], fut[:, :, 4:7].sum(1))                       # yaw and xy steps


def _pairs(model, n: int = 6):
    """Drawn conditions for ``n`` data windows, the screen having dropped row 1, and their teacher pairs."""
    g = torch.Generator().manual_seed(2)
    windows = torch.randn(n, 10, 56, generator=g)
    drawn = {"hist": windows[:, :2].clone(), "text": torch.randn(n, 384, generator=g)}
    keep = torch.ones(n, dtype=torch.bool)
    keep[1] = False
    cond = {k: v[keep] for k, v in drawn.items()}
    d = model.config["latent_dim"]
    z0, z1 = torch.randn(int(keep.sum()), d, generator=g), torch.randn(int(keep.sum()), d, generator=g)
    action = np.array(["squat", "walk", "squat", "kick", "walk", "stand"])[keep.numpy()]
    synthetic = np.array([True, True, False, True, True, False])
    return windows, drawn, cond, z0, z1, action, synthetic


def test_data_targets_replace_exactly_the_kept_synthetic_onsets_with_their_own_encoded_future():
    model = small_model().eval()
    windows, drawn, cond, z0, z1, action, synthetic = _pairs(model)
    z0d, z1d, condd, actiond = onset_pairs("data", model, drawn, z0, z1, cond, action, windows, synthetic,
                                           log=lambda *_: None)
    assert z0d is z0 and condd is cond and actiond is action
    own = data_latents(model, windows)
    # kept rows 0, 2, 3, 4, 5 of the drawn ones; synthetic among them: drawn rows 0, 3, 4 (pair rows 0, 2, 3)
    for pair_row, drawn_row in ((0, 0), (2, 3), (3, 4)):
        torch.testing.assert_close(z1d[pair_row], own[drawn_row])
    for pair_row in (1, 4):  # not synthetic onsets: the teacher's sample
        torch.testing.assert_close(z1d[pair_row], z1[pair_row], rtol=0, atol=0)
    assert not torch.equal(z1, z1d)


def test_agree_drops_the_synthetic_onsets_whose_teacher_stays_and_keeps_the_rest(monkeypatch):
    model = small_model().eval()
    windows, drawn, cond, z0, z1, action, synthetic = _pairs(model)
    verdicts = torch.tensor([True, False, True])  # the three kept synthetic onsets (pair rows 0, 2, 3)
    seen = {}

    def judge(teacher, data, share):
        seen.update(rows=len(teacher), share=share)
        return verdicts

    monkeypatch.setattr("examples.safeflow.reflow.onset_agreement", judge)
    z0a, z1a, conda, actiona = onset_pairs("agree", model, drawn, z0, z1, cond, action, windows, synthetic,
                                           log=lambda *_: None, share=0.8)
    assert seen == {"rows": 3, "share": 0.8}
    rows = [0, 1, 3, 4]  # pair row 2 (drawn row 3) dropped
    torch.testing.assert_close(z0a, z0[rows], rtol=0, atol=0)
    torch.testing.assert_close(z1a, z1[rows], rtol=0, atol=0)
    torch.testing.assert_close(conda["hist"], cond["hist"][rows], rtol=0, atol=0)
    assert actiona.tolist() == action[rows].tolist()


def test_the_teacher_mode_returns_the_pairs_untouched_and_an_unknown_mode_is_refused():
    model = small_model().eval()
    windows, drawn, cond, z0, z1, action, synthetic = _pairs(model)
    out = onset_pairs("teacher", model, drawn, z0, z1, cond, action, windows, synthetic)
    assert out[0] is z0 and out[1] is z1 and out[2] is cond
    with pytest.raises(ValueError, match="onset targets"):
        onset_pairs("mean", model, drawn, z0, z1, cond, action, windows, synthetic)


@pytest.mark.parametrize("extra", [["--onset-agreement", "0"], ["--onset-agreement", "2.5"],
                                   ["--onset-agreement", "nan"]])
def test_train_refuses_an_agreement_share_outside_its_range(tmp_path, capsys, extra):
    from examples.safeflow import train

    with pytest.raises(SystemExit) as exc:
        train.main(["--out", str(tmp_path / "out"), "--onset-targets", "agree", *extra])
    assert exc.value.code == 2 and "--onset-agreement" in capsys.readouterr().err


def test_still_history_is_one_pose_twice():
    hist = _drawn(3)["hist"]
    hist[0, 1] = hist[0, 0]
    hist[2, 1] = hist[2, 0]
    hist[2, 1, 40] += 1e-3  # one joint moved by 1 mrad-scale units: no longer at rest
    assert still_history(hist).tolist() == [True, False, False]


@pytest.mark.parametrize("mode", ["lead", "lead-agree"])
def test_lead_targets_replace_only_the_onsets_whose_history_stands(mode, monkeypatch):
    model = small_model().eval()
    windows, drawn, cond, z0, z1, action, synthetic = _pairs(model)
    windows[3, 1] = windows[3, 0]  # drawn row 3 (pair row 2) starts from rest, rows 0 and 4 do not
    drawn["hist"][3] = windows[3, :2]
    cond["hist"][2] = windows[3, :2]
    monkeypatch.setattr("examples.safeflow.reflow.onset_agreement",
                        lambda teacher, data, share: torch.tensor([True, False, False]))  # pair rows 0, 2, 3
    z0l, z1l, condl, _ = onset_pairs(mode, model, drawn, z0, z1, cond, action, windows, synthetic, log=lambda *_: None)
    torch.testing.assert_close(z1l[2], data_latents(model, windows)[3])      # the lead row: the data's future
    if mode == "lead":
        assert len(z1l) == len(z1)
        for row in (0, 1, 3, 4):
            torch.testing.assert_close(z1l[row], z1[row], rtol=0, atol=0)
    else:  # pair row 3 disagrees and is not at rest: dropped; the lead row stays though its teacher disagreed
        assert len(z1l) == len(z1) - 1
        torch.testing.assert_close(condl["hist"], cond["hist"][[0, 1, 2, 4]], rtol=0, atol=0)
        torch.testing.assert_close(z1l[[0, 1, 3]], z1[[0, 1, 4]], rtol=0, atol=0)


def test_onset_actions_limit_the_change_to_those_actions_onsets():
    model = small_model().eval()
    windows, drawn, cond, z0, z1, action, synthetic = _pairs(model)
    # synthetic onsets among the pairs: rows 0 (squat), 2 (kick), 3 (walk)
    _, z1k, _, _ = onset_pairs("data", model, drawn, z0, z1, cond, action, windows, synthetic,
                               log=lambda *_: None, actions={"kick"})
    torch.testing.assert_close(z1k[2], data_latents(model, windows)[3])
    for row in (0, 1, 3, 4):
        torch.testing.assert_close(z1k[row], z1[row], rtol=0, atol=0)


def test_train_refuses_onset_actions_without_training_clips(tmp_path, capsys, motions):
    from examples.safeflow import train

    with pytest.raises(SystemExit) as exc:
        train.main(["--out", str(tmp_path / "out"), "--motions", str(motions), "--onset-targets", "data",
                    "--onset-actions", "kick", "moonwalk"])
    assert exc.value.code == 2 and "moonwalk" in capsys.readouterr().err


def test_no_onsets_to_change_leaves_the_pairs_as_they_are():
    model = small_model().eval()
    windows, drawn, cond, z0, z1, action, synthetic = _pairs(model)
    for mode in ("data", "agree", "lead-agree"):
        out = onset_pairs(mode, model, drawn, z0, z1, cond, action, windows, synthetic, log=lambda *_: None,
                          actions={"crawl"})  # no crawl among them
        assert out[0] is z0 and out[1] is z1 and out[2] is cond and out[3] is action
