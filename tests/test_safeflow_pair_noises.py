"""Distillation pairs with several noises per condition (`train.py --pair-noises K`)."""

from __future__ import annotations

import pytest
import torch

from examples.safeflow.generator import SafeFlowModel, integrate
from examples.safeflow.guidance import GuidanceConfig
from examples.safeflow.reflow import repeat_rows, teacher_pairs
from safeflow_parts import small_model


def _teacher() -> SafeFlowModel:
    return small_model().eval()  # non-zero gates, so the end point depends on the noise


def _conditions(n: int) -> dict:
    g = torch.Generator().manual_seed(11)
    return {"hist": torch.randn(n, 2, 56, generator=g), "text": torch.randn(n, 384, generator=g),
            "cfg": torch.tensor([[3.0, 2.0]]).expand(n, 2)}


def test_each_condition_is_repeated_in_place_and_one_copy_is_the_conditions_themselves():
    cond = _conditions(3)
    assert repeat_rows(cond, 1) is cond
    rep = repeat_rows(cond, 4)
    for key, v in cond.items():
        assert rep[key].shape == (12, *v.shape[1:])
        for i in range(3):
            for j in range(4):
                torch.testing.assert_close(rep[key][4 * i + j], v[i], rtol=0, atol=0)


def test_the_copies_are_labelled_under_their_own_noise_by_the_teachers_own_map():
    model, cond = _teacher(), repeat_rows(_conditions(2), 3)
    z0, z1 = teacher_pairs(model, None, cond, GuidanceConfig(), nfe=3, guided=False, log=lambda *_: None)
    # the three copies of one condition carry three different noises and three different end points
    for i in range(2):
        rows = slice(3 * i, 3 * i + 3)
        assert torch.pdist(z0[rows]).min() > 1.0
        assert torch.pdist(z1[rows]).min() > 1e-4
    # every label is the teacher's end point for that row's noise alone (no mixing across copies)
    for r in (0, 4):
        one = integrate(model, model.flow, z0[r:r + 1], {k: v[r:r + 1] for k, v in cond.items()}, 3)
        torch.testing.assert_close(z1[r:r + 1], one, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("extra", [["--pair-noises", "0"], ["--pair-noises", "3"],
                                   ["--pair-noises", "8", "--reflow-pairs", "12"]])
def test_train_refuses_a_noise_count_that_does_not_divide_the_data_labels(tmp_path, capsys, extra):
    from examples.safeflow import train

    with pytest.raises(SystemExit) as exc:
        train.main(["--out", str(tmp_path / "out"), *extra])
    assert exc.value.code == 2 and "--pair-noises" in capsys.readouterr().err
