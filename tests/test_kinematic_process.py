"""Stage 3 in a worker process (flowguard.kinematic_process): the same verdicts, wherever they are computed.

The promise: the worker's verdict on a segment (and on the braking stop from its end) is the one the
caller would compute; a worker that is late, dead, not ready or built with another screen never
leaves a segment unscreened (the session screens it itself); sessions with the worker make the same
decisions as sessions without it, lookahead included.
"""

from __future__ import annotations

import os
import shutil
import signal
import tomllib

import numpy as np
import pytest
from gate_parts import OOD_PROMPT, TableEncoder

from flowguard.config import parse_config
from flowguard.errors import ConfigError, Stage3WorkerError
from flowguard.gate import Gate, StageBudgets
from flowguard.instability_async import ConcurrentInstabilityMonitor
from flowguard.kinematic import KinematicScreen
from flowguard.kinematic_process import KinematicWorker, ScreenSpec, screen_fingerprint
from flowguard.protocols import Segment
from flowguard.robot import RobotSpec, default_g1_limits_dir
from flowguard.stages import kinematic_result
from flowguard.testing import ToyFlowGenerator

SCRIPT = ["walk forward"] * 6 + [OOD_PROMPT] * 2 + ["squat down"] * 6 + ["wave"] * 6 + ["walk forward"] * 4


@pytest.fixture(scope="module")
def tight_limits(tmp_path_factory):
    """The shipped G1 data with 30 % of its speed limits, so that the toy's segments
    (and the braking stops from their ends) break Stage 3 now and then."""
    folder = tmp_path_factory.mktemp("g1_tight")
    shipped = default_g1_limits_dir()
    for name in ("g1_29dof.toml", "collision_spheres.toml", "allowed_collision_pairs.toml"):
        (folder / name).write_bytes((shipped / name).read_bytes())
    text = (folder / "g1_29dof.toml").read_text()
    data = tomllib.loads(text)
    lines, in_joints = [], False
    for line in text.splitlines():
        in_joints = in_joints or line.strip() == "[[joint]]"
        key = line.split("=")[0].strip()
        if in_joints and key in ("velocity",):
            line = f"{key} = {0.3 * float(line.split('=')[1]):.6f}"
        lines.append(line)
    (folder / "g1_29dof.toml").write_text("\n".join(lines) + "\n")
    assert len(tomllib.loads((folder / "g1_29dof.toml").read_text())["joint"]) == len(data["joint"])
    return str(folder)


def screen_and_worker(limits_dir=None, **worker_kw):
    # A generous wait: on a loaded CI machine a verdict may take longer than the 5 ms default
    # (a late verdict is screened here, which these tests would count as a failure).
    worker_kw.setdefault("timeout_ms", 5000.0)
    screen = KinematicScreen(RobotSpec.g1(limits_dir=limits_dir), collision="spheres")
    worker = KinematicWorker(ScreenSpec(limits_dir=limits_dir, checks=screen.checks), **worker_kw)
    return screen, worker


def random_segments(spec, n, seed=0):
    """(segment, history) pairs around the nominal pose, a share of them breaking limits or colliding."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        q0 = spec.nominal_q + rng.uniform(-0.3, 0.3, spec.nominal_q.shape)
        step = rng.normal(0, [0.002, 0.05, 0.3][i % 3], (10, q0.shape[0]))
        q = q0 + np.cumsum(step, 0)
        root = np.tile([0.0, 0.0, 0.75], (10, 1))
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (10, 1))
        out.append((Segment(q[2:], root[2:], quat[2:], 50.0), Segment(q[:2], root[:2], quat[:2], 50.0)))
    return out


def test_the_workers_verdicts_are_the_callers_on_passing_and_failing_segments(spec):
    screen, worker = screen_and_worker()
    worker.start(screen)
    try:
        worker.wait_ready()
        cases = random_segments(spec, 12)
        verdicts = []
        for seg, hist in cases:
            job = worker.submit(seg, hist, stop=seg)  # any segment serves as the "stop" here
            got = worker.collect(job)
            want = kinematic_result(screen, seg, hist)
            assert got is not None
            mine, stop = got
            assert (mine.status, mine.score, mine.reason) == (want.status, want.score, want.reason)
            if want.passed:  # the stop is screened after the segment's last two frames
                before = Segment.concat([hist, seg]).tail(2)
                want_stop = kinematic_result(screen, seg, before)
                assert stop is not None and (stop.status, stop.reason) == (want_stop.status, want_stop.reason)
            else:
                assert stop is None
            verdicts.append(want.status)
        assert "pass" in verdicts and "reject" in verdicts, verdicts
        assert worker.screened_there == len(cases)
    finally:
        worker.close()


def test_a_worker_holds_two_jobs_and_never_reads_a_discarded_one(spec):
    screen, worker = screen_and_worker()
    worker.start(screen)
    try:
        worker.wait_ready()
        (good, hist), (bad, _) = random_segments(spec, 3)[0], random_segments(spec, 3)[2]
        first = worker.submit(bad, hist)
        second = worker.submit(good, hist)
        assert first is not None and second is not None
        assert worker.submit(good, hist) is None  # a third job is screened by the caller
        worker.discard(first)
        assert worker.collect(first) is None
        got = worker.collect(second)
        assert got is not None and got[0].status == kinematic_result(screen, good, hist).status
        assert worker.submit(good, hist) is not None  # room again
    finally:
        worker.close()


def test_a_reply_without_the_stops_verdict_is_no_verdict(spec):
    # The session sent a braking stop with a segment that passes: a reply that carries only the
    # segment's verdict would skip the last-resort check, so it counts as no verdict (screened here).
    screen, worker = screen_and_worker()
    worker.start(screen)
    try:
        worker.wait_ready()
        good, hist = next((seg, h) for seg, h in random_segments(spec, 12)
                          if kinematic_result(screen, seg, h).passed and kinematic_result(screen, seg, seg).passed)
        handle = worker._handle

        def drop_the_stop(header):
            if header.get("kind") == "screened" and len(header.get("results", [])) == 2:
                header = dict(header, results=header["results"][:1])
            handle(header)

        worker._handle = drop_the_stop
        assert worker.collect(worker.submit(good, hist, stop=good)) is None
        got = worker.collect(worker.submit(good, hist))  # no stop sent: the segment's verdict is all there is
        assert got is not None and got[0].passed and got[1] is None
    finally:
        worker.close()


def test_a_worker_with_another_screen_gives_no_verdicts(spec, tight_limits):
    screen = KinematicScreen(RobotSpec.g1(), collision="spheres")
    other = KinematicWorker(ScreenSpec(limits_dir=tight_limits, checks=screen.checks))
    assert screen_fingerprint(KinematicScreen(RobotSpec.g1(limits_dir=tight_limits), collision="spheres")) != \
        screen_fingerprint(screen)
    other.start(screen)
    try:
        with pytest.raises(Stage3WorkerError, match="differs from the Gate's"):
            other.wait_ready()
        seg, hist = random_segments(spec, 1)[0]
        assert other.submit(seg, hist) is None and not other.ready
    finally:
        other.close()


def test_a_late_or_dead_worker_leaves_nothing_unscreened(spec):
    screen, worker = screen_and_worker(timeout_ms=50.0)
    worker.start(screen)
    try:
        worker.wait_ready()
        seg, hist = random_segments(spec, 1)[0]
        os.kill(worker.pid, signal.SIGSTOP)  # a worker that does not answer in time
        try:
            job = worker.submit(seg, hist)
            assert job is not None and worker.collect(job) is None
        finally:
            os.kill(worker.pid, signal.SIGCONT)
        os.kill(worker.pid, signal.SIGKILL)
        worker._process.join(5.0)
        job = worker.submit(seg, hist)
        if job is not None:  # sent before the death was seen: its verdict never comes
            assert worker.collect(job) is None
        assert worker.dead and worker.submit(seg, hist) is None
    finally:
        worker.close()


def gate(spec, parts, limits_dir, *, screen_worker, monitor=None, timeout_ms=2000.0, **kw):
    scorer, table = parts
    screen = KinematicScreen(RobotSpec.g1(limits_dir=limits_dir), collision="spheres")
    worker = KinematicWorker(ScreenSpec(limits_dir=limits_dir, checks=screen.checks), timeout_ms=timeout_ms) \
        if screen_worker else None
    return Gate(semantic=scorer, instability=monitor, kinematic=screen, encoder=TableEncoder(table),
                budgets=StageBudgets(generator_ms=5000.0), kinematic_worker=worker, **kw)


def run(spec, parts, limits_dir, *, screen_worker, lookahead, kill_after=None, stall_after=None, timeout_ms=2000.0):
    dim = parts[1]["walk forward"].shape[0]
    gen = ToyFlowGenerator(spec, embedding_dim=dim, instability=2.0, speed_fraction=0.3)
    monitor = ConcurrentInstabilityMonitor(tau_stab=1e9, method="central-diff", seed=0, parts=1, timeout_ms=5000.0)
    guarded = gate(spec, parts, limits_dir, screen_worker=screen_worker, monitor=monitor, timeout_ms=timeout_ms).wrap(
        gen, seed=3, lookahead=lookahead)
    try:
        if guarded.screen_worker is not None:
            guarded.screen_worker.wait_ready()
        decisions = []
        for i, p in enumerate(SCRIPT):
            if kill_after is not None and i == kill_after:
                os.kill(guarded.screen_worker.pid, signal.SIGKILL)
            if stall_after is not None and i == stall_after:  # alive but never answers in time
                os.kill(guarded.screen_worker.pid, signal.SIGSTOP)
            decisions.append(guarded.step(p))
    finally:
        if stall_after is not None:
            os.kill(guarded.screen_worker.pid, signal.SIGCONT)
        guarded.close()  # both workers: Stage 2's thread, Stage 3's process
    if guarded.screen_worker is not None:
        assert guarded.screen_worker.dead and not guarded.screen_worker._process.is_alive()
    return decisions, guarded


def summary(d):
    return (d.step, d.accepted, d.stage, d.reason, d.command, d.fallback, d.held)


@pytest.mark.parametrize("lookahead", [False, True])
def test_sessions_with_the_worker_decide_as_sessions_without_it(spec, parts, tight_limits, lookahead):
    plain, _ = run(spec, parts, tight_limits, screen_worker=False, lookahead=False)
    there, guarded = run(spec, parts, tight_limits, screen_worker=True, lookahead=lookahead)
    stages = [d.stage for d in plain]
    assert "kinematic" in stages and "semantic" in stages and any(d.accepted for d in plain), stages
    assert [summary(d) for d in there] == [summary(d) for d in plain]
    for a, b in zip(there, plain):
        np.testing.assert_array_equal(a.executed.joint_pos, b.executed.joint_pos)
    assert guarded.screen_worker.screened_there > len(SCRIPT) // 2
    if lookahead:
        assert guarded.lookahead_hits > 3


def test_a_worker_killed_mid_session_changes_no_decision(spec, parts, tight_limits):
    plain, _ = run(spec, parts, tight_limits, screen_worker=False, lookahead=False)
    with pytest.warns(RuntimeWarning, match="Stage 3 runs on the caller's thread from now on"):
        there, guarded = run(spec, parts, tight_limits, screen_worker=True, lookahead=True, kill_after=8)
    assert [summary(d) for d in there] == [summary(d) for d in plain]
    assert guarded.screen_worker.dead and 0 < guarded.screen_worker.screened_there < len(SCRIPT)


def test_a_stalled_worker_changes_no_decision(spec, parts, tight_limits):
    plain, _ = run(spec, parts, tight_limits, screen_worker=False, lookahead=False)
    with pytest.warns(RuntimeWarning, match="late 3 times in a row"):
        there, guarded = run(spec, parts, tight_limits, screen_worker=True, lookahead=True, stall_after=14,
                             timeout_ms=30.0)
    late = [d for d in plain[14:] if d.stage == "kinematic"]
    assert late, "the script must keep Stage 3 rejections after the stall"
    assert [summary(d) for d in there] == [summary(d) for d in plain]
    worker = guarded.screen_worker
    assert worker.screened_there <= 14  # nothing came from the stalled worker
    assert "late 3 times in a row" in worker.dead  # given up: no timeout on every later step


def test_the_config_builds_the_worker_and_refuses_unknown_places(tmp_path):
    base = {"semantic": {"enabled": False}, "instability": {"enabled": False}}
    with pytest.raises(ConfigError, match=r"\[kinematic\] worker must be"):
        parse_config(dict(base, kinematic={"worker": "gpu"}))
    g = Gate.from_config(dict(base, kinematic={"worker": "process", "collision": "spheres"}))
    assert isinstance(g.kinematic_worker, KinematicWorker)
    assert g.kinematic_worker.spec.checks == g.kinematic.checks
    assert Gate.from_config(dict(base, kinematic={"collision": "spheres"})).kinematic_worker is None
    with pytest.raises(ConfigError, match="kinematic_worker must be"):
        Gate(kinematic=g.kinematic, encoder=g.encoder, kinematic_worker=object())
    with pytest.raises(ConfigError, match="timeout_ms"):
        KinematicWorker(ScreenSpec(), timeout_ms=float("nan"))
    shutil.rmtree(tmp_path, ignore_errors=True)
