"""A deeper NFE-1 student starts as exactly its teacher: the extra adaLN-Zero blocks are the identity."""

from __future__ import annotations

import pytest
import torch

from examples.safeflow.flow import VelocityField
from examples.safeflow.generator import SafeFlowModel


def _random_field(layers: int) -> VelocityField:
    torch.manual_seed(0)
    f = VelocityField(adaln=True, layers=layers, text_bank=4)
    for p in f.parameters():
        p.data.normal_(0.0, 0.05)  # non-zero gates everywhere, so every block acts
    f.text_bank.normal_()
    return f


def test_a_deeper_student_loaded_from_its_teacher_computes_the_same_velocity():
    teacher = _random_field(3)
    student = VelocityField(adaln=True, layers=5, text_bank=4)
    student.load_from_shallower(teacher.state_dict())
    z, u, h, t = torch.randn(6, 64), torch.rand(6), torch.randn(6, 2, 56), torch.randn(6, 384)
    torch.testing.assert_close(student(z, u, h, t), teacher(z, u, h, t), rtol=0, atol=0)
    # the extra blocks do train: their gates get a gradient
    student(z, u, h, t).square().sum().backward()
    assert student.blocks[4].mod[1].weight.grad.abs().sum() > 0


def test_only_a_shallower_field_of_the_same_shape_loads():
    student = VelocityField(adaln=True, layers=4, text_bank=4)
    with pytest.raises(ValueError, match="same shape"):
        student.load_from_shallower(VelocityField(adaln=True, layers=3, d_model=64, text_bank=4).state_dict())
    with pytest.raises(ValueError, match="AdaLN"):
        VelocityField(layers=4).load_from_shallower(VelocityField(layers=3).state_dict())


def test_the_student_depth_is_stored_in_the_config_and_reloads():
    m = SafeFlowModel(adaln=True, text_bank=4, reflow_layers=4)
    again = SafeFlowModel(**m.config)
    again.load_state_dict(m.state_dict())  # strict
    assert len(again.reflow.blocks) == 4 and len(again.flow.blocks) == 3
    assert "reflow_layers" not in SafeFlowModel(adaln=True, text_bank=4, reflow_layers=3).config
