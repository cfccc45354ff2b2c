"""The prompt clock (train.py --clock): frames since the prompted action began, as the training
windows carry it, as a clocked velocity field reads it and as the generator counts it."""

import numpy as np
import pytest
import torch

from examples.safeflow.data import CLOCK_CAP, Clip, action_start, make_windows, stand_pose
from examples.safeflow.features import encode, euler_zyx_to_quat, foot_contacts
from examples.safeflow.flow import VelocityField, condition_row
from examples.safeflow.generator import SafeFlowGenerator, SafeFlowModel
from examples.safeflow.rollout import stream
from examples.safeflow.rollout_training import RolloutPool
from flowguard.errors import InputValidationError

LEAD_IN = 25


@pytest.fixture(scope="module")
def kin():
    from examples.safeflow.fk import G1Kinematics

    return G1Kinematics()


def _clip_with_lead_in(T=120):
    """Still for LEAD_IN frames, then walking along x at 0.5 m/s with the left knee (joint 3) on a
    strictly rising ramp, so every moving frame's knee angle names its frame."""
    jp = np.zeros((T, 29))
    jp[:, 3] = 0.3 + 0.004 * np.maximum(np.arange(T) - LEAD_IN + 1, 0)
    x = 0.5 / 50.0 * np.maximum(np.arange(T) - LEAD_IN + 1, 0)
    root = np.c_[x, np.zeros(T), np.full(T, 0.78)]
    quat = np.tile(euler_zyx_to_quat(np.array([0.0, 0.0, 0.0])), (T, 1))
    return Clip("ramp_walk", jp, root, quat, ["walk forward"], "walk")


def test_windows_carry_the_frames_since_the_action_began(kin):
    clip = _clip_with_lead_in()
    assert action_start(clip) == LEAD_IN
    win = make_windows([clip], kin, onset_per_clip=4, seed=3)
    real = (win.clip_ids == 0) & ~win.synthetic_onset
    s = np.arange(real.sum())                        # real windows are stored frame by frame
    moving = real & ~win.stand
    np.testing.assert_array_equal(win.clock[moving], np.maximum(0, s + 2 - LEAD_IN)[moving[real]])
    # stand windows: a clock anywhere in [0, cap] ("stand" is the same whenever it is asked for)
    st = win.clock[win.stand]
    assert len(st) > 5 and st.min() >= 0 and st.max() <= CLOCK_CAP and len(np.unique(st)) > 3
    # synthetic onsets: once past the blend, the window's last frame is the clip's frame
    # action_start + clock + 7 (found by the knee ramp in the clip's own encoding, not by the formula)
    con = foot_contacts(kin, clip.joint_pos, clip.root_pos, clip.root_quat, 50.0)
    f = encode(clip.joint_pos, clip.root_pos, clip.root_quat, con)
    knee = f[:, 10 + 3]
    syn = np.flatnonzero(win.synthetic_onset)
    matched = 0
    for r in syn:
        hits = [np.flatnonzero(np.abs(knee - v) < 1e-6) for v in win.feat[r, -3:, 10 + 3]]
        # the last three frames on three consecutive moving clip frames (a blend frame can cross a
        # clip value once, never three in a row)
        if all(len(h) == 1 and h[0] > LEAD_IN for h in hits) and hits[2][0] - hits[0][0] == 2:
            assert hits[2][0] == LEAD_IN + win.clock[r] + 7
            matched += 1
    assert matched >= 4 and win.clock[syn].min() == 0  # the natural onset starts at 0


def test_late_onsets_start_the_action_from_its_first_frames_at_a_running_clock(kin):
    """``late_onsets_per_clip`` (train.py --late-onsets): rows that start the clip's action from its first moving frames
    with the clock 1..CLOCK_CAP frames on; without them the windows are those of a run without the option."""
    from examples.safeflow.data import late_onset_windows

    clip = _clip_with_lead_in()
    plain = make_windows([clip], kin, onset_per_clip=4, seed=3)
    again = make_windows([clip], kin, onset_per_clip=4, seed=3, late_onsets_per_clip=0)
    assert np.array_equal(plain.feat, again.feat) and np.array_equal(plain.clock, again.clock)
    late = make_windows([clip], kin, onset_per_clip=4, seed=3, late_onsets_per_clip=6)
    n = len(late.feat) - len(plain.feat)
    assert n > 0 and np.array_equal(late.feat[:len(plain.feat)], plain.feat)
    assert late.synthetic_onset[len(plain.feat):].all() and late.onset[len(plain.feat):].all()
    feat, cids, clocks = late_onset_windows([clip], stand_pose([clip]), kin, 6, np.random.default_rng(0))
    assert len(feat) > 0 and (cids == 0).all()
    # past the blend, a window's last frame is a clip frame of the action's first ~30 (the knee ramp names it),
    # and its clock runs 1..CLOCK_CAP frames ahead of that frame's own clock
    con = foot_contacts(kin, clip.joint_pos, clip.root_pos, clip.root_quat, 50.0)
    knee = encode(clip.joint_pos, clip.root_pos, clip.root_quat, con)[:, 10 + 3]
    delays = []
    for r in range(len(feat)):
        hits = [np.flatnonzero(np.abs(knee - v) < 1e-6) for v in feat[r, -3:, 10 + 3]]
        if all(len(h) == 1 and h[0] > LEAD_IN for h in hits) and hits[2][0] - hits[0][0] == 2:
            own_clock = hits[2][0] - LEAD_IN - 7
            assert 0 <= own_clock <= 30
            delays.append(clocks[r] - own_clock)
    assert len(delays) >= 6 and min(delays) >= 1 and max(delays) <= CLOCK_CAP and len(set(delays)) >= 4


def _tiny_field(clock: bool) -> VelocityField:
    torch.manual_seed(0)
    return VelocityField(d_model=32, layers=1, heads=2, adaln=True, clock=clock)


def test_a_clocked_field_starts_as_the_unclocked_one_and_reads_the_clock_up_to_the_cap():
    plain, clocked = _tiny_field(False), _tiny_field(True)
    for f in (plain, clocked):  # non-zero gates and output so the condition reaches the velocity
        for p in f.parameters():
            torch.nn.init.normal_(p, std=0.2)
    missing, unexpected = clocked.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("clock_mlp.") for k in missing)
    torch.nn.init.zeros_(clocked.clock_mlp[2].weight)
    torch.nn.init.zeros_(clocked.clock_mlp[2].bias)
    g = torch.Generator().manual_seed(1)
    z, u = torch.randn(3, 64, generator=g), torch.rand(3, generator=g)
    hist, text = torch.randn(3, 2, 56, generator=g), torch.randn(3, 384, generator=g)
    v0 = plain(z, u, hist, text)
    for c in (0.0, 40.0, 500.0):  # zero-initialised clock embedding: exactly the plain field
        v = clocked(z, u, hist, condition_row(text, torch.full((3,), c)))
        torch.testing.assert_close(v, v0, rtol=0, atol=1e-6)
    torch.nn.init.normal_(clocked.clock_mlp[2].weight, std=0.5)
    read = {c: clocked(z, u, hist, condition_row(text, torch.full((3,), c))) for c in (0.0, 40.0, CLOCK_CAP, 500.0)}
    assert (read[0.0] - read[40.0]).abs().max() > 1e-3
    torch.testing.assert_close(read[500.0], read[float(CLOCK_CAP)])  # past the cap: read as the cap
    # classifier-free guidance drops the text, not the clock
    mask = torch.zeros(3, dtype=torch.bool)
    n0 = clocked(z, u, hist, condition_row(text, torch.zeros(3)), mask)
    n40 = clocked(z, u, hist, condition_row(text, torch.full((3,), 40.0)), mask)
    assert (n0 - n40).abs().max() > 1e-3
    with pytest.raises(ValueError, match="385"):
        clocked(z, u, hist, text)
    with pytest.raises(ValueError, match="384"):
        plain(z, u, hist, condition_row(text, torch.zeros(3)))
    with pytest.raises(ValueError, match="adaln"):
        VelocityField(adaln=False, clock=True)


def _clocked_generator() -> SafeFlowGenerator:
    torch.manual_seed(0)
    model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True, clock=True)
    assert model.config["clock"] is True
    return SafeFlowGenerator(model, "reflow", num_threads=None)


def test_the_generator_counts_the_clock_per_prompt_and_restarts_it():
    gen = _clocked_generator()
    seen = []
    probe = lambda fn, z, u, cond: seen.append(float(cond["text"][0, -1]))  # noqa: E731
    rng = np.random.default_rng(0)
    e1, e2 = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 384)).astype(np.float32))
    h = gen.initial_history()
    for e in (e1, e1, e1, e2, e2):
        h = gen.sample(h, e, probe=probe, seed=0).tail(2)
    gen.start_stream()
    gen.sample(h, e2, probe=probe, seed=0)
    assert seen == [0.0, 8.0, 16.0, 0.0, 8.0, 0.0]
    seen.clear()
    for _ in range(2):  # every streamed rollout starts its prompt at 0
        stream(gen, e1, 20)
        seen.append(gen._clock[1])
    assert seen == [16, 16]
    assert float(gen.make_cond(h, e1)["text"][0, -1]) == 24.0  # what the next sample of e1 reads
    assert float(gen.make_cond(h, e2)["text"][0, -1]) == 0.0
    with pytest.raises(InputValidationError, match="clock"):
        gen.make_cond(h, e1, clock=-8.0)
    with pytest.raises(InputValidationError, match="clock"):
        gen.make_cond(h, e1, clock=float("nan"))
    assert gen.make_cond(h, e1, clock=24.0)["text"].shape == (1, 385)
    # a bad input does not advance the clock
    before = gen._clock
    with pytest.raises(InputValidationError):
        gen.sample(h, np.full(384, np.nan, np.float32))
    assert gen._clock == before


def test_rollout_pool_rows_carry_the_clock_of_the_window_they_train_on(kin):
    gen = _clocked_generator()
    n, L = 40, 10
    fn = torch.randn(n, L, 56) * 0.1
    clock = torch.arange(n, dtype=torch.float32) * 3.0
    emb = torch.nn.functional.normalize(torch.randn(2, 384), dim=-1)
    starts = {1: np.arange(0, 20), 2: np.arange(0, 12)}
    pool = RolloutPool(gen.model, kin, fn, np.zeros((n, 1), int), emb, starts, np.ones(n), fps=50.0, nfe=1,
                       cfg=(1.0, 1.0), clock=clock)
    windows, text, depth = pool.generate(16, np.random.default_rng(0), lambda pid, rng: pid[:, 0])
    assert text.shape == (16, 385) and windows.shape == (16, L, 56)
    last = (text[:, -1] / 3.0).round().long().numpy()
    for d in (1, 2):  # each row's clock is that of the chain's last window, 8 frames per primitive on
        rows = last[depth == d] - 8 * d
        assert np.isin(rows, starts[d]).all()
        torch.testing.assert_close(windows[depth == d, 2:], fn[last[depth == d], 2:])


def test_a_lagged_clock_reads_each_row_up_to_max_lag_frames_late_and_nothing_else():
    from examples.safeflow.flow import with_clock_lag

    torch.manual_seed(0)
    rows = condition_row(torch.randn(4000, 384), torch.arange(4000.0) % 200)
    got = with_clock_lag(rows, 40, torch.Generator().manual_seed(3))
    torch.testing.assert_close(got[:, :384], rows[:, :384])  # the embeddings untouched
    lag = got[:, -1] - rows[:, -1]
    assert torch.equal(lag, lag.round()) and lag.min() == 0 and lag.max() == 40  # whole frames, both ends reached
    counts = torch.bincount(lag.long(), minlength=41).float()
    assert counts.min() > 0.5 * counts.mean()  # uniform over the 41 lags (~98 each)
    assert abs(float(lag.mean()) - 20.0) < 1.0
    assert torch.equal(rows[:, -1], torch.arange(4000.0) % 200)  # the input is not modified in place
    assert with_clock_lag(rows, 0, torch.Generator()) is rows  # 0: no lag, no draw
    again = with_clock_lag(rows, 40, torch.Generator().manual_seed(3))
    assert torch.equal(again, got)  # its own stream: the same generator seed, the same lags


@pytest.mark.parametrize("argv", [["--clock", "--legacy"], ["--clock", "--student-adv", "0.1"], ["--clock", "--resume"],
                                  ["--clock-lag", "8"], ["--clock", "--clock-lag", "-1"], ["--late-onsets", "4"],
                                  ["--clock", "--late-onsets", "-1"]])
def test_clock_training_options_fail_closed(argv, capsys, tmp_path):
    """The clock conditions AdaLN blocks, the critic reads embeddings alone, a resumed field that
    was trained without the clock cannot read one without training it (--fresh-flow or --continue-flow),
    and a clock lag and late onsets need a clock."""
    from examples.safeflow.train import main

    if argv[-1] == "--resume":  # an unclocked checkpoint (the shipped one reads the clock since the eighteenth round)
        model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True)
        torch.save({"config": model.config, "state_dict": model.state_dict()}, tmp_path / "plain.pt")
        argv = argv + [str(tmp_path / "plain.pt")]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_the_clock_can_start_later_and_refuses_a_bad_start(tmp_path):
    """``clock_start`` (``fidelity_eval --clock-start``): every prompt's first sample reads it, the next 8 frames more."""
    torch.manual_seed(0)
    model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True, clock=True)
    gen = SafeFlowGenerator(model, "reflow", num_threads=None, clock_start=40)
    seen = []
    probe = lambda fn, z, u, cond: seen.append(float(cond["text"][0, -1]))  # noqa: E731
    e = np.full(384, 1 / np.sqrt(384), np.float32)
    h = gen.initial_history()
    for _ in range(2):
        h = gen.sample(h, e, probe=probe, seed=0).tail(2)
    gen.start_stream()
    gen.sample(h, e, probe=probe, seed=0)
    assert seen == [40.0, 48.0, 40.0]
    for bad in (-1.0, float("nan"), float("inf"), True, "40"):
        with pytest.raises(InputValidationError, match="clock_start"):
            SafeFlowGenerator(model, "reflow", num_threads=None, clock_start=bad)
    from examples.safeflow.fidelity_eval import main

    for bad in ("-1", "nan"):
        assert main(["--set", "dev", "--out", str(tmp_path / "x.csv"), "--clock-start", bad]) == 2
    assert not (tmp_path / "x.csv").exists()


def test_a_resumed_clocked_checkpoint_refuses_the_critic(tmp_path, capsys):
    """The clock is read from a resumed checkpoint, so the critic's refusal holds without --clock too."""
    from examples.safeflow.train import main

    model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True, clock=True)
    torch.save({"config": model.config, "state_dict": model.state_dict()}, tmp_path / "clocked.pt")
    with pytest.raises(SystemExit) as exc:
        main(["--resume", str(tmp_path / "clocked.pt"), "--student-adv", "0.1"])
    assert exc.value.code == 2 and "clocked" in capsys.readouterr().err


def test_a_resumed_unclocked_model_gains_a_clock_that_starts_as_no_clock():
    """``--clock --continue-flow`` on an unclocked checkpoint (train.with_clock_input): the same velocities for
    every clock until the clock input trains, every resumed weight kept, and the clock MLP trainable."""
    from examples.safeflow.train import with_clock_input

    torch.manual_seed(0)
    plain = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True)
    with torch.no_grad():  # a "trained" model: no zero-started output layer left
        for p in plain.parameters():
            p.add_(0.1 * torch.randn_like(p))
    ck = {"config": plain.config, "state_dict": plain.state_dict()}
    clocked = with_clock_input(ck)
    assert clocked.config["clock"] and clocked.flow.clock_mlp is not None
    for k, v in plain.state_dict().items():
        assert torch.equal(clocked.state_dict()[k], v)
    z, u, hist = torch.randn(5, 64), torch.rand(5), torch.randn(5, 2, 56)
    text = torch.randn(5, 384)
    with torch.no_grad():
        want = plain.flow(z, u, hist, text)
        for c in (0.0, 40.0, 500.0):
            got = clocked.flow(z, u, hist, condition_row(text, torch.full((5,), c)))
            torch.testing.assert_close(got, want)
    assert all(p.requires_grad for p in clocked.flow.clock_mlp.parameters())
    # one gradient step on the clock input alone: the field now reads the clock
    opt = torch.optim.SGD(clocked.flow.clock_mlp.parameters(), 1.0)
    out = clocked.flow(z, u, hist, condition_row(text, torch.full((5,), 40.0)))
    (out - 1.0).pow(2).mean().backward()
    opt.step()
    with torch.no_grad():
        a = clocked.flow(z, u, hist, condition_row(text, torch.full((5,), 0.0)))
        b = clocked.flow(z, u, hist, condition_row(text, torch.full((5,), 100.0)))
    assert not torch.allclose(a, b)
    bad = {"config": plain.config, "state_dict": {k: v for k, v in plain.state_dict().items() if "vae" not in k}}
    with pytest.raises(SystemExit, match="does not match"):
        with_clock_input(bad)


def test_a_clock_state_carries_one_stream_across_generators():
    """clock_state / restore_clock (student_gap.mixed_stream: teacher and student segments in one stream)."""
    torch.manual_seed(0)
    model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True, clock=True)
    a = SafeFlowGenerator(model, "reflow", num_threads=None)
    b = SafeFlowGenerator(model, "flow", num_threads=None)
    e = np.full(384, 1 / np.sqrt(384), np.float32)
    h = a.initial_history()
    for _ in range(3):
        h = a.sample(h, e, seed=0).tail(2)
    assert a.next_clock(e) == 24.0 and b.next_clock(e) == 0.0
    b.restore_clock(a.clock_state())
    assert b.next_clock(e) == 24.0
    b.sample(h, e, seed=0)
    assert b.next_clock(e) == 32.0 and a.next_clock(e) == 24.0  # a state is a copy, not a shared counter
    b.restore_clock(None)
    assert b.next_clock(e) == 0.0


def test_the_generator_speaks_flowguards_stream_state_protocol():
    """protocols.stream_state / restore_stream_state: what a Gate with lookahead uses to forget a dropped sample."""
    from flowguard.protocols import restore_stream_state, stream_state

    torch.manual_seed(0)
    model = SafeFlowModel(d_model=32, layers=1, heads=2, hidden=64, adaln=True, clock=True)
    gen = SafeFlowGenerator(model, "reflow", num_threads=None)
    e = np.full(384, 1 / np.sqrt(384), np.float32)
    h = gen.initial_history()
    for _ in range(2):
        h = gen.sample(h, e, seed=0).tail(2)
    saved = stream_state(gen)
    gen.sample(h, e, seed=0)  # a sample that is then dropped
    assert gen.next_clock(e) == 24.0
    restore_stream_state(gen, saved)
    assert gen.next_clock(e) == 16.0
    restore_stream_state(gen, None)  # a generator that keeps nothing: nothing restored
    assert gen.next_clock(e) == 16.0
    assert stream_state(object()) is None

    class OnlyReads:
        def stream_state(self):
            return 1

    assert stream_state(OnlyReads()) is None  # half the protocol is none of it
