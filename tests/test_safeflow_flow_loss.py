"""The velocity field's training loss (examples/safeflow/reflow.flow_loss) and its still term
(train.py --flow-still-weight): analytic cases with a field whose straight-path end point is known."""

from __future__ import annotations

import pytest
import torch
from safeflow_parts import RootDecoder


class _ExactField(torch.nn.Module):
    """The exact rectified-flow field of a point mass at ``c``: v(z, u) = (c - z) / (1 - u). Its flow
    loss on z1 = c is zero for every noise and time, and its end point z_u + (1 - u) v is c."""

    def __init__(self, c):
        super().__init__()
        self.c = c

    def forward(self, z, u, hist, text, mask=None, hist_mask=None):
        return (self.c - z) / (1 - u[:, None])


def _rows(n=4):
    c = torch.tensor([0.5, 0.0, 0.0, 0.0])
    return c, c.expand(n, 4).clone(), torch.zeros(n, 2, 56), torch.zeros(n, 384)


def test_the_flow_loss_is_zero_for_the_exact_field_and_positive_for_another():
    from examples.safeflow.reflow import flow_loss

    c, z1, hist, text = _rows()
    torch.manual_seed(0)
    assert float(flow_loss(_ExactField(c), z1, hist, text)) < 1e-10
    torch.manual_seed(0)  # another target than the field's point mass: the regression error is back
    assert float(flow_loss(_ExactField(c), z1 + 1.0, hist, text)) > 0.1


def test_the_still_term_is_the_stand_rows_decoded_root_motion_times_their_share():
    from examples.safeflow.reflow import flow_loss

    c, z1, hist, text = _rows()
    still = torch.tensor([True, False, False, False])
    # the end point of every row is c = [0.5, 0, 0, 0]: root_motion (2 * 0.5)^2 / 3 = 1 / 3 mm^2 per frame
    got = flow_loss(_ExactField(c), z1, hist, text, still=still, still_weight=3.0, decoder=RootDecoder())
    assert float(got) == pytest.approx(3.0 * 0.25 * (1 / 3), abs=1e-6)
    two = flow_loss(_ExactField(c), z1, hist, text, still=torch.tensor([True, True, False, False]), still_weight=3.0,
                    decoder=RootDecoder())
    assert float(two) == pytest.approx(3.0 * 0.5 * (1 / 3), abs=1e-6)
    # no stand rows, or weight 0: the plain loss
    for kw in ({"still": torch.zeros(4, dtype=torch.bool), "still_weight": 3.0}, {"still": still, "still_weight": 0.0}):
        assert float(flow_loss(_ExactField(c), z1, hist, text, decoder=RootDecoder(), **kw)) < 1e-10
    # a field at rest pays nothing: the term is the root motion, not any deviation
    rest = torch.zeros(4)
    assert float(flow_loss(_ExactField(rest), rest.expand(4, 4).clone(), hist, text, still=still, still_weight=3.0,
                           decoder=RootDecoder())) < 1e-10


def test_the_still_term_needs_a_decoder():
    from examples.safeflow.reflow import flow_loss

    c, z1, hist, text = _rows()
    with pytest.raises(ValueError, match="decoder"):
        flow_loss(_ExactField(c), z1, hist, text, still=torch.ones(4, dtype=torch.bool), still_weight=1.0)


def test_the_still_term_trains_the_stand_rows_root_to_rest():
    """Optimiser steps on a free end point b: with the still term the stand rows' decoded root motion
    falls, without it the field keeps the data's c (the plain loss has its minimum there)."""
    from examples.safeflow.reflow import flow_loss, root_motion

    class _Offset(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.b = torch.nn.Parameter(torch.tensor([0.5, 0.0, 0.0, 0.0]))

        def forward(self, z, u, hist, text, mask=None, hist_mask=None):
            return (self.b - z) / (1 - u[:, None])

    c, z1, hist, text = _rows()
    still = torch.ones(4, dtype=torch.bool)
    motion = {}
    for w in (0.0, 10.0):
        torch.manual_seed(0)
        net = _Offset()
        opt = torch.optim.Adam(net.parameters(), 0.02)  # steps of bounded size: the loss has 1 / (1 - u)^2 in it
        for _ in range(100):
            loss = flow_loss(net, z1, hist, text, still=still, still_weight=w, decoder=RootDecoder())
            opt.zero_grad()
            loss.backward()
            opt.step()
        motion[w] = float(root_motion(RootDecoder(), hist[:1], net.b.detach()[None]))
    assert motion[10.0] < 0.5 * motion[0.0]


def test_commanded_stand_reads_the_embedding_of_clocked_and_unclocked_rows():
    from examples.safeflow.flow import VelocityField
    from examples.safeflow.reflow import commanded_stand

    torch.manual_seed(0)
    stand = torch.randn(2, 384)
    other = torch.randn(1, 384)
    text = torch.cat([stand, other])
    plain = VelocityField(latent_dim=4, d_model=8, layers=1, heads=1)
    assert commanded_stand(plain, text, stand).tolist() == [True, True, False]
    clocked = VelocityField(latent_dim=4, d_model=8, layers=1, heads=1, adaln=True, clock=True)
    rows = torch.cat([text, torch.tensor([[0.0], [40.0], [0.0]])], 1)
    assert commanded_stand(clocked, rows, stand).tolist() == [True, True, False]


@pytest.mark.parametrize("argv", [["--flow-still-weight", "-1"], ["--flow-still-weight", "nan"],
                                  ["--nominal-start-share", "1.5"], ["--nominal-start-share", "-0.1"],
                                  ["--nominal-start-share", "nan"]])
def test_a_bad_flow_still_weight_or_nominal_share_exits_2_with_one_line(argv, capsys):
    from examples.safeflow.train import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("share, want", [(0.0, 0), (1.0, 3)])
def test_dagger_rollouts_start_from_the_nominal_pose_at_the_asked_share(monkeypatch, share, want):
    """reflow.rollout_conditions(nominal_share=): the rollouts' start histories (train.py --nominal-start-share)."""
    import numpy as np

    from examples.safeflow import rollout
    from examples.safeflow.generator import SafeFlowModel
    from examples.safeflow.reflow import rollout_conditions

    starts = []
    real = rollout.stream

    def recording(gen, e, frames, seed=0, history=None, latencies=None):
        starts.append(None if history is None else history.joint_pos.copy())
        return real(gen, e, frames, seed=seed, history=history)

    monkeypatch.setattr(rollout, "stream", recording)
    torch.manual_seed(0)
    model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True)
    emb = np.full((2, 384), 1 / np.sqrt(384), np.float32)
    rc = rollout_conditions(model, emb, 3 * 2, frames=24, seed=0, cfg=(1.0, 1.0), nominal_share=share)
    assert len(rc["hist"]) == 6 and len(starts) == 3  # two cuts per 24-frame rollout
    from examples.safeflow.generator import SafeFlowGenerator

    nominal = SafeFlowGenerator(model, "reflow", num_threads=None).nominal_history().joint_pos
    assert sum(s is not None and np.array_equal(s, nominal) for s in starts) == want
    assert sum(s is None for s in starts) == 3 - want
