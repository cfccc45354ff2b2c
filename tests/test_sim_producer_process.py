"""The Gate producer in its own process: same buffer, epochs and fail-closed holds as the thread."""

from __future__ import annotations

import time

import numpy as np
import pytest
from sim_fakes import approved_frames, process_alive, toy_guarded

from flowguard.errors import ConfigError
from flowguard.kinematic import KinematicScreen
from flowguard.sim.hold import DecelerationHold
from flowguard.sim.loop import SOURCE_GATE, SOURCE_HOLD
from flowguard.sim.producer_process import GuardedFactory
from flowguard.sim.session import simulate
from flowguard.sim.tracking import KinematicTracker

WALK = [(0.0, "walk forward")]


def factory(**kwargs):
    return GuardedFactory("sim_fakes:toy_guarded", kwargs)



def test_process_producer_with_a_slow_generator_holds_counts_and_resyncs():
    # 0.25 s per Gate step for 0.16 s of motion: the buffer must run dry.
    spec = KinematicScreen.for_g1().spec
    hold = DecelerationHold.for_robot(spec, limit_fraction=0.01)
    result = simulate(toy_guarded(), KinematicTracker(), WALK, 1.5, capacity=1, hold=hold,
                      process=factory(fault="slow", slow_s=0.25))
    held = result.source == SOURCE_HOLD
    assert result.producer_error is None and result.success
    assert result.deadline_misses == int(held.sum()) > 0
    assert sum(n for _, n in result.miss_episodes) == result.deadline_misses
    assert result.discarded, "segments generated before a resync must be dropped"
    assert any(p.epoch > 0 for p in result.played), "the child continued after a resync"
    ok = approved_frames(result)  # fail closed: a frame is the Gate's or the hold's
    for frame, src in zip(result.reference, result.source):
        assert src == SOURCE_HOLD or frame.tobytes() in ok
    for item, k in zip(result.played, result.start_tick):  # resynced onto the frames really executed
        if item.epoch > 0 and k > 0 and result.source[k - 1] == SOURCE_HOLD:
            step = np.abs(result.reference[k, 7:] - result.reference[k - 1, 7:]) / result.period_s
            assert np.all(step <= np.asarray(spec.v_max))


def test_process_producer_in_real_time_plays_the_gate_segments_in_order():
    result = simulate(toy_guarded(), KinematicTracker(), WALK, 1.0, capacity=3, realtime=True, process=factory())
    assert result.success and result.deadline_misses == 0 and result.times.size == 50
    assert np.all(result.source == SOURCE_GATE)
    played = np.concatenate([np.concatenate([p.decision.executed.root_pos, p.decision.executed.root_quat_wxyz,
                                             p.decision.executed.joint_pos], 1) for p in result.played])
    np.testing.assert_array_equal(result.reference, played[:50])
    accepted = [p.decision for p in result.played if p.decision.accepted]
    assert accepted, "the child's Gate approved nothing"
    d = accepted[0]  # the decision record crossed intact
    assert d.stages["instability"].status == "pass" and 0 <= d.stages["instability"].score <= 0.5
    assert d.stages["kinematic"].status == "pass" and d.total_ms > 0 and d.prompt == "walk forward"


def test_a_dead_producer_process_leaves_the_robot_holding_and_the_run_unsuccessful():
    t0 = time.perf_counter()
    result = simulate(toy_guarded(), KinematicTracker(), WALK, 1.0, capacity=1, wait_s=5.0,
                      process=factory(crash_after=2))
    assert time.perf_counter() - t0 < 20  # the sentinel, not wait_s per tick
    assert not result.success and "died" in result.producer_error
    assert result.deadline_misses > 0 and result.source[-1] == SOURCE_HOLD


def test_a_child_that_cannot_build_its_gate_fails_closed():
    result = simulate(toy_guarded(), KinematicTracker(), WALK, 0.2, process=GuardedFactory("sim_fakes:nothing_here"))
    assert not result.success and "ProducerProcessError" in result.producer_error and "nothing_here" in result.producer_error
    assert np.all(result.source == SOURCE_HOLD)


def test_another_session_in_the_child_is_refused():
    result = simulate(toy_guarded(seed=0), KinematicTracker(), WALK, 0.2, process=factory(seed=0, slow_s=0.2))
    assert result.success  # same start: fine
    shifted = toy_guarded()
    shifted.state = shifted.state.__class__(**{**shifted.state.__dict__,
                                               "history": shifted.state.history.__class__(
                                                   shifted.state.history.joint_pos + 0.01,
                                                   shifted.state.history.root_pos,
                                                   shifted.state.history.root_quat_wxyz, shifted.state.history.fps)})
    result = simulate(shifted, KinematicTracker(), WALK, 0.2, process=factory())
    assert not result.success and "another history" in result.producer_error


def test_the_buffer_is_bounded_and_no_producer_process_outlives_stop():
    from flowguard.sim.clock import VirtualClock
    from flowguard.sim.producer_process import ProcessGateProducer

    g = toy_guarded()
    p = ProcessGateProducer(factory(), WALK, VirtualClock(), capacity=2, initial_history=g.state.history, fps=50.0,
                            history_frames=2)
    p.start()
    assert p.error is None and process_alive(p.pid)
    assert p.prefill(20.0) == 2
    time.sleep(0.3)  # ~100 fast Gate steps' time: the child must be blocked on the full buffer
    while p._receive(0.0):
        pass
    assert p.queue.qsize() == 2, "the child ran more than `capacity` segments ahead"
    pid = p.pid
    p.stop()
    assert not process_alive(pid)


def test_bad_factory():
    with pytest.raises(ConfigError, match="package.module:callable"):
        GuardedFactory("nocolon")
