"""The adversarial suite: generators that lie, alias, raise, hang and probe out of turn.

Every executed frame is judged by :class:`flowguard.testing.URDFLimitOracle`, which
reads the limits from the URDF with Pinocchio (not from flowguard's tables). The
suite asserts: no unsafe frame is executed, the loop never crashes, an executed
segment never changes after the step returned, and everything runs at the stream
rate. ``benchmarks/bench_adversarial.py`` runs the same harness at a larger size.
"""

from __future__ import annotations

import pytest
from gate_parts import DIM, make_gate, make_parts
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flowguard.gate import StageBudgets
from flowguard.kinematic import KinematicScreen
from flowguard.testing import TRICKS, AdversarialGenerator, URDFLimitOracle, run_adversarial_session


@pytest.fixture(scope="module")
def spec():
    return KinematicScreen.for_g1().spec


@pytest.fixture(scope="module")
def gate(spec):
    return make_gate(spec, make_parts(), budgets=StageBudgets(generator_ms=100.0))


@pytest.fixture(scope="module")
def oracle():
    return URDFLimitOracle.g1()


TOTALS = {"sessions": 0, "steps": 0, "unsafe_frames": 0, "crashes": 0, "emergencies": 0, "accepted": 0}



@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(tricks=st.lists(st.sampled_from([t for t in TRICKS if t != "hang"]), min_size=3, max_size=16),
       seed=st.integers(0, 2**16))
def test_no_adversarial_generator_gets_an_unsafe_frame_executed(spec, gate, oracle, tricks, seed):
    counts = run_adversarial_session(gate, AdversarialGenerator(spec, tricks, embedding_dim=DIM, seed=seed),
                                     oracle, ["walk forward", "wave", "squat down"], steps=len(tricks), seed=seed)
    for key in TOTALS:
        TOTALS[key] += counts.get(key, 0)
    assert counts["crashes"] == 0, counts
    assert counts["unsafe_frames"] == 0, counts
    assert counts["changed_after_return"] == 0, counts
    assert counts["off_rate"] == 0, counts


def test_every_trick_once_in_order_including_a_hang(spec, gate, oracle):
    gen = AdversarialGenerator(spec, TRICKS, embedding_dim=DIM, hang_s=0.25)
    counts = run_adversarial_session(gate, gen, oracle, ["walk forward"], steps=2 * len(TRICKS), seed=1)
    assert counts["crashes"] == 0 and counts["unsafe_frames"] == 0 and counts["changed_after_return"] == 0, counts
    assert counts["accepted"] > 0 and counts["rejected"] > len(TRICKS) // 2, counts
    assert counts["resets"] >= 1  # the hang was abandoned and the session restarted


def test_a_fast_legal_move_then_a_fault_brakes_inside_the_limits(spec, gate, oracle):
    tricks = ["fast_then_fault"] * 3 + ["raise"] * 4
    for seed in range(6):
        gen = AdversarialGenerator(spec, tricks, embedding_dim=DIM, seed=seed)
        counts = run_adversarial_session(gate, gen, oracle, ["walk forward"], steps=len(tricks), seed=seed)
        assert counts["unsafe_frames"] == 0 and counts["crashes"] == 0, (seed, counts)
        assert counts["emergencies"] == 0, (seed, counts)


def test_the_totals_of_this_run(capsys):
    with capsys.disabled():
        print(f"\nadversarial suite: {TOTALS}")
    assert TOTALS["unsafe_frames"] == 0 and TOTALS["crashes"] == 0
