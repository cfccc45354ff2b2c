"""Stage 2 measured concurrently (flowguard.instability_async): same R, same fail-closed rules."""

from __future__ import annotations

import time

import numpy as np
import pytest

from flowguard.errors import ConfigError
from flowguard.gate import Gate
from flowguard.instability_async import ConcurrentInstabilityMonitor
from flowguard.kinematic import KinematicScreen
from flowguard.testing import ToyFlowGenerator

DIM = 8


class Encoder:
    name, dim = "const", DIM

    def encode(self, prompts):
        return np.ones((len(prompts), DIM), np.float32)


def exact_R(gen, z, probes):
    """R from the closed-form Jacobian of the toy field (float64)."""
    J = gen.exact_jacobian(z)
    eps = probes / np.linalg.norm(probes, axis=1, keepdims=True)
    g = np.einsum("mi,ij,mj->m", eps, J, eps)
    return float(np.sqrt(np.mean((g - g.mean()) ** 2))), float(g.mean())


@pytest.mark.parametrize("parts", [1, 2, 4])
def test_concurrent_R_equals_the_closed_form(spec, parts):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, instability=2.0)
    mon = ConcurrentInstabilityMonitor(tau_stab=100.0, num_probes=16, method="central-diff", seed=3, parts=parts)
    z = np.random.default_rng(1).standard_normal((1, gen.latent_dim))
    cond = gen.target(np.ones(DIM))[None]
    mon.begin_step()
    mon(gen.velocity, z, 0.0, cond, v=gen.velocity(z, 0.0, cond))
    z[:] = np.nan  # the generator moves on and reuses its buffer: the monitor measured a copy
    reading = mon.end_step()
    probes = np.random.default_rng(3).standard_normal((16, gen.latent_dim))
    R, g_mean = exact_R(gen, np.random.default_rng(1).standard_normal(gen.latent_dim), probes)
    assert reading.probed and reading.error is None and not reading.nonfinite
    assert reading.R == pytest.approx(R, rel=1e-5) and reading.g_mean == pytest.approx(g_mean, rel=1e-5)
    assert reading.num_evals == 32 and reading.method == "central-diff"
    mon.close()


def gate_with(spec, monitor):
    return Gate(instability=monitor, kinematic=KinematicScreen(spec, collision="spheres"), encoder=Encoder())


def test_the_gate_runs_a_concurrent_monitor_as_it_is(spec):
    mon = ConcurrentInstabilityMonitor(tau_stab=0.5, method="auto", seed=0)
    guarded = gate_with(spec, mon).wrap(ToyFlowGenerator(spec, embedding_dim=DIM), seed=0)
    d = guarded.step("walk")
    assert d.accepted, d.reason
    assert d.stages["instability"].status == "pass" and d.stages["instability"].score <= 0.5
    assert guarded.monitor is not mon and isinstance(guarded.monitor, ConcurrentInstabilityMonitor)  # wrap() -> fresh()
    assert guarded.monitor._method == "central-diff"  # auto resolved on the first (warm-up) call, then split


@pytest.mark.parametrize("fault,stage,status,reason", [
    ("velocity_raise", "instability", "error", "velocity_fn raised"),
    ("velocity_nan", "instability", "reject", "non-finite"),
    ("no_probe", "instability", "error", "never called"),
])
def test_faults_still_fail_closed(spec, fault, stage, status, reason):
    mon = ConcurrentInstabilityMonitor(tau_stab=0.5, method="central-diff", seed=0)
    guarded = gate_with(spec, mon).wrap(ToyFlowGenerator(spec, embedding_dim=DIM, fault=fault), seed=0, warm_up=False)
    d = guarded.step("walk")
    assert not d.accepted and d.stage == stage
    assert d.stages[stage].status == status and reason in d.stages[stage].reason
    assert d.fallback


def test_an_unstable_field_is_rejected(spec):
    mon = ConcurrentInstabilityMonitor(tau_stab=0.05, method="central-diff", seed=0)
    guarded = gate_with(spec, mon).wrap(ToyFlowGenerator(spec, embedding_dim=DIM, instability=3.0), seed=0)
    d = guarded.step("walk")
    assert not d.accepted and d.stage == "instability" and "generation unstable" in d.reason


def test_a_late_reading_is_a_rejection_and_never_leaks_into_the_next_step(spec):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    slow = {"on": True}

    def velocity(z, u, cond):
        if slow["on"]:
            time.sleep(1.0)
        return gen.velocity(z, u, cond)

    mon = ConcurrentInstabilityMonitor(tau_stab=0.5, method="central-diff", seed=0, parts=1, timeout_ms=20.0)
    z = np.zeros((1, gen.latent_dim))
    cond = gen.target(np.ones(DIM))[None]
    mon.begin_step()
    mon(velocity, z, 0.0, cond)
    deadline = time.perf_counter() + 5.0
    while mon._probe._reading._next == 0 and time.perf_counter() < deadline:  # until the worker holds the only chunk
        time.sleep(0.001)
    t0 = time.perf_counter()
    late = mon.end_step()
    assert time.perf_counter() - t0 < 0.7  # gave up after 20 ms (plus scheduling) instead of waiting 1 s
    assert late.triggered and late.R == np.inf and "late" in late.error
    slow["on"] = False
    mon.begin_step()
    mon(velocity, z, 0.0, cond)
    fresh = mon.end_step()
    assert fresh.error is None and fresh.step == late.step + 1 and np.isfinite(fresh.R)
    mon.close()


def test_bad_arguments():
    with pytest.raises(ConfigError, match="parts"):
        ConcurrentInstabilityMonitor(num_probes=16, parts=9)
    with pytest.raises(ConfigError, match="timeout_ms"):
        ConcurrentInstabilityMonitor(timeout_ms=0)
