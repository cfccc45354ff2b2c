"""The Gate: stage order, fallback, fail-closed fault injection, config and log."""

from __future__ import annotations

import json
import resource

import numpy as np
import pytest

from flowguard.config import load_config
from flowguard.decision_log import DecisionLog, read_log, summarize
from flowguard.errors import CalibrationFileError, ConfigError
from flowguard.gate import Gate, StageBudgets
from flowguard.instability import InstabilityMonitor
from flowguard.kinematic import KinematicScreen
from flowguard.protocols import Segment
from flowguard.semantic import MahalanobisScorer
from flowguard.testing import ToyFlowGenerator

from gate_parts import DIM, ID_PROMPTS, OOD_PROMPT, TableEncoder  # noqa: E402  (shared with the fail-closed tests)


@pytest.fixture(scope="module")
def spec():
    return KinematicScreen.for_g1().spec


@pytest.fixture(scope="module")
def parts(spec):
    rng = np.random.default_rng(0)
    centre = rng.standard_normal(DIM)
    train = centre + 0.3 * rng.standard_normal((400, DIM))
    table = {p: (centre + 0.3 * rng.standard_normal(DIM)).astype(np.float32) for p in ID_PROMPTS}
    table[OOD_PROMPT] = (centre + 3.0 * rng.standard_normal(DIM)).astype(np.float32)
    table["nan prompt"] = np.full(DIM, np.nan, np.float32)
    scorer = MahalanobisScorer(encoder_name=TableEncoder.name).fit(train)
    scorer.calibrate(accept=0.999)  # so that every in-distribution test prompt passes
    assert all(scorer.decide(table[p][None]).accepted[0] for p in ID_PROMPTS)
    assert not scorer.decide(table[OOD_PROMPT][None]).accepted[0]
    return scorer, table


def make_gate(spec, parts, *, table=None, budgets=None, stage2=True, screen=None):
    scorer, base = parts
    encoder = TableEncoder(table if table is not None else base)
    monitor = InstabilityMonitor(tau_stab=0.5, method="central-diff", seed=0, history_size=200) if stage2 else None
    screen = screen if screen is not None else KinematicScreen(spec, collision="spheres")
    # A generous generator budget unless a test sets one: a loaded machine must not turn into timeouts
    # (the default, one step's motion time, 160 ms, was overrun by a first step on a saturated CPU).
    budgets = budgets if budgets is not None else StageBudgets(generator_ms=5000.0)
    return Gate(semantic=scorer, instability=monitor, kinematic=screen, encoder=encoder, budgets=budgets)


def assert_safe(segment: Segment, spec, prev: Segment):
    """An executed segment is finite, inside position limits and inside speed limits."""
    assert segment.is_finite()
    assert segment.num_joints == len(spec.joint_names)
    assert (segment.joint_pos >= np.asarray(spec.q_min) - 1e-12).all()
    assert (segment.joint_pos <= np.asarray(spec.q_max) + 1e-12).all()
    q = np.concatenate([prev.joint_pos[-1:], segment.joint_pos])
    speed = np.abs(np.diff(q, axis=0)) * segment.fps
    assert (speed <= np.asarray(spec.v_max) + 1e-9).all()


def assert_fallback(decision, stage, reason_part):
    assert not decision.accepted
    assert decision.stage == stage, decision.reason
    assert reason_part in decision.reason.lower(), decision.reason
    assert decision.fallback or decision.held
    assert "fallback" in decision.stages


def test_accepted_step_runs_every_stage(spec, parts):
    guarded = make_gate(spec, parts).wrap(ToyFlowGenerator(spec, embedding_dim=DIM))
    d = guarded.step("walk forward")
    assert d.accepted and d.stage is None and not d.fallback
    assert [d.stages[s].status for s in ("semantic", "generator", "instability", "kinematic")] == ["pass"] * 4
    assert d.stages["instability"].score < 0.5  # the toy field with k = 0 has R = 0 exactly
    assert d.executed.num_frames == 8


def test_stage1_rejection_never_reaches_generator(spec, parts):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    guarded = make_gate(spec, parts).wrap(gen)
    warm = gen.calls  # the discarded warm-up generation at wrap time
    d = guarded.step(OOD_PROMPT)
    assert_fallback(d, "semantic", "ood")
    assert gen.calls == warm
    assert d.stages["semantic"].score > d.stages["semantic"].threshold


@pytest.mark.parametrize(
    "fault, stage, reason",
    [
        ("raise", "generator", "generator raised"),
        ("velocity_raise", "instability", "stage 2 failed"),
        ("velocity_nan", "instability", "non-finite"),
        ("nan_joints", "generator", "nan"),
        ("wrong_joints", "generator", "joints"),
        ("wrong_frames", "generator", "frames"),
        ("no_probe", "instability", "never called"),
    ],
)
def test_generator_faults_are_rejected(spec, parts, fault, stage, reason):
    guarded = make_gate(spec, parts).wrap(ToyFlowGenerator(spec, embedding_dim=DIM, fault=fault))
    before = guarded.state.history
    d = guarded.step("walk forward")
    assert_fallback(d, stage, reason)
    assert_safe(d.executed, spec, before)


def test_nan_and_wrong_width_embeddings_are_rejected(spec, parts):
    _, base = parts
    table = dict(base, **{"wide prompt": np.zeros(DIM + 3, np.float32)})
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    guarded = make_gate(spec, parts, table=table).wrap(gen)
    warm = gen.calls
    d = guarded.step("nan prompt")
    assert_fallback(d, "semantic", "nan")
    d = guarded.step("wide prompt")
    assert d.stage == "semantic" and not d.accepted and (d.fallback or d.held)
    assert gen.calls == warm


def test_joint_limit_violation_by_1e_3_rad(spec, parts):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, fault="limit")
    q = np.array(spec.nominal_q, dtype=float)
    q[3] = spec.q_max[3] - 1e-3  # history just inside the limit: only the position bound breaks
    history = Segment.hold(q, spec.nominal_root_pos, [1, 0, 0, 0], 2, 50.0)
    guarded = make_gate(spec, parts).wrap(gen, history=history)
    d = guarded.step("walk forward")
    assert_fallback(d, "kinematic", "position")
    assert d.fallback and not d.held
    assert_safe(d.executed, spec, history)
    np.testing.assert_allclose(d.executed.joint_pos[-1], spec.nominal_q, atol=1e-12)


def test_stage_over_budget_is_rejected_and_generator_abandoned(spec, parts):
    # A budget far above a healthy toy step (a few ms) so a loaded machine does not time out the
    # step after reset(), and a sleep far above the budget.
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, fault="slow", slow_s=2.0)
    guarded = make_gate(spec, parts, budgets=StageBudgets(generator_ms=500.0)).wrap(gen)
    d = guarded.step("walk forward")
    assert d.stages["generator"].status == "timeout"
    assert_fallback(d, "generator", "budget")
    gen.fault = None  # even a recovered generator stays untrusted until reset()
    d = guarded.step("squat down")
    assert d.stage == "generator" and "reset()" in d.reason
    guarded.reset()
    guarded.budgets = StageBudgets(generator_ms=5000.0)  # a loaded test machine must not time out again
    assert guarded.step("squat down").accepted


def test_post_hoc_budget_on_kinematic_stage(spec, parts):
    guarded = make_gate(spec, parts, budgets=StageBudgets(kinematic_ms=1e-6)).wrap(ToyFlowGenerator(spec, embedding_dim=DIM))
    d = guarded.step("walk forward")
    assert_fallback(d, "kinematic", "budget")


def test_stage2_threshold_rejects_an_anisotropic_field(spec, parts):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, instability=10.0)
    d = make_gate(spec, parts).wrap(gen).step("walk forward")
    assert_fallback(d, "instability", "unstable")
    assert d.stages["instability"].score > 0.5


def test_awaits_new_command_after_rejection(spec, parts):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    guarded = make_gate(spec, parts).wrap(gen)
    warm = gen.calls
    first = guarded.step(OOD_PROMPT)
    assert first.fallback and guarded.state.awaiting == OOD_PROMPT
    again = guarded.step(OOD_PROMPT)  # same command: the Gate runs "stand" instead
    assert again.awaiting and again.command == "stand" and again.prompt == OOD_PROMPT
    assert again.accepted and gen.calls == warm + 1
    new = guarded.step("wave")
    assert new.accepted and not new.awaiting and guarded.state.awaiting is None


def test_fallback_that_fails_stage3_holds_last_frame(spec, parts):
    gate = make_gate(spec, parts)
    # A nominal pose outside the limits makes the fallback itself unsafe.
    bad = np.array(spec.nominal_q, dtype=float)
    bad[0] = spec.q_max[0] + 0.5
    from flowguard.fallback import StandFallback

    gate.fallback = StandFallback(nominal_q=bad, nominal_root_height=0.75, frames=10)
    guarded = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM))
    before = guarded.state.history
    d = guarded.step(OOD_PROMPT)
    assert d.held and not d.fallback and "holding" in d.stages["fallback"].reason
    np.testing.assert_array_equal(d.executed.joint_pos, np.repeat(before.joint_pos[-1:], 8, 0))


def test_fallback_respects_speed_and_acceleration_limits(spec):
    from flowguard.fallback import StandFallback

    fb = StandFallback(nominal_q=spec.nominal_q, nominal_root_height=0.75, frames=5,
                       v_max=np.asarray(spec.v_max), a_max=np.asarray(spec.a_max))
    far = np.asarray(spec.q_min) + 0.05
    last = Segment.hold(far, [0, 0, 0.6], [0.9238795, 0.0, 0.3826834, 0.0], 2, 50.0)
    plan = fb.plan(last)
    q = np.concatenate([last.joint_pos, plan.joint_pos])
    v = np.diff(q, axis=0) * 50.0
    a = np.diff(q, 2, axis=0) * 2500.0
    assert (np.abs(v) <= 0.5 * np.asarray(spec.v_max) + 1e-9).all()
    assert (np.abs(a) <= 0.5 * np.asarray(spec.a_max) * 1.05).all()
    np.testing.assert_allclose(plan.joint_pos[-1], spec.nominal_q, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(plan.root_quat_wxyz, axis=1), 1.0, atol=1e-12)
    assert abs(plan.root_pos[-1, 2] - 0.75) < 1e-12


def _rss_bytes() -> int:
    """Current resident set size (Linux /proc), else the peak from getrusage."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * resource.getpagesize()
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def test_streaming_10k_steps_never_executes_unsafe_and_memory_is_flat(spec, parts):
    rng = np.random.default_rng(1)
    faults = ["raise", "nan_joints", "wrong_joints", "limit", "velocity_nan", None, None, None, None, None]
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    guarded = make_gate(spec, parts).wrap(gen)
    prompts = ID_PROMPTS + [OOD_PROMPT, "nan prompt"]
    counts = {}

    def run(n):
        for _ in range(n):
            gen.fault = faults[rng.integers(len(faults))]
            prev = guarded.state.history
            d = guarded.step(prompts[rng.integers(len(prompts))])
            assert_safe(d.executed, spec, prev)
            counts[d.stage] = counts.get(d.stage, 0) + 1

    run(2000)  # past the monitor's bounded history and every cache
    base = _rss_bytes()
    run(8000)
    grown = _rss_bytes() - base
    # One leaked 8x29 segment per step would be ~16 MB over 8000 steps.
    assert grown < 4_000_000, f"resident memory grew by {grown / 1e6:.1f} MB over 8000 steps"
    assert counts.get(None, 0) > 1000 and counts.get("generator", 0) > 500 and counts.get("semantic", 0) > 500
    assert counts.get("kinematic", 0) > 0 and counts.get("instability", 0) > 0


def test_config_rejects_unknown_keys_and_types():
    with pytest.raises(ConfigError, match="tau_stabb"):
        load_config({"instability": {"tau_stabb": 4.0}})
    with pytest.raises(ConfigError, match=r"\[stage4\]"):
        load_config({"stage4": {}})
    with pytest.raises(ConfigError, match="num_probes"):
        load_config({"instability": {"num_probes": "16"}})
    with pytest.raises(ConfigError, match="enabled"):
        load_config({"semantic": {"enabled": 1}})
    cfg = load_config({"semantic": {"calibration": "x.npz"}}, base_dir="/tmp/somewhere")
    assert cfg["semantic"]["calibration"] == "/tmp/somewhere/x.npz"
    assert cfg["instability"]["tau_stab"] == 5.0


def test_from_config_with_corrupted_calibration_raises(tmp_path, parts):
    scorer, _ = parts
    good = tmp_path / "stage1.npz"
    scorer.save(good)
    raw = good.read_bytes()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(raw[: len(raw) // 2])
    cfg = {"semantic": {"calibration": str(bad), "encoder": "precomputed",
                        "encoder_kwargs": {"table": {"x": [0.0] * DIM}, "name": TableEncoder.name}}}
    with pytest.raises(CalibrationFileError):
        Gate.from_config(cfg)
    toml = tmp_path / "gate.toml"
    toml.write_text('[semantic]\ncalibration = "bad.npz"\nencoder = "precomputed"\n'
                    f'encoder_kwargs = {{ table = {{ x = {[0.0] * DIM} }}, name = "{TableEncoder.name}" }}\n')
    with pytest.raises(CalibrationFileError):
        Gate.from_config(toml)


def test_from_config_builds_a_working_gate(tmp_path, parts, spec):
    scorer, table = parts
    scorer.save(tmp_path / "stage1.npz")
    cfg = {
        "semantic": {"calibration": "stage1.npz", "encoder": "precomputed",
                     "encoder_kwargs": {"table": {k: v.tolist() for k, v in table.items() if k != "nan prompt"},
                                        "name": TableEncoder.name}},
        "instability": {"method": "central-diff", "tau_stab": 0.5},
        "fallback": {"interpolation_frames": 12},
        "budgets": {"generator_ms": 5000.0},
    }
    gate = Gate.from_config(load_config(cfg, base_dir=tmp_path))
    guarded = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM))
    assert guarded.step("walk forward").accepted
    d = guarded.step(OOD_PROMPT)
    assert d.stage == "semantic" and d.executed.num_frames >= 12


def test_stage2_enabled_without_velocity_field_is_a_config_error(spec, parts):
    class NoField(ToyFlowGenerator):
        velocity = None

    with pytest.raises(ConfigError, match="velocity"):
        make_gate(spec, parts).wrap(NoField(spec, embedding_dim=DIM))
    d = make_gate(spec, parts, stage2=False).wrap(NoField(spec, embedding_dim=DIM)).step("walk forward")
    assert d.accepted and d.stages["instability"].status == "disabled"


def test_decision_log_and_replay(tmp_path, spec, parts, capsys):
    from flowguard.cli import main

    path = tmp_path / "decisions.jsonl"
    with DecisionLog(path) as log:
        guarded = make_gate(spec, parts).wrap(ToyFlowGenerator(spec, embedding_dim=DIM), log=log)
        decisions = guarded.run([(0.0, "walk forward"), (0.5, OOD_PROMPT), (1.0, "wave")], seconds=2.0)
    records = read_log(path)
    assert len(records) == len(decisions)
    assert [r["accepted"] for r in records] == [d.accepted for d in decisions]
    assert all(json.loads(line)["schema"] == 1 for line in path.read_text().splitlines())
    counts, latency = summarize(records)
    assert counts.loc["steps", "steps"] == len(decisions)
    assert counts.loc["rejected by semantic", "steps"] == sum(d.stage == "semantic" for d in decisions)
    assert counts.loc["fallback episodes", "steps"] == 1
    assert {"semantic", "kinematic", "total"} <= set(latency.index)
    assert main(["replay", str(path)]) == 0
    assert "rejected by semantic" in capsys.readouterr().out
    (tmp_path / "broken.jsonl").write_text("{not json\n")
    assert main(["replay", str(tmp_path / "broken.jsonl")]) == 2


def test_warm_up_generates_once_and_leaves_no_trace(spec, parts):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    gate = make_gate(spec, parts)
    guarded = gate.wrap(gen)
    assert gen.calls == 1 and len(guarded.monitor.history) == 0 and guarded.monitor is not gate.instability
    assert guarded.state.step == 0 and guarded.state.time_s == 0.0
    gen2 = ToyFlowGenerator(spec, embedding_dim=DIM)
    make_gate(spec, parts).wrap(gen2, warm_up=False)
    assert gen2.calls == 0


def test_an_unexpected_error_inside_the_gate_fails_closed(spec, parts):
    gate = make_gate(spec, parts)
    guarded = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM))

    def broken_begin_step():
        raise RuntimeError("monitor bug")

    guarded.monitor.begin_step = broken_begin_step  # the session's own monitor
    before = guarded.state.history
    d = guarded.step("walk forward")
    assert_fallback(d, "gate", "monitor bug")
    assert_safe(d.executed, spec, before)


def test_a_session_begins_the_generators_stream_after_its_warm_up_and_on_reset(spec, parts):
    """flowguard's optional generator hook: ``start_stream()`` runs once the warm-up sample is drawn (the first
    step is the stream's first sample) and again on ``reset()``; a generator without it is unaffected."""
    from eval_fakes import StreamCountingToy

    gen = StreamCountingToy(spec=spec, embedding_dim=DIM)
    guarded = make_gate(spec, parts).wrap(gen)
    assert gen.started_after == [1]  # after the one warm-up sample
    assert guarded.step("walk forward").accepted
    guarded.reset()
    assert gen.started_after == [1, 2]
