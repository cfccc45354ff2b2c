"""The student soup: the mean of several NFE-1 students distilled from one teacher."""

from __future__ import annotations

import pytest
import torch

from examples.safeflow.generator import SafeFlowModel
from examples.safeflow.student_soup import TEXT_BUFFERS, average_students, main
from flowguard.errors import CalibrationFileError
from safeflow_parts import members_command_refuses_then_writes


def _students(n: int) -> list[dict]:
    """``n`` checkpoints of one small random teacher (with a prompt bank) whose students were moved apart."""
    torch.manual_seed(3)
    base = SafeFlowModel(adaln=True, text_bank=4, d_model=32, hidden=64)
    for p in base.parameters():
        p.data.normal_(0.0, 0.05)
    base.flow.text_bank.normal_()
    base.reflow.text_bank.copy_(base.flow.text_bank)
    out = []
    for i in range(n):
        sd = {k: v.clone() for k, v in base.state_dict().items()}
        g = torch.Generator().manual_seed(100 + i)
        for k, v in sd.items():
            if k.startswith("reflow.") and not k.endswith(TEXT_BUFFERS):
                sd[k] = v + 0.02 * torch.randn(v.shape, generator=g)
            elif k.endswith(TEXT_BUFFERS):  # a train.py save re-encodes the prompts: float noise
                sd[k] = v + 1e-7 * torch.randn(v.shape, generator=g)
        out.append({"config": base.config, "state_dict": sd, "prompts": ["walk", "stand"], "train_seconds": 10.0 + i})
    return out


def test_the_soup_is_the_mean_student_on_the_first_members_teacher_and_loads_strictly():
    members = _students(3)
    soup = average_students(members)
    sd = soup["state_dict"]
    learned = [k for k in sd if k.startswith("reflow.") and not k.endswith(TEXT_BUFFERS)]
    assert len(learned) > 10
    for k in learned:  # float64 reference mean
        ref = sum(m["state_dict"][k].double() for m in members) / 3
        torch.testing.assert_close(sd[k].double(), ref, rtol=0, atol=1e-7)
        assert not torch.equal(sd[k], members[0]["state_dict"][k])  # it moved: the mean, not member 0
    for k, v in members[0]["state_dict"].items():  # teacher, VAE and every text buffer: member 0's, untouched
        if k not in learned:
            assert torch.equal(sd[k], v), k
    assert len(soup["student_soup"]) == 3 and len({m["student_digest"] for m in soup["student_soup"]}) == 3
    model = SafeFlowModel(**soup["config"])
    model.load_state_dict(sd)  # strict
    # a soup of one student with itself is that student, output for output
    same = average_students([members[1], members[1]])
    twin = SafeFlowModel(**soup["config"])
    twin.load_state_dict(same["state_dict"])
    one = SafeFlowModel(**soup["config"])
    one.load_state_dict(members[1]["state_dict"])
    g = torch.Generator().manual_seed(1)
    z, u, h, t = torch.randn(4, 64, generator=g), torch.zeros(4), torch.randn(4, 2, 56, generator=g), \
        torch.randn(4, 384, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(twin.reflow(z, u, h, t), one.reflow(z, u, h, t), rtol=0, atol=0)
        assert (model.reflow(z, u, h, t) - one.reflow(z, u, h, t)).abs().max() > 1e-4


def test_students_of_another_teacher_or_prompt_reading_are_refused():
    a, b = _students(2)
    flow_key = next(k for k in b["state_dict"] if k.startswith("flow.") and not k.endswith(TEXT_BUFFERS))
    vae_key = next(k for k in b["state_dict"] if k.startswith("vae."))
    for key, message in ((flow_key, "same teacher"), (vae_key, "same teacher")):
        other = {**b, "state_dict": {**b["state_dict"], key: b["state_dict"][key] + 1e-6}}
        with pytest.raises(CalibrationFileError, match=message):
            average_students([a, other])
    bank = "reflow.text_bank"
    far = {**b, "state_dict": {**b["state_dict"], bank: b["state_dict"][bank] + 1e-3}}
    with pytest.raises(CalibrationFileError, match="reads the prompts otherwise"):
        average_students([a, far])
    with pytest.raises(CalibrationFileError, match="prompts"):
        average_students([a, {**b, "prompts": ["walk"]}])
    with pytest.raises(CalibrationFileError, match="config"):
        average_students([a, {**b, "config": {**b["config"], "d_model": 64}}])
    with pytest.raises(CalibrationFileError, match="at least two"):
        average_students([a])


def test_the_command_writes_a_loadable_soup_and_exits_2_on_bad_members(tmp_path, capsys):
    a, b = _students(2)
    out = members_command_refuses_then_writes(main, a, b, tmp_path, capsys)
    ck = torch.load(out, map_location="cpu", weights_only=True)
    SafeFlowModel(**ck["config"]).load_state_dict(ck["state_dict"])
