"""The Gate's lookahead: the next step is begun while this step's Stage 2 reading is computed.

The promise: the same decisions as a session without lookahead (same segments, same R, same
rejections and fallbacks), a begun step that does not continue the session is dropped unexecuted,
and a reading is still awaited before its segment is released (late = rejected).
"""

from __future__ import annotations

import numpy as np
import pytest
from gate_parts import OOD_PROMPT, TableEncoder

from flowguard.errors import ConfigError
from flowguard.gate import Gate, StageBudgets
from flowguard.instability import InstabilityMonitor
from flowguard.instability_async import ConcurrentInstabilityMonitor
from flowguard.kinematic import KinematicScreen
from flowguard.protocols import Segment
from flowguard.testing import ToyFlowGenerator

SCRIPT = (["walk forward"] * 5 + [OOD_PROMPT] * 3 + ["squat down"] * 4 + ["stand"] * 2 + ["wave"] * 6
          + ["walk forward"] * 4)


def gate_with(spec, parts, monitor, **kw):
    scorer, table = parts
    return Gate(semantic=scorer, instability=monitor, kinematic=KinematicScreen(spec, collision="spheres"),
                encoder=TableEncoder(table), budgets=StageBudgets(generator_ms=5000.0), **kw)


def concurrent(tau):
    return ConcurrentInstabilityMonitor(tau_stab=tau, method="central-diff", seed=0, parts=1, timeout_ms=5000.0,
                                        history_size=200)


def in_process(tau, dim):
    """The same field built by a worker process from its import string (the reference G1 joints)."""
    from flowguard.instability_process import ProcessInstabilityMonitor, VelocityFieldSpec

    field = VelocityFieldSpec("flowguard.testing:ToyFlowGenerator", dict(embedding_dim=dim, instability=2.0))
    return ProcessInstabilityMonitor(field, tau_stab=tau, method="central-diff", seed=0, parts=2, timeout_ms=5000.0,
                                     history_size=200)


class ClockedToy(ToyFlowGenerator):
    """The toy with a prompt clock, as the reference generator has: frames since the first sample of
    its embedding in this stream, shown in what it returns (every frame's first joint 1e-5 rad per
    clock frame off), with flowguard's optional stream-state protocol."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._clock = None
        self.clocks_read = []

    def start_stream(self):
        self._clock = None

    def stream_state(self):
        return self._clock

    def restore_stream_state(self, state):
        self._clock = state

    def sample(self, history, embedding, *, probe=None, seed=None):
        key = np.asarray(embedding).tobytes()
        clock = self._clock[1] + self.future_frames if self._clock is not None and self._clock[0] == key else 0
        self._clock = (key, clock)
        self.clocks_read.append(clock)
        seg = super().sample(history, embedding, probe=probe, seed=seed)
        q = np.array(seg.joint_pos)
        q[:, 0] += 1e-5 * clock
        return Segment(q, seg.root_pos, seg.root_quat_wxyz, seg.fps)


def session(spec, parts, tau, lookahead, prompts=SCRIPT, worker="thread", generator=ToyFlowGenerator, **gen_kw):
    dim = parts[1]["walk forward"].shape[0]
    gen = generator(spec, embedding_dim=dim, instability=2.0, **gen_kw)
    monitor = concurrent(tau) if worker == "thread" else in_process(tau, dim)
    guarded = gate_with(spec, parts, monitor).wrap(gen, seed=3, lookahead=lookahead)
    try:
        if worker == "process":
            guarded.monitor.start()  # the worker's field is built: from here on it takes part
        decisions = [guarded.step(p) for p in prompts]
        readings = list(guarded.monitor.history)
    finally:
        guarded.monitor.close()
    return decisions, readings, guarded, gen


def summary(d):
    return (d.step, d.accepted, d.stage, d.reason, d.command, d.awaiting, d.fallback, d.held,
            d.stages["instability"].score if "instability" in d.stages else None)


@pytest.fixture(scope="module")
def tau(spec, parts):
    """A threshold inside the spread of this toy field's R, so that Stage 2 rejects some steps."""
    _, readings, _, _ = session(spec, parts, 1e9, False)
    R = np.array([r.R for r in readings if r.probed])
    return float(np.quantile(R, 0.6))


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_lookahead_gives_the_same_decisions_segments_and_R_as_the_plain_session(spec, parts, tau, worker):
    plain, plain_readings, _, _ = session(spec, parts, tau, False)
    ahead, ahead_readings, guarded, _ = session(spec, parts, tau, True, worker=worker)
    stages = [d.stage for d in plain]
    assert "instability" in stages and "semantic" in stages and True in [d.accepted for d in plain], stages
    assert [summary(d) for d in ahead] == [summary(d) for d in plain]
    for a, b in zip(ahead, plain):
        np.testing.assert_array_equal(a.executed.joint_pos, b.executed.joint_pos)
    # One reading per executed step (a dropped step records none), the same R in the same order.
    assert [r.R for r in ahead_readings] == [r.R for r in plain_readings]
    assert guarded.lookahead_hits > 5 and guarded.lookahead_misses > 0
    assert guarded.lookahead_hits + guarded.lookahead_misses <= len(SCRIPT)
    if worker == "process":  # the worker took part (else the chunks ran here and nothing was shown)
        assert guarded.monitor.chunks["worker"] > 0, guarded.monitor.chunks


def test_a_dropped_step_leaves_no_trace_in_a_stateful_generator(spec, parts, tau):
    # Stage 2 rejects some steps, among them steps of a command that goes on (the fallback command
    # while a rejected prompt is repeated): their lookahead samples are dropped. A generator with a
    # prompt clock must read the clock it would have read without lookahead, so the decisions and the
    # executed frames stay the same.
    prompts = SCRIPT + ["walk forward"] * 8 + [OOD_PROMPT] * 2 + ["squat down"] * 8
    plain, _, _, gen_plain = session(spec, parts, tau, False, prompts=prompts, generator=ClockedToy)
    ahead, _, guarded, gen_ahead = session(spec, parts, tau, True, prompts=prompts, generator=ClockedToy)
    assert guarded.lookahead_misses > 0 and max(gen_plain.clocks_read) > 0
    assert [summary(d) for d in ahead] == [summary(d) for d in plain]
    for a, b in zip(ahead, plain):
        np.testing.assert_array_equal(a.executed.joint_pos, b.executed.joint_pos)


def test_a_dropped_step_is_never_executed_and_its_generation_is_redone(spec, parts):
    # A constant prompt but Stage 2 rejects every step: each begun step is dropped (its history
    # assumed an acceptance), so every step is generated twice and every decision runs the fallback.
    decisions, readings, guarded, gen = session(spec, parts, 0.0, True, prompts=["walk forward"] * 6)
    assert not any(d.accepted for d in decisions)
    assert all(d.stage == "instability" for d in decisions)
    assert guarded.lookahead_hits == 0 and guarded.lookahead_misses == len(decisions)
    assert len(readings) == len(decisions)
    assert gen.calls == 1 + 2 * len(decisions)  # the warm-up, then each step and its dropped lookahead


def test_a_late_reading_is_still_a_rejection_with_lookahead(spec, parts):
    # Every probe evaluation sleeps 0.3 s; the reading must come within 50 ms of being read.
    gen = ToyFlowGenerator(spec, embedding_dim=parts[1]["walk forward"].shape[0], probe_delay_s=0.3)
    monitor = ConcurrentInstabilityMonitor(tau_stab=1e9, method="central-diff", seed=0, parts=1, timeout_ms=50.0)
    guarded = gate_with(spec, parts, monitor).wrap(gen, lookahead=True, warm_up=False)
    try:
        guarded.monitor.warm_up(*_probe_point(gen, parts))
        decisions = [guarded.step("walk forward") for _ in range(3)]
    finally:
        guarded.monitor.close()
    assert all(not d.accepted and d.stage == "instability" for d in decisions), [d.reason for d in decisions]
    assert all("late" in d.reason for d in decisions), [d.reason for d in decisions]


def _probe_point(gen, parts):
    cond = gen.target(parts[1]["walk forward"])[None]
    return np.zeros((1, gen.latent_dim)), 0.0, cond, None, gen.velocity


def test_lookahead_needs_a_monitor_that_measures_beside_the_generator(spec, parts, tmp_path):
    serial = InstabilityMonitor(tau_stab=1.0, method="central-diff", seed=0)
    gen = ToyFlowGenerator(spec, embedding_dim=parts[1]["walk forward"].shape[0])
    with pytest.raises(ConfigError, match="lookahead needs"):
        gate_with(spec, parts, serial).wrap(gen, lookahead=True)
    with pytest.raises(ConfigError, match="lookahead must be a bool"):
        gate_with(spec, parts, serial, lookahead="yes")
    # Without Stage 2 nothing runs beside the generator: lookahead is accepted and stays off.
    assert gate_with(spec, parts, None).wrap(gen, lookahead=True).lookahead is False


def test_the_config_refuses_lookahead_with_a_serial_stage_2(tmp_path):
    from flowguard.config import parse_config

    def cfg(**instability):
        return parse_config({"semantic": {"enabled": False}, "instability": instability})

    with pytest.raises(ConfigError, match="lookahead = true needs worker"):
        cfg(lookahead=True)
    with pytest.raises(ConfigError, match="lookahead"):
        cfg(lookahead=1, worker="thread")
    assert cfg(lookahead=True, worker="thread").instability.lookahead is True
    assert Gate.from_config({"semantic": {"enabled": False}, "instability": {"lookahead": True, "worker": "thread"},
                             "kinematic": {"collision": "spheres"}}).lookahead is True


def test_the_monitor_ends_sealed_steps_in_order_and_records_nothing_for_a_dropped_one():
    gen = ToyFlowGenerator(None, embedding_dim=8, instability=2.0)
    cond = gen.target(np.ones(8))[None]
    zs = [np.random.default_rng(i).standard_normal((1, gen.latent_dim)) for i in range(3)]
    mon = concurrent(1e9)
    ref = concurrent(1e9)
    try:
        first = mon.begin_step()
        first(gen.velocity, zs[0], 0.0, cond)
        mon.seal_step(first)
        first(gen.velocity, zs[2], 0.0, cond)  # after the seal: ignored
        assert first.late_calls == 1
        second = mon.begin_step()  # begun while the first is still to be read
        second(gen.velocity, zs[1], 0.0, cond)
        mon.seal_step(second)
        out_of_order = mon.end_step(second)
        assert not out_of_order.probed and "not probed" in out_of_order.reason
        mon.close()
        mon = concurrent(1e9)
        # In order: the first's reading, then a dropped step, then the next step takes the
        # dropped step's probes again, so the readings equal a session that never dropped.
        for z in zs[:2]:
            p = mon.begin_step()
            p(gen.velocity, z, 0.0, cond)
            mon.seal_step(p)
            dropped = mon.begin_step()
            dropped(gen.velocity, zs[2], 0.0, cond)
            mon.seal_step(dropped)
            mon.end_step(p)
            mon.discard(dropped)
        for z in zs[:2]:
            q = ref.begin_step()
            q(gen.velocity, z, 0.0, cond)
            ref.end_step(q)
        got, want = [r.R for r in mon.history], [r.R for r in ref.history]
        assert len(got) == 2 and got == want and [r.step for r in mon.history] == [0, 1]
    finally:
        mon.close()
        ref.close()


class FaultyState(ClockedToy):
    """A clocked toy whose stream-state calls raise (``which``: "read" or "restore")."""

    def __init__(self, *args, which="read", **kw):
        super().__init__(*args, **kw)
        self.which = which

    def stream_state(self):
        if self.which == "read":
            raise RuntimeError("injected: stream_state")
        return super().stream_state()

    def restore_stream_state(self, state):
        if self.which == "restore":
            raise RuntimeError("injected: restore")
        super().restore_stream_state(state)


@pytest.mark.parametrize("which", ["read", "restore"])
def test_a_generator_whose_stream_state_raises_fails_closed_until_reset(spec, parts, which):
    dim = parts[1]["walk forward"].shape[0]
    gen = FaultyState(spec, embedding_dim=dim, instability=2.0, which=which)
    guarded = gate_with(spec, parts, concurrent(0.0 if which == "restore" else 1e9)).wrap(gen, seed=3, lookahead=True)
    try:
        decisions = [guarded.step("walk forward") for _ in range(4)]  # never raises
        bad = [d for d in decisions if d.stage == "generator"]
        assert bad and all(not d.accepted and d.fallback for d in bad), [(d.stage, d.reason) for d in decisions]
        assert "stream_state" in bad[0].reason and "not trusted until reset()" in bad[0].reason
        assert all(d.stage == "generator" for d in decisions[decisions.index(bad[0]):])
        gen.which = None
        guarded.reset()
        assert guarded.step("walk forward").stage != "generator"
    finally:
        guarded.monitor.close()
