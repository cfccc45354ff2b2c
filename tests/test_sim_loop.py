"""The closed loop: asynchronous Gate steps ahead of a 50 Hz controller, misses held and counted."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from sim_fakes import approved_frames

from flowguard.config import load_config
from flowguard.decision_log import read_log
from flowguard.errors import ConfigError
from flowguard.gate import Gate, StageBudgets
from flowguard.instability import InstabilityMonitor
from flowguard.kinematic import KinematicScreen
from flowguard.protocols import Segment
from flowguard.semantic import MahalanobisScorer
from flowguard.sim import report
from flowguard.sim.hold import DecelerationHold
from flowguard.sim.loop import SOURCE_GATE, SOURCE_HOLD
from flowguard.sim.producer import prompt_at
from flowguard.sim.session import simulate
from flowguard.sim.tracking import KinematicTracker, load_tracker
from flowguard.testing import ToyFlowGenerator

DIM = 16
PROMPTS = ["walk forward", "stand", "wave"]
OOD = "double backflip"
SCRIPT = [(0.0, "walk forward"), (0.4, OOD), (0.7, "wave")]


class TableEncoder:
    name = "test-table"
    dim = DIM

    def __init__(self, table):
        self.table = table

    def encode(self, prompts):
        return np.stack([self.table[p] for p in prompts]).astype(np.float32)


@pytest.fixture(scope="module")
def spec():
    return KinematicScreen.for_g1().spec


@pytest.fixture(scope="module")
def parts():
    rng = np.random.default_rng(0)
    centre = rng.standard_normal(DIM)
    table = {p: (centre + 0.3 * rng.standard_normal(DIM)).astype(np.float32) for p in PROMPTS}
    table[OOD] = (centre + 3.0 * rng.standard_normal(DIM)).astype(np.float32)
    scorer = MahalanobisScorer(encoder_name=TableEncoder.name).fit(centre + 0.3 * rng.standard_normal((400, DIM)))
    scorer.calibrate(accept=0.999)
    return scorer, table


def guarded_toy(spec, parts, **toy):
    scorer, table = parts
    # A generous generator budget: these tests are about the loop's deadlines, not the Gate's watchdog.
    gate = Gate(semantic=scorer, instability=InstabilityMonitor(tau_stab=0.5, method="central-diff", seed=0),
                kinematic=KinematicScreen(spec, collision="spheres"), encoder=TableEncoder(table),
                budgets=StageBudgets(generator_ms=10_000.0))
    generator = ToyFlowGenerator(spec, embedding_dim=DIM, **toy)
    return gate.wrap(generator, seed=0)



def test_fast_generator_keeps_the_buffer_full_and_never_misses(spec, parts):
    guarded = guarded_toy(spec, parts)
    # 4 segments (0.64 s) ahead of a ~3 ms Gate step: only a stall of the whole machine could miss.
    # On the wall clock: in virtual time the loop races ahead of the generator thread, so which
    # prompt a step reads depends on thread scheduling (the OOD window below was once missed in CI).
    # 2 s: a command read at 0.4-0.7 s plays up to 4 segments (0.64 s) later.
    result = simulate(guarded, KinematicTracker(), SCRIPT, 2.0, capacity=4, realtime=True)
    assert result.deadline_misses == 0 and not result.miss_episodes and not result.discarded
    assert result.success and result.times.size == 100
    assert np.all(result.source == SOURCE_GATE)
    assert np.all(result.slack_s >= 0)  # every segment was there before it was needed
    # The controller played exactly the Gate's segments, back to back, in order.
    played = np.concatenate([np.concatenate([p.decision.executed.root_pos, p.decision.executed.root_quat_wxyz,
                                             p.decision.executed.joint_pos], 1) for p in result.played])
    np.testing.assert_array_equal(result.reference, played[:100])
    # The OOD prompt reached the Gate (on the loop's clock) and was rejected by Stage 1.
    rejected = [p.decision for p in result.played if not p.decision.accepted]
    assert [(d.stage, d.prompt) for d in rejected] == [("semantic", OOD)]


def test_slow_generator_misses_are_held_braking_counted_and_resynced(spec, parts):
    # 0.25 s per Gate step for 0.16 s of motion: the buffer must run dry.
    guarded = guarded_toy(spec, parts, fault="slow", slow_s=0.25)
    # A gentle brake (1 % of the acceleration limits), so that stopping takes several frames.
    fraction = 0.01
    hold = DecelerationHold.for_robot(spec, limit_fraction=fraction)
    result = simulate(guarded, KinematicTracker(), [(0.0, "walk forward")], 1.5, capacity=1, hold=hold)
    held = result.source == SOURCE_HOLD
    assert result.deadline_misses == int(held.sum()) > 0
    assert sum(n for _, n in result.miss_episodes) == result.deadline_misses
    assert result.discarded, "segments generated before a resync must be dropped"
    # Fail closed: a frame is either from an approved segment or from the hold, never anything else.
    ok = approved_frames(result)
    for frame, src in zip(result.reference, result.source):
        assert src == SOURCE_HOLD or frame.tobytes() in ok
    # The hold brakes within its share of the acceleration limits and stays inside the joint limits.
    q = result.reference[:, 7:]
    dt = result.period_s
    acc = np.abs(np.diff(q, 2, axis=0)) / dt**2
    hold_acc = acc[held[2:]]  # from the first hold tick on (its braking from the last Gate frame)
    assert np.all(hold_acc <= fraction * np.asarray(spec.a_max) + 1e-6)
    assert (np.abs(np.diff(q, axis=0))[held[1:] & held[:-1]] > 0).any(), "no braking was exercised"
    assert np.all(q >= np.asarray(spec.q_min) - 1e-9) and np.all(q <= np.asarray(spec.q_max) + 1e-9)
    # Every frame, the hold and its boundaries included, respects the speed limits.
    assert np.all(np.abs(np.diff(q, axis=0)) / dt <= np.asarray(spec.v_max) + 1e-6)
    # After a resync the Gate continued from the frames really executed: no segment of a later
    # epoch starts away from the resting pose it was resynced on.
    for item, k in zip(result.played, result.start_tick):
        if item.epoch > 0 and k > 0 and result.source[k - 1] == SOURCE_HOLD:
            step = np.abs(result.reference[k, 7:] - result.reference[k - 1, 7:]) / dt
            assert np.all(step <= np.asarray(spec.v_max))


def test_realtime_clock_paces_the_loop_and_counts_misses(spec, parts):
    fast = simulate(guarded_toy(spec, parts), KinematicTracker(), SCRIPT, 0.5, realtime=True)
    assert fast.deadline_misses == 0
    assert fast.wall_s >= 0.45  # 25 ticks of 20 ms
    slow = simulate(guarded_toy(spec, parts, fault="slow", slow_s=0.3), KinematicTracker(), SCRIPT, 0.8,
                    realtime=True, capacity=1)
    assert slow.deadline_misses > 0 and slow.success


def test_generator_thread_failure_holds_and_is_reported(spec, parts, monkeypatch):
    guarded = guarded_toy(spec, parts)
    calls = {"n": 0}
    step = guarded.step

    def failing(prompt):
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("boom")
        return step(prompt)

    monkeypatch.setattr(guarded, "step", failing)
    result = simulate(guarded, KinematicTracker(), SCRIPT, 1.0, wait_s=0.2)
    assert not result.success and "boom" in result.producer_error
    assert result.deadline_misses > 0 and result.source[-1] == SOURCE_HOLD


def test_a_fall_ends_the_session_unsuccessfully(spec, parts):
    result = simulate(guarded_toy(spec, parts), KinematicTracker(fall_height=10.0), SCRIPT, 1.0)
    assert result.fell and result.fall_tick == 0 and not result.success


def test_deceleration_hold_is_analytic():
    a = np.array([100.0, 50.0])
    hold = DecelerationHold(a, np.array([-5.0, -5.0]), np.array([5.0, 5.0]), limit_fraction=0.5)
    dt = 0.02
    v0 = np.array([3.5 * 0.5 * 100 * dt, 0.0])  # 3.5 braking steps of 1 rad/s for joint 0
    hist = Segment(np.array([[0.0, 1.0], [v0[0] * dt, 1.0]]), np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), 50.0)
    plan = hold.plan(hist)
    assert plan.num_frames == 4
    v = np.diff(np.vstack([hist.joint_pos, plan.joint_pos])[:, 0]) / dt
    np.testing.assert_allclose(v, [3.5, 2.5, 1.5, 0.5, 0.0])
    np.testing.assert_array_equal(plan.joint_pos[:, 1], 1.0)
    np.testing.assert_array_equal(plan.root_pos, 0.0)


def test_prompt_schedule():
    assert prompt_at(SCRIPT, 0.0) == "walk forward"
    assert prompt_at(SCRIPT, 0.39) == "walk forward" and prompt_at(SCRIPT, 0.4) == OOD
    assert prompt_at(SCRIPT, 99.0) == "wave"


def test_report_files(spec, parts, tmp_path):
    result = simulate(guarded_toy(spec, parts, fault="slow", slow_s=0.25), KinematicTracker(), SCRIPT, 0.8, capacity=1)
    data = report.write(result, tmp_path, info={"tracker": "kinematic"})
    loaded = json.loads((tmp_path / "sim.json").read_text())
    assert loaded == data
    assert loaded["deadline_misses"] == result.deadline_misses > 0
    assert loaded["min_pelvis_height"] == pytest.approx(result.robot_q[:, 2].min())
    assert {"generator", "instability", "kinematic", "semantic"} <= set(loaded["latency_ms"])
    assert loaded["margin_ms"]["budget"] == 20.0
    records = read_log(tmp_path / "decisions.jsonl")  # the flowguard replay layout
    played = [r for r in records if r["sim"]["played"]]
    assert len(played) == len(result.played) and len(records) == len(result.played) + len(result.discarded)
    assert all(len(r["sim"]["robot"]["joint_pos"]) == 29 for r in played)
    with np.load(tmp_path / "sim_frames.npz", allow_pickle=False) as z:
        np.testing.assert_array_equal(z["robot_q"], result.robot_q)
        np.testing.assert_array_equal(z["source"], result.source)


def test_tracker_table_in_config_and_loader_errors(tmp_path):
    off = {"semantic": {"enabled": False}}
    cfg = load_config({**off, "tracker": {"factory": "flowguard.sim.tracking:KinematicTracker", "kwargs": {"step_s": 0.0}}})
    tracker = load_tracker(cfg["tracker"])
    assert isinstance(tracker, KinematicTracker)
    with pytest.raises(ConfigError, match="unknown key"):
        load_config({**off, "tracker": {"factroy": "x:y"}})
    with pytest.raises(ConfigError, match="package.module:callable"):
        load_config({**off, "tracker": {"factory": "no-colon"}})
    with pytest.raises(ConfigError, match="package.module:callable"):
        load_tracker({"factory": "no-colon"})
    with pytest.raises(ConfigError, match="lacks reset"):
        load_tracker({"factory": "builtins:dict"})
    shipped = load_config("examples/gate.toml")["tracker"]
    assert shipped["factory"] == "examples.tracker:Tracker"


def test_demo_sim_cli_end_to_end(tmp_path, capsys):
    from flowguard.cli import main

    toml = tmp_path / "gate.toml"
    toml.write_text(
        "[semantic]\ncalibration = \"%s\"\nencoder = \"minilm\"\n"
        "[instability]\ntau_stab = 5.0\n"
        "[tracker]\nfactory = \"flowguard.sim.tracking:KinematicTracker\"\n"
        % (Path(__file__).resolve().parents[1] / "calibration" / "stage1_minilm.npz")
    )
    out = tmp_path / "out"
    t0 = time.perf_counter()
    rc = main(["demo", "--toy", "--sim", "--seconds", "7", "--config", str(toml), "--out", str(out)])
    assert rc == 0, capsys.readouterr()
    data = json.loads((out / "sim.json").read_text())
    # Misses depend on wall time (a busy machine can stall a Gate step): they must add up, not be 0.
    assert data["success"] and data["deadline_misses"] == sum(e["ticks"] for e in data["miss_episodes"])
    assert data["ticks"] == 350 and data["margin_ms"]["budget"] == 20.0
    # "double backflip" (at 6 s) was rejected by Stage 1: played, or discarded after a miss's resync.
    records = read_log(out / "decisions.jsonl")
    assert any(r["prompt"] == "double backflip" and r["stage"] == "semantic" for r in records)
    assert all(r["accepted"] or r["stage"] for r in records)
    assert time.perf_counter() - t0 < 60


def test_the_loop_shortens_the_gil_switch_interval_while_it_runs_and_restores_it(spec, parts):
    import sys

    from flowguard import defaults

    class RecordingTracker(KinematicTracker):
        seen: list = []

        def step(self, frame):
            self.seen.append(sys.getswitchinterval())
            return super().step(frame)

    before = sys.getswitchinterval()
    tracker = RecordingTracker()
    result = simulate(guarded_toy(spec, parts), tracker, SCRIPT, 0.2, capacity=2)
    assert result.times.size == 10 and tracker.seen
    assert all(s == pytest.approx(defaults.SIM_GIL_SWITCH_INTERVAL_S) for s in tracker.seen)
    assert sys.getswitchinterval() == before


def test_a_late_realtime_loop_counts_no_miss_for_a_segment_that_has_arrived(spec, parts):
    """On the wall clock a queued segment has arrived, however far the loop lags behind its tick times.

    A tracker slower than the period (30 ms for 20 ms) makes every tick late; the fast Gate keeps
    the buffer full. The loop once compared the wall time a segment arrived with the *nominal* time
    of the lagging tick, called it not yet arrived, and held (a miss) with a full buffer.
    """

    class SlowTracker(KinematicTracker):
        def step(self, frame):
            time.sleep(0.03)
            return super().step(frame)

    result = simulate(guarded_toy(spec, parts), SlowTracker(), [(0.0, "walk forward")], 1.0, capacity=1,
                      realtime=True)
    assert result.late_ms[-1] > 300  # the loop fell behind the wall clock (ticks over budget, reported)
    assert result.deadline_misses == 0 and result.success
    assert np.all(result.slack_s >= 0)  # each arrived before the tick that really ran it
