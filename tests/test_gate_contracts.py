"""Issue 13 (core): typed stage contracts, one result type, per-session state, defaults in one place."""

from __future__ import annotations

import dataclasses
import inspect
import subprocess
import sys

import numpy as np
import pytest
from gate_parts import DIM, OOD_PROMPT, make_gate

from flowguard import defaults
from flowguard.config import SECTIONS, parse_config
from flowguard.fallback import StandFallback
from flowguard.instability import DirectionalSensitivity, InstabilityMonitor
from flowguard.kinematic import KinematicScreen
from flowguard.protocols import InstabilityStage, KinematicStage, SemanticStage, StageResult
from flowguard.testing import ToyFlowGenerator


def test_each_stage_implements_its_protocol(spec, parts):
    scorer, _ = parts
    assert isinstance(scorer, SemanticStage)
    assert isinstance(InstabilityMonitor(), InstabilityStage)
    assert isinstance(KinematicScreen(spec, collision="spheres"), KinematicStage)
    assert not isinstance(object(), KinematicStage)


def test_every_stage_result_in_a_decision_is_the_one_result_type_with_ms_latencies(spec, parts):
    guarded = make_gate(spec, parts).wrap(ToyFlowGenerator(spec, embedding_dim=DIM))
    for prompt in ("walk forward", OOD_PROMPT):
        d = guarded.step(prompt)
        assert d.stages and all(type(r) is StageResult for r in d.stages.values())
        assert all(0 <= r.latency_ms < 60_000 for r in d.stages.values())


def test_screen_report_latency_is_in_ms_and_the_kinematic_score_counts_violating_frames(spec, parts):
    screen = KinematicScreen(spec, collision="spheres")
    q = np.repeat(np.asarray(spec.nominal_q)[None], 8, 0)
    report = screen.check(q, 0.02)
    assert report.latency_ms > 0 and report.latency_s == pytest.approx(report.latency_ms / 1e3)
    q[3:5, 0] = spec.q_max[0] + 0.01  # two frames out of the position limit
    bad = screen.check(q, 0.02)
    assert bad.num_violating_frames >= 2
    guarded = make_gate(spec, parts).wrap(ToyFlowGenerator(spec, embedding_dim=DIM, fault="limit"))
    d = guarded.step("walk forward")
    assert d.stage == "kinematic" and d.stages["kinematic"].score >= 1 and d.stages["kinematic"].threshold == 0


def test_each_wrap_has_its_own_monitor_and_reset_clears_it(spec, parts):
    gate = make_gate(spec, parts)
    a = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM))
    b = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM))
    assert a.monitor is not b.monitor and a.monitor is not gate.instability
    for _ in range(3):
        a.step("walk forward")
    b.step("walk forward")
    assert len(a.monitor.history) == 3 and len(b.monitor.history) == 1
    a.reset()
    assert len(a.monitor.history) == 0 and a.monitor.step == 0
    assert len(b.monitor.history) == 1


def test_config_modules_do_not_import_the_gate():
    code = "import flowguard.config, sys; print('flowguard.gate' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_each_default_lives_in_flowguard_defaults():
    cfg = parse_config({"semantic": {"enabled": False}})
    assert cfg.instability.tau_stab == defaults.TAU_STAB and cfg.instability.num_probes == defaults.NUM_PROBES
    assert cfg.fallback.interpolation_frames == defaults.INTERPOLATION_FRAMES
    assert cfg.fallback.limit_fraction == defaults.LIMIT_FRACTION and cfg.fallback.prompt == defaults.FALLBACK_PROMPT
    monitor = inspect.signature(InstabilityMonitor).parameters
    assert monitor["tau_stab"].default is defaults.TAU_STAB and monitor["num_probes"].default is defaults.NUM_PROBES
    assert inspect.signature(DirectionalSensitivity).parameters["num_probes"].default is defaults.NUM_PROBES
    fb = {f.name: f.default for f in dataclasses.fields(StandFallback)}
    assert fb["frames"] is defaults.INTERPOLATION_FRAMES and fb["limit_fraction"] is defaults.LIMIT_FRACTION
    assert set(SECTIONS) == {"semantic", "instability", "kinematic", "fallback", "budgets", "generator", "tracker"}


def test_config_sections_are_typed_dataclasses_and_round_trip():
    cfg = parse_config({"semantic": {"enabled": False}, "instability": {"tau_stab": 3}})
    assert isinstance(cfg.instability.tau_stab, float) and cfg.instability.tau_stab == 3.0
    assert parse_config(cfg.to_dict()) == cfg


def test_the_public_names_of_the_instability_package_are_unchanged():
    import flowguard

    assert flowguard.DirectionalSensitivity is DirectionalSensitivity
    assert flowguard.InstabilityMonitor is InstabilityMonitor


SOAK = """
import gc, tracemalloc
import numpy as np
from gate_parts import DIM, ID_PROMPTS, OOD_PROMPT, make_gate, make_parts
from flowguard.kinematic import KinematicScreen
from flowguard.testing import ToyFlowGenerator

spec = KinematicScreen.for_g1().spec
rng = np.random.default_rng(3)
faults = [None, None, None, "raise", "nan_joints", "limit", "velocity_nan", "no_probe"]
gen = ToyFlowGenerator(spec, embedding_dim=DIM)
guarded = make_gate(spec, make_parts()).wrap(gen)
prompts = ID_PROMPTS + [OOD_PROMPT, "nan prompt"]

def run(n):
    for _ in range(n):
        gen.fault = faults[rng.integers(len(faults))]
        guarded.step(prompts[rng.integers(len(prompts))])

# Only what flowguard's own lines allocate, and not Stage 2's probe pool (~1 MB, redrawn when
# used up: a bounded cache).
keep = [tracemalloc.Filter(True, "*/flowguard/*"), tracemalloc.Filter(False, "*/instability/estimator.py")]

def heap():
    gc.collect()  # exceptions' reference cycles, collected at random points otherwise
    return sum(s.size for s in tracemalloc.take_snapshot().filter_traces(keep).statistics("filename"))

tracemalloc.start()
run(250)  # past the monitor's 200 readings and every cache's warm-up
base = heap()
run(300)
print(heap() - base)
"""


def test_a_short_soak_keeps_the_python_heap_flat():
    import os
    from pathlib import Path

    # A fresh interpreter: threads and caches of other tests must not count as the Gate's memory.
    tests = Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tests.parent), str(tests), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", SOAK], capture_output=True, text=True, env=env, check=True)
    grown = int(out.stdout.strip().splitlines()[-1])
    # A leaked 8x29 segment per step alone would be ~0.7 MB over 300 steps.
    assert grown < 250_000, f"Python heap grew by {grown / 1e3:.0f} kB over 300 steps"


def test_joined_and_cut_segments_are_private_read_only_float64_and_refuse_a_mixed_join():
    # Segment.concat / tail skip the constructor's copies: what they return must still be what a
    # constructed Segment is (read-only float64, no view of a caller's writable buffer).
    from flowguard.errors import InputValidationError
    from flowguard.protocols import Segment

    buf = np.arange(2 * 29, dtype=np.float32).reshape(2, 29)
    a = Segment(buf, np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), 50.0)
    buf[:] = -1.0  # the caller's buffer changes after construction
    b = Segment.concat([a, a.tail(1)])
    for seg in (b, b.tail(2), b.tail(0), b.tail(99)):
        assert seg.joint_pos.dtype == np.float64 and not seg.joint_pos.flags.writeable
        assert not seg.root_pos.flags.writeable and not seg.root_quat_wxyz.flags.writeable
    assert b.num_frames == 3 and b.tail(0).num_frames == 0 and b.tail(99).num_frames == 3
    np.testing.assert_array_equal(b.joint_pos[2], np.arange(29, 58))  # not the caller's -1s
    with pytest.raises(ValueError):
        b.joint_pos[0, 0] = 1.0
    other = Segment(np.zeros((1, 12)), np.zeros((1, 3)), np.tile([1.0, 0, 0, 0], (1, 1)), 50.0)
    with pytest.raises(InputValidationError, match="one joint count"):
        Segment.concat([a, other])
