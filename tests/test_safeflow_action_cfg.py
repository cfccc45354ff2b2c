"""A teacher CFG scale per action for the distillation pairs (`train.py --action-cfg`)."""

from __future__ import annotations

import pytest
import torch

from examples.safeflow.guidance import GuidanceConfig
from examples.safeflow.reflow import teacher_pairs
from examples.safeflow.train import _action_cfgs, per_row_cfg
from safeflow_parts import small_model

KNOWN = {"kick", "airkick", "walk", "stand"}


def test_action_scales_are_parsed():
    assert _action_cfgs(["kick=5,3", "airkick=8,5.5"], KNOWN) == {"kick": (5.0, 3.0), "airkick": (8.0, 5.5)}
    assert _action_cfgs([], KNOWN) == {}


@pytest.mark.parametrize("bad", ["kick", "kick=5", "kick=5,3,2", "kick=a,b", "kikc=5,3", "kick=0.5,3", "=5,3"])
def test_a_malformed_scale_exits_2_with_one_line(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        _action_cfgs([bad], KNOWN)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and bad in err


def test_rows_of_listed_actions_get_their_scale_the_rest_the_default():
    got = per_row_cfg(["walk", "kick", "rollout", "airkick"], (3.0, 2.0), {"kick": (5.0, 3.0), "airkick": (8.0, 5.0)})
    torch.testing.assert_close(got, torch.tensor([[3.0, 2.0], [5.0, 3.0], [3.0, 2.0], [8.0, 5.0]]))
    # a prompt labelling several actions: the largest start scale among its own ones
    got = per_row_cfg([{"walk", "kick", "airkick"}, {"walk"}], (3.0, 2.0), {"kick": (5.0, 3.0), "airkick": (8.0, 5.0)})
    torch.testing.assert_close(got, torch.tensor([[8.0, 5.0], [3.0, 2.0]]))


def test_the_teacher_labels_each_row_at_its_own_scale():
    model = small_model().eval()
    g = torch.Generator().manual_seed(5)
    n = 4
    cond = {"hist": torch.randn(n, 2, 56, generator=g), "text": torch.randn(n, 384, generator=g),
            "cfg": per_row_cfg(["walk", "kick", "walk", "kick"], (3.0, 2.0), {"kick": (8.0, 5.0)})}
    z0, z1 = teacher_pairs(model, None, cond, GuidanceConfig(), nfe=3, guided=False, log=lambda *_: None)
    for scale, rows in (((3.0, 2.0), [0, 2]), ((8.0, 5.0), [1, 3])):
        # the oracle: every row labelled alone with one scale for the whole batch
        same = {**cond, "cfg": torch.tensor([list(scale)]).expand(n, 2)}
        _, ref = teacher_pairs(model, None, same, GuidanceConfig(), nfe=3, guided=False, log=lambda *_: None)
        torch.testing.assert_close(z1[rows], ref[rows])
    other = {**cond, "cfg": torch.tensor([[3.0, 2.0]]).expand(n, 2)}
    _, flat = teacher_pairs(model, None, other, GuidanceConfig(), nfe=3, guided=False, log=lambda *_: None)
    assert not torch.allclose(z1[[1, 3]], flat[[1, 3]], atol=1e-4)  # the scale does change the label


def test_each_dagger_row_carries_its_own_prompts_scale(monkeypatch):
    """reflow.rollout_conditions(prompt_cfg=): every row of a rollout gets the scale of the prompt it streamed."""
    import numpy as np

    from examples.safeflow import rollout
    from examples.safeflow.generator import SafeFlowModel
    from examples.safeflow.reflow import rollout_conditions

    streamed = []
    real = rollout.stream

    def recording(gen, e, frames, seed=0, history=None, latencies=None):
        streamed.append(int(e[0] > 0))  # which of the two prompts (their first entries differ in sign)
        return real(gen, e, frames, seed=seed, history=history)

    monkeypatch.setattr(rollout, "stream", recording)
    torch.manual_seed(0)
    model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True)
    emb = np.full((2, 384), 1 / np.sqrt(384), np.float32)
    emb[0, 0] = -emb[0, 0]
    scales = torch.tensor([[3.0, 2.0], [8.0, 5.0]])
    rc = rollout_conditions(model, emb, 2 * 8, frames=24, seed=3, cfg=(1.0, 1.0), prompt_cfg=scales)
    assert len(streamed) == 8 and 0 < sum(streamed) < 8  # both prompts drawn
    want = scales[torch.tensor(streamed).repeat_interleave(2)]  # two cuts per 24-frame rollout
    torch.testing.assert_close(rc["cfg"], want, rtol=0, atol=0)
    with pytest.raises(ValueError, match="one \\(start, end\\) per prompt"):
        rollout_conditions(model, emb, 2, frames=24, prompt_cfg=scales[:1])
