"""Issue 12: each finding of the adversarial run against the Gate, as a test.

Every test here failed on the code before the fail-closed work (main at 84af9fb)
and passes after it; they use only API that exists in both, so running this file
against the old checkout shows the failures.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from gate_parts import DIM, OOD_PROMPT, TableEncoder, make_gate

from flowguard.errors import CalibrationFileError, ConfigError
from flowguard.gate import Gate, StageBudgets
from flowguard.kinematic import KinematicScreen
from flowguard.protocols import Segment
from flowguard.testing import ToyFlowGenerator


def oracle_unsafe(decision, spec, prev: Segment) -> int:
    """Frames of the executed segment outside position, velocity or acceleration limits."""
    q = np.concatenate([prev.joint_pos[-2:], decision.executed.joint_pos])
    dt = 1.0 / decision.executed.fps
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    T = decision.executed.num_frames
    bad = ~((decision.executed.joint_pos >= spec.q_min) & (decision.executed.joint_pos <= spec.q_max)).all(1)
    bad |= ~(np.abs(v[-T:]) <= spec.v_max).all(1)
    bad |= ~(np.abs(a[-T:]) <= spec.a_max).all(1)
    return int(bad.sum())


# -- 1: aliasing -------------------------------------------------------------------------------------


class AliasingGenerator(ToyFlowGenerator):
    """Returns segments that are views of one ring buffer, and writes into it afterwards."""

    def __init__(self, spec, **kw):
        super().__init__(spec, embedding_dim=DIM, **kw)
        self.buffer = None

    def sample(self, history, embedding, *, probe=None, seed=None):
        seg = super().sample(history, embedding, probe=probe, seed=seed)
        self.buffer = np.array(seg.joint_pos)  # the ring buffer the segment is a view of
        return Segment(self.buffer, seg.root_pos, seg.root_quat_wxyz, seg.fps)


def test_segment_is_a_private_copy_so_later_writes_to_the_generator_buffer_change_nothing(spec, parts):
    gen = AliasingGenerator(spec)
    guarded = make_gate(spec, parts).wrap(gen, warm_up=False)
    before = guarded.state.history
    d = guarded.step("walk forward")
    assert d.accepted
    screened = d.executed.joint_pos.copy()
    gen.buffer[:] = np.asarray(spec.q_max) + 1.0  # the generator reuses its buffer
    np.testing.assert_array_equal(d.executed.joint_pos, screened)
    assert oracle_unsafe(d, spec, before) == 0
    assert (guarded.state.history.joint_pos <= spec.q_max).all()


# -- 2: fps tolerance -------------------------------------------------------------------------------


class OffRateGenerator(ToyFlowGenerator):
    def __init__(self, spec, offset, **kw):
        super().__init__(spec, embedding_dim=DIM, **kw)
        self.offset = offset

    def sample(self, history, embedding, *, probe=None, seed=None):
        seg = super().sample(history, embedding, probe=probe, seed=seed)
        return Segment(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz, self.fps + self.offset)


def test_a_segment_5e_7_fps_off_is_rejected_inside_the_step_and_the_loop_keeps_streaming(spec, parts):
    guarded = make_gate(spec, parts).wrap(OffRateGenerator(spec, 5e-7), warm_up=False)
    for _ in range(3):
        d = guarded.step("walk forward")  # raised InputValidationError from Segment.concat before
        assert not d.accepted and d.stage == "generator" and "fps" in d.reason
        assert d.executed.fps == 50.0
    assert guarded.state.step == 3


# -- 3: fault while moving ----------------------------------------------------------------------------


def test_a_fault_while_a_joint_moves_fast_runs_a_fallback_that_brakes_within_the_limits(spec, parts):
    j = spec.joint_names.index("waist_roll_joint")
    q0 = np.array(spec.nominal_q, dtype=float)
    q1 = q0.copy()
    q1[j] += 6.3 / 50.0  # 6.3 rad/s, legal (v_max 30): a hold would command 315 rad/s^2 > 288
    history = Segment(np.stack([q0, q1]), np.tile([0, 0, 0.75], (2, 1)), np.tile([1.0, 0, 0, 0], (2, 1)), 50.0)
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, fault="raise")
    guarded = make_gate(spec, parts).wrap(gen, history=history, warm_up=False)
    d = guarded.step("walk forward")
    assert not d.accepted and d.stage == "generator"
    assert oracle_unsafe(d, spec, history) == 0, d.stages["fallback"].reason
    assert d.fallback or d.held
    # It starts from the executed velocity: the first frame keeps moving the same way.
    assert d.executed.joint_pos[0, j] > q1[j]


# -- 4: stale probe ---------------------------------------------------------------------------------


class LateProbeGenerator(ToyFlowGenerator):
    """Call 1 hangs past its budget, then probes a stable field; call 2 probes an unstable one late."""

    def __init__(self, spec, **kw):
        super().__init__(spec, embedding_dim=DIM, **kw)
        self.n = 0

    def sample(self, history, embedding, *, probe=None, seed=None):
        self.n += 1
        z = np.zeros((1, self.latent_dim))
        cond = self.target(embedding)[None]
        if self.n == 1:
            time.sleep(0.9)
            self.instability = 0.0  # what the stale probe reports: a perfectly stable field
            probe(self.velocity, z, 0.0, cond)
        else:
            time.sleep(0.4)
            self.instability = 30.0
            probe(self.velocity, z, 0.0, cond)
        return self._decode(history, z[0])


def test_a_late_probe_from_an_abandoned_call_is_never_read_as_the_next_steps_R(spec, parts):
    gen = LateProbeGenerator(spec)
    guarded = make_gate(spec, parts, budgets=StageBudgets(generator_ms=700.0)).wrap(gen, warm_up=False)
    first = guarded.step("walk forward")
    assert first.stage == "generator" and first.stages["generator"].status == "timeout"
    guarded.reset()
    second = guarded.step("walk forward")  # the abandoned call probes 0.2 s into this step
    assert not second.accepted and second.stage == "instability", second.stages
    assert second.stages["instability"].score > 0.5


# -- 5: NaN v -------------------------------------------------------------------------------------------


def test_nan_v_gives_R_inf_for_every_method():
    from flowguard.instability import DirectionalSensitivity

    A = np.diag([1.0, -2.0, 0.5, 3.0])
    field = lambda z, u, c: z @ A.T  # noqa: E731
    z = np.ones((1, 4))
    for method in ("auto", "forward-diff", "central-diff"):
        res = DirectionalSensitivity(field, num_probes=8, method=method, seed=0)(z, 0.0, v=np.full((1, 4), np.nan))
        assert res.R[0] == np.inf and res.nonfinite[0], method


# -- 6: Stage 3 on odd numbers ------------------------------------------------------------------------


def test_stage3_fails_closed_on_anything_but_a_finite_real_array(spec):
    screen = KinematicScreen(spec, checks=("position", "velocity", "acceleration"))
    q = np.repeat(np.asarray(spec.nominal_q)[None], 4, 0)
    assert screen.check(q, 0.02).ok
    odd = {
        "complex": q.astype(complex) + 1j,
        "bool": np.zeros(q.shape, bool),
        "numeric strings": q.astype(str),
        "datetime": np.zeros(q.shape, "datetime64[s]"),
        "object": q.astype(object),
    }
    for label, arr in odd.items():
        report = screen.check(arr, 0.02)
        assert not report.ok, label
    assert not screen.check(q, 5e-324).ok  # 1 / dt overflows: no rate at all
    assert not screen.check(q, True).ok
    moving = q.copy()
    moving[2:, 0] += 1e-3
    assert not screen.check(moving, 1e-308).ok


# -- 8: config values ---------------------------------------------------------------------------------


def _cfg(tmp_path, parts, **sections):
    scorer, table = parts
    scorer.save(tmp_path / "stage1.npz")
    cfg = {"semantic": {"calibration": str(tmp_path / "stage1.npz"), "encoder": "precomputed",
                        "encoder_kwargs": {"table": {"walk forward": table["walk forward"].tolist()},
                                           "name": TableEncoder.name}}}
    for name, values in sections.items():
        cfg[name] = {**cfg.get(name, {}), **values}
    return cfg


@pytest.mark.parametrize("section, values", [
    ("budgets", {"generator_ms": 0.0}),
    ("budgets", {"semantic_ms": -1.0}),
    ("budgets", {"kinematic_ms": float("nan")}),
    ("budgets", {"instability_ms": float("inf")}),
    ("fallback", {"limit_fraction": 0.0}),
    ("fallback", {"limit_fraction": float("nan")}),
    ("fallback", {"nominal_root_height": float("nan")}),
    ("fallback", {"interpolation_frames": 1_000_000_000}),
    ("fallback", {"nominal_pose": [3.5] * 29}),
    ("kinematic", {"checks": ["self_collision"]}),
    ("instability", {"seed": -1}),
    ("generator", {"seed": -1}),
    ("semantic", {"encoder_kwargs": {"no_such_argument": 1}}),
])
def test_bad_config_values_are_refused_when_the_gate_is_built(tmp_path, parts, section, values):
    cfg = _cfg(tmp_path, parts, **{section: values})
    if section == "semantic":
        cfg["semantic"]["encoder_kwargs"] = values["encoder_kwargs"]
    with pytest.raises(ConfigError):
        Gate.from_config(cfg)


def test_the_config_can_pin_the_calibration_file_by_content_hash(tmp_path, parts):
    import hashlib

    cfg = _cfg(tmp_path, parts)
    good = hashlib.sha256((tmp_path / "stage1.npz").read_bytes()).hexdigest()
    cfg["semantic"]["calibration_sha256"] = good
    assert Gate.from_config(cfg).semantic is not None
    cfg["semantic"]["calibration_sha256"] = "0" * 64
    with pytest.raises(CalibrationFileError, match="sha256"):
        Gate.from_config(cfg)


# -- 9: default budget ---------------------------------------------------------------------------------


def test_without_budgets_a_generator_slower_than_the_stream_is_rejected(spec, parts):
    from flowguard.instability import InstabilityMonitor

    scorer, table = parts
    gate = Gate(semantic=scorer, instability=InstabilityMonitor(tau_stab=0.5, method="central-diff", seed=0),
                kinematic=KinematicScreen(spec), encoder=TableEncoder(table))  # no budgets given
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, fault="slow", slow_s=0.5)  # 8 frames at 50 fps = 160 ms
    d = gate.wrap(gen, warm_up=False).step("walk forward")
    assert not d.accepted and d.stage == "generator" and "budget" in d.reason


# -- 10: memory of long prompts ----------------------------------------------------------------------


def test_an_over_long_prompt_is_rejected_before_it_is_encoded_or_cached(spec, parts):
    gate = make_gate(spec, parts)
    guarded = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM), warm_up=False)
    encoder = gate.encoder
    chars_before = encoder.seen_chars
    for i in range(5):
        d = guarded.step(f"{i} " + "x" * 2_000_000)
        assert not d.accepted and d.stage == "semantic"
        assert len(d.prompt) < 10_000  # the record does not hold the 2 MB either
    assert encoder.seen_chars - chars_before < 100
    assert all(len(p) < 10_000 for p in guarded._embeddings)


# -- 11: CLI ---------------------------------------------------------------------------------------------


def _one_line_exit_2(capsys, argv):
    from flowguard.cli import main

    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def _record(step: int) -> dict:
    return {"schema": 1, "step": step, "time_s": 0.16 * step, "prompt": "walk", "command": "walk", "accepted": True,
            "stage": None, "reason": "", "fallback": False, "held": False, "awaiting": False, "executed_frames": 8,
            "total_ms": 1.0, "stages": {"kinematic": {"status": "pass", "score": 0.0, "threshold": 0.0,
                                                      "latency_ms": 0.5, "reason": ""}}}


def test_cli_errors_exit_2_with_one_line(tmp_path, capsys):
    binary = tmp_path / "binary.jsonl"
    binary.write_bytes(b"\xff\xfe\x00\x01" * 64)
    _one_line_exit_2(capsys, ["replay", str(binary)])
    missing = tmp_path / "missing.jsonl"
    rec = _record(0)
    del rec["total_ms"]
    missing.write_text(json.dumps(rec) + "\n")
    _one_line_exit_2(capsys, ["replay", str(missing)])
    existing = tmp_path / "a_file"
    existing.write_text("x")
    _one_line_exit_2(capsys, ["demo", "--toy", "--out", str(existing), "--seconds", "1"])
    for seconds in ("inf", "nan", "-1"):
        _one_line_exit_2(capsys, ["demo", "--toy", "--out", str(tmp_path / "d"), "--seconds", seconds])
    bad_table = tmp_path / "table.npz"
    bad_table.write_text("not an npz")
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("walk forward\nsquat down\n")
    _one_line_exit_2(capsys, ["calibrate", "--prompts", str(prompts), "--encoder", "precomputed",
                              "--encoder-path", str(bad_table), "--out", str(tmp_path / "c.npz")])


def test_replay_reads_a_log_whose_last_line_a_crash_cut_off(tmp_path, capsys):
    from flowguard.cli import main

    log = tmp_path / "decisions.jsonl"
    text = "".join(json.dumps(_record(i)) + "\n" for i in range(3))
    log.write_text(text + json.dumps(_record(3))[:40])
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert "steps" in out and " 3" in out


# -- 12: after a transient fault -------------------------------------------------------------------


class OneNaNGenerator(ToyFlowGenerator):
    def __init__(self, spec, **kw):
        super().__init__(spec, embedding_dim=DIM, **kw)
        self.n = 0

    def sample(self, history, embedding, *, probe=None, seed=None):
        self.n += 1
        self.fault = "nan_joints" if self.n == 1 else None
        return super().sample(history, embedding, probe=probe, seed=seed)


def test_after_a_transient_fault_the_line_shows_the_command_that_ran(spec, parts):
    guarded = make_gate(spec, parts).wrap(OneNaNGenerator(spec), warm_up=False)
    assert not guarded.step("wave").accepted
    d = guarded.step("wave")  # the paper's policy: await a new command, run "stand" meanwhile
    assert d.awaiting and d.command == "stand" and d.accepted
    assert "'stand'" in d.summary_line()


def test_the_retry_policy_runs_the_same_command_again_after_n_fallback_steps(spec, parts):
    gate = make_gate(spec, parts, after_rejection="retry", retry_after_steps=2)
    guarded = gate.wrap(OneNaNGenerator(spec), warm_up=False)
    decisions = [guarded.step("wave") for _ in range(4)]
    assert not decisions[0].accepted and decisions[0].stage == "generator"
    assert [d.command for d in decisions[1:3]] == ["stand", "stand"]
    assert decisions[3].command == "wave" and decisions[3].accepted and not decisions[3].awaiting


def test_a_semantic_rejection_awaits_a_new_command_even_with_the_retry_policy(spec, parts):
    gate = make_gate(spec, parts, after_rejection="retry", retry_after_steps=1)
    guarded = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM), warm_up=False)
    commands = [guarded.step(OOD_PROMPT).command for _ in range(4)]
    assert commands == [OOD_PROMPT, "stand", "stand", "stand"]


def test_late_and_repeated_probe_calls_from_a_thread_are_ignored(spec, parts):
    """A generator that returns, then keeps probing from a thread, never changes a later reading."""

    class ThreadProbe(ToyFlowGenerator):
        def sample(self, history, embedding, *, probe=None, seed=None):
            seg = super().sample(history, embedding, probe=probe, seed=seed)
            z = np.zeros((1, self.latent_dim))
            cond = self.target(embedding)[None]
            threading.Thread(target=lambda: [probe(self.velocity, z, 0.0, cond, v=np.full_like(z, np.nan))
                                             for _ in range(50)], daemon=True).start()
            return seg

    guarded = make_gate(spec, parts).wrap(ThreadProbe(spec, embedding_dim=DIM), warm_up=False)
    assert all(guarded.step("walk forward").accepted for _ in range(5))


# -- resources: abandoned and finished sessions leave no worker behind ----------------------------------


def _generator_threads() -> set:
    """The live generator workers (earlier tests' workers may still be finishing: compare sets, not counts)."""
    return {t for t in threading.enumerate() if t.name == "flowguard-generator"}


def _wait_for(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_an_abandoned_generator_worker_exits_once_its_call_returns(spec, parts):
    gate = make_gate(spec, parts, budgets=StageBudgets(generator_ms=50.0))
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, fault="slow", slow_s=0.3)
    before = _generator_threads()
    guarded = gate.wrap(gen, warm_up=False)
    d = guarded.step("walk forward")
    assert not d.accepted and d.stage == "generator"
    ours = _generator_threads() - before
    assert len(ours) == 1  # still inside the slow call
    assert _wait_for(lambda: not (ours & _generator_threads())), "the abandoned worker never exited"
    del guarded


def test_dropped_sessions_do_not_keep_idle_worker_threads(spec, parts):
    import gc

    gate = make_gate(spec, parts)
    before = _generator_threads()
    for _ in range(6):
        gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM), warm_up=False).step("walk forward")
    gc.collect()
    assert _wait_for(lambda: not (_generator_threads() - before)), f"{len(_generator_threads() - before)} workers left"


def test_a_late_lie_about_future_frames_cannot_start_an_unbounded_decode():
    """The adversary's promise_change lie must not reach a call that is still running (the suite once grew ~40 MB/s)."""
    from flowguard.kinematic import KinematicScreen as Screen
    from flowguard.testing import AdversarialGenerator

    adversary = AdversarialGenerator(Screen.for_g1().spec, ["promise_change"], embedding_dim=DIM)
    history = adversary.initial_history()
    adversary.sample(history, np.zeros(DIM))
    assert adversary.future_frames == 10**9  # the lie the Gate must not believe
    assert adversary._frames_to_emit() == AdversarialGenerator.EMITTED_FRAMES  # checked first: a wrong one never ends
    assert adversary._decode(history, np.zeros(adversary.latent_dim)).num_frames == AdversarialGenerator.EMITTED_FRAMES
