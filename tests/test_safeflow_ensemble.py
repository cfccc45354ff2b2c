"""The teacher ensemble: flows trained on one VAE, averaged in velocity, stored in half precision."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from examples.safeflow.ensemble import assemble, storage_state_dict
from examples.safeflow.flow import FlowEnsemble, VelocityField, guided_cfg_velocity
from examples.safeflow.generator import SafeFlowModel
from examples.safeflow.text_keys import with_keys
from safeflow_parts import members_command_refuses_then_writes
from flowguard.errors import CalibrationFileError


def _member(seed: int, shared: dict | None = None) -> dict:
    """A small single-flow checkpoint; ``shared`` (a state dict) supplies the VAE and text buffers."""
    torch.manual_seed(seed)
    m = SafeFlowModel(adaln=True, text_bank=4, d_model=32, hidden=64)
    for p in m.parameters():
        p.data.normal_(0.0, 0.05)  # non-zero gates and outputs, so every member's velocity differs
    if shared is not None:
        m.load_state_dict({k: v for k, v in shared.items() if not k.startswith(("flow.blocks", "flow.z_in", "flow.out"))},
                          strict=False)
    else:
        m.flow.text_bank.normal_()
    return {"config": m.config, "state_dict": {k: v.clone() for k, v in m.state_dict().items()},
            "prompts": ["walk", "stroll", "crawl", "stand"]}


def _members(n: int) -> list[dict]:
    first = _member(0)
    return [first] + [_member(i, first["state_dict"]) for i in range(1, n)]


def _inputs(b: int = 5):
    g = torch.Generator().manual_seed(7)
    return (torch.randn(b, 64, generator=g), torch.rand(b, generator=g), torch.randn(b, 2, 56, generator=g),
            torch.randn(b, 384, generator=g))


def test_the_ensemble_velocity_is_the_mean_of_its_members_with_and_without_cfg():
    fields = []
    for seed in range(3):
        torch.manual_seed(seed)
        f = VelocityField(adaln=True, d_model=32, text_bank=4)
        for p in f.parameters():
            p.data.normal_(0.0, 0.05)
        fields.append(f)
    for f in fields[1:]:
        f.text_bank.copy_(fields[0].text_bank)
    ens = FlowEnsemble(fields)
    z, u, h, t = _inputs()
    mean = sum(f(z, u, h, t) for f in fields) / 3
    torch.testing.assert_close(ens(z, u, h, t), mean, rtol=1e-6, atol=1e-6)
    # CFG is linear in the velocity, so the ensemble's guided velocity is the mean of the members'
    s0, s1 = torch.full((5,), 3.0), torch.full((5,), 2.0)
    guided = sum(guided_cfg_velocity(f, z, u, h, t, s0, s1) for f in fields) / 3
    torch.testing.assert_close(guided_cfg_velocity(ens, z, u, h, t, s0, s1), guided, rtol=1e-5, atol=1e-6)
    # the members really differ (otherwise the mean would test nothing)
    assert (fields[0](z, u, h, t) - fields[1](z, u, h, t)).abs().max() > 1e-3
    with pytest.raises(ValueError, match="two"):
        FlowEnsemble(fields[:1])


def test_an_assembled_checkpoint_loads_strictly_and_its_flow_is_the_rounded_members_mean():
    members = _members(3)
    ck = assemble(members)
    assert ck["config"]["flow_members"] == 3 and len(ck["ensemble"]) == 3
    # members' parameters are stored in half precision, their text buffers and everything else not
    assert ck["state_dict"]["flow.members.2.z_in.weight"].dtype == torch.float16
    assert ck["state_dict"]["flow.members.2.text_bank"].dtype == torch.float32
    assert all(v.dtype == torch.float32 for k, v in ck["state_dict"].items() if k.startswith(("vae.", "reflow.")))
    model = SafeFlowModel(**ck["config"])
    model.load_state_dict(ck["state_dict"])  # strict; half -> float32
    z, u, h, t = _inputs()
    ref = []
    for m in members:
        single = SafeFlowModel(**m["config"])
        sd = {k: (v.half().float() if k.startswith("flow.") and v.is_floating_point()
                  and not k.endswith(("text_mean", "text_bank")) else v) for k, v in m["state_dict"].items()}
        single.load_state_dict(sd)
        ref.append(single.flow(z, u, h, t))
    with torch.no_grad():
        torch.testing.assert_close(model.flow(z, u, h, t), sum(ref) / 3, rtol=1e-5, atol=1e-6)
    # the student and the VAE are the first member's, untouched
    for k, v in members[0]["state_dict"].items():
        if k.startswith(("reflow.", "vae.")):
            torch.testing.assert_close(model.state_dict()[k], v, rtol=0, atol=0)


def test_members_that_do_not_share_the_vae_or_the_prompts_are_refused():
    members = _members(2)
    other_vae = {**members[1], "state_dict": dict(members[1]["state_dict"])}
    k = next(k for k in other_vae["state_dict"] if k.startswith("vae."))
    other_vae["state_dict"][k] = other_vae["state_dict"][k] + 1e-3
    with pytest.raises(CalibrationFileError, match="same VAE"):
        assemble([members[0], other_vae])
    with pytest.raises(CalibrationFileError, match="prompts"):
        assemble([members[0], {**members[1], "prompts": ["walk"]}])
    with pytest.raises(CalibrationFileError, match="at least two"):
        assemble(members[:1])
    with pytest.raises(CalibrationFileError, match="already an ensemble"):
        assemble([assemble(members), members[0]])


def test_keys_reach_every_member_and_the_stored_half_precision_round_trips():
    ck = assemble(_members(2))
    keys = np.random.default_rng(0).normal(size=(6, 384)).astype(np.float32)
    keyed = with_keys(ck, keys, np.array([0, 1, 2, 3, 0, 2]))
    model = SafeFlowModel(**keyed["config"])
    model.load_state_dict(keyed["state_dict"])  # strict: every member and the student have the key buffers
    for net in (*model.flow.members, model.reflow):
        np.testing.assert_array_equal(net.key_bank.numpy(), keys)
    # re-saving what was loaded gives back the stored tensors bit for bit (train.py saves this way)
    again = storage_state_dict(model.state_dict())
    for k, v in keyed["state_dict"].items():
        assert again[k].dtype == v.dtype, k
        torch.testing.assert_close(again[k], v, rtol=0, atol=0)


def test_train_refuses_to_retrain_an_ensemble_or_start_from_a_member_it_lacks(tmp_path, capsys):
    from examples.safeflow import train

    path = tmp_path / "ens.pt"
    torch.save(assemble(_members(2)), path)
    for extra, message in ((["--fresh-flow"], "single-flow checkpoint"), (["--continue-flow"], "single-flow checkpoint"),
                           (["--student-member", "2"], "has 2 member")):
        with pytest.raises(SystemExit) as exc:
            train.main(["--resume", str(path), "--out", str(tmp_path / "out"), *extra])
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_the_ensemble_command_exits_2_with_one_line_on_a_missing_or_foreign_member(tmp_path, capsys):
    from examples.safeflow.ensemble import main

    out = members_command_refuses_then_writes(main, *_members(2), tmp_path, capsys)
    assert torch.load(out, map_location="cpu", weights_only=True)["config"]["flow_members"] == 2
