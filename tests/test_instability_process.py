"""Stage 2 in a worker process (flowguard.instability_process): the serial R, and every fail-closed rule."""

from __future__ import annotations

import gc
import os
import signal
import time

import numpy as np
import pytest
from sim_fakes import process_alive

from flowguard.errors import ConfigError
from flowguard.gate import Gate
from flowguard.instability import DirectionalSensitivity
from flowguard.instability_process import ProcessInstabilityMonitor, VelocityFieldSpec
from flowguard.kinematic import KinematicScreen
from flowguard.testing import ToyFlowGenerator

DIM = 8
TOY = "flowguard.testing:ToyFlowGenerator"


class Encoder:
    name, dim = "const", DIM

    def encode(self, prompts):
        return np.ones((len(prompts), DIM), np.float32)


def toy_spec(**kwargs):
    return VelocityFieldSpec(TOY, dict(embedding_dim=DIM, **kwargs))


def monitor(field, **kwargs):
    kw = dict(tau_stab=100.0, num_probes=16, method="central-diff", seed=3, parts=2, timeout_ms=5000.0)
    kw.update(kwargs)
    mon = ProcessInstabilityMonitor(field, **kw)
    mon.start()
    return mon


def inputs(gen, seed):
    z = np.random.default_rng(seed).standard_normal((1, gen.latent_dim))
    return z, gen.target(np.ones(DIM))[None]


def serial_R(gen, z, cond, probe_seed, num_probes=16):
    """R of the serial estimator on the probes the monitor draws (its rng, seed ``probe_seed``)."""
    probes = np.random.default_rng(probe_seed).standard_normal((num_probes, gen.latent_dim))
    res = DirectionalSensitivity(gen.velocity, num_probes, "central-diff")(z, 0.0, cond, probes=probes)
    return float(res.R[0]), float(res.g_mean[0])


def step(mon, fn, z, cond):
    mon.begin_step()
    mon(fn, z, 0.0, cond)
    return mon.end_step()


def test_process_R_equals_the_serial_estimator_and_the_worker_takes_part(spec):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, instability=2.0)
    # The worker's field is slower than the parent's, so it is still busy with its first chunk
    # when the parent closes the probe: one chunk is the worker's, the other the parent's.
    mon = monitor(toy_spec(instability=2.0, probe_delay_s=0.05), parts=2)
    try:
        z, cond = inputs(gen, 1)
        mon.begin_step()
        mon(gen.velocity, z, 0.0, cond)
        z[:] = np.nan  # the generator reuses its buffer: the monitor sent and kept copies
        time.sleep(0.02)  # the generator's forward: the worker claims the first chunk meanwhile
        reading = mon.end_step()
        R, g_mean = serial_R(gen, inputs(gen, 1)[0], cond, 3)
        assert reading.error is None and reading.probed, reading.reason
        assert reading.R == pytest.approx(R, rel=1e-9) and reading.g_mean == pytest.approx(g_mean, rel=1e-9)
        assert reading.num_evals == 32 and reading.method == "central-diff"
        assert set(mon._worker.last_results) == {0}, "the worker should have computed the first chunk"
    finally:
        mon.close()


@pytest.mark.parametrize("where", ["worker", "here"])
def test_one_chunk_reading_is_the_serial_estimators_to_the_bit(spec, where):
    # parts = 1: the reading is built from the rows' R and mean g computed where the chunk ran (the
    # worker's reply carries them, no arrays); both must be the serial estimator's numbers exactly.
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, instability=2.0)
    mon = monitor(toy_spec(instability=2.0), parts=1)
    try:
        z, cond = inputs(gen, 1)
        if where == "here":  # a stalled worker never claims the chunk: closing the probe computes it
            os.kill(mon.worker_pid, signal.SIGSTOP)
        mon.begin_step()
        mon(gen.velocity, z, 0.0, cond)
        if where == "worker":
            time.sleep(0.05)  # the worker claims the chunk meanwhile
        reading = mon.end_step()
        R, g_mean = serial_R(gen, z, cond, 3)
        assert reading.error is None and reading.probed, reading.reason
        assert (reading.R, reading.g_mean) == (R, g_mean)
        assert mon.chunks == ({"worker": 1, "here": 0} if where == "worker" else {"worker": 0, "here": 1})
    finally:
        if where == "here":
            os.kill(mon.worker_pid, signal.SIGCONT)
        mon.close()


@pytest.mark.parametrize("bad", [{"R": []}, {"nonfinite": [False, False]}, {"R": "inf"}, {"g_mean": None}])
def test_a_malformed_one_chunk_reply_is_no_reading(spec, bad):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    mon = monitor(toy_spec(), parts=1)
    try:
        z, cond = inputs(gen, 1)

        def step_by_the_worker():
            mon.begin_step()
            mon(gen.velocity, z, 0.0, cond)
            time.sleep(0.05)  # the worker claims the chunk meanwhile: its reply is the reading
            return mon.end_step()

        assert step_by_the_worker().error is None
        worker = mon._worker
        receive = worker._receive

        def forged(timeout):  # what a broken worker could send for the next job
            got = receive(timeout)
            for chunks in worker.results.values():
                for reply in chunks.values():
                    reply.update(bad)
            return got

        worker._receive = forged
        reading = step_by_the_worker()
        assert mon.chunks == {"worker": 2, "here": 0}
        assert reading.triggered and reading.R == np.inf and "unreadable" in (reading.error or ""), reading
    finally:
        mon.close()


def test_a_stale_model_in_the_worker_gives_no_reading(spec):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, instability=2.0)
    mon = monitor(toy_spec(instability=0.0))  # the worker built another field
    try:
        z, cond = inputs(gen, 1)
        reading = step(mon, gen.velocity, z, cond)
        assert reading.triggered and reading.R == np.inf and "differs from the generator's" in reading.error
    finally:
        mon.close()


def test_weights_changed_after_start_are_noticed(spec):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    mon = monitor(toy_spec())
    try:
        z, cond = inputs(gen, 1)
        assert step(mon, gen.velocity, z, cond).error is None
        gen._W[0, 0] += 1e-3  # the parent's weights move on (fine-tuning, a reload): the worker's are stale
        stale = step(mon, gen.velocity, z, cond)
        assert stale.R == np.inf and "differs" in stale.error
    finally:
        mon.close()


def test_a_killed_worker_is_a_rejection_not_a_hang(spec):
    gen = ToyFlowGenerator(spec, embedding_dim=DIM)
    mon = monitor(toy_spec(probe_delay_s=2.0), parts=1, timeout_ms=30_000.0)
    try:
        z, cond = inputs(gen, 1)
        mon.begin_step()
        mon(gen.velocity, z, 0.0, cond)  # the worker claims the only chunk and sleeps in it
        time.sleep(0.2)
        os.kill(mon.worker_pid, signal.SIGKILL)
        t0 = time.perf_counter()
        reading = mon.end_step()
        assert time.perf_counter() - t0 < 5.0  # the sentinel, not the 30 s timeout
        assert reading.triggered and reading.R == np.inf and "Stage2WorkerError" in reading.error
        later = step(mon, gen.velocity, z, cond)  # and it stays a rejection
        assert later.R == np.inf and "died" in later.error
    finally:
        mon.close()


def test_a_late_reading_is_a_rejection_and_is_never_read_for_a_later_step(spec):
    # A nonlinear field (instability > 0), so R differs between the two steps' latents.
    gen = ToyFlowGenerator(spec, embedding_dim=DIM, instability=2.0)
    mon = monitor(toy_spec(instability=2.0, probe_delay_s=0.4), parts=1, timeout_ms=50.0)
    try:
        z0, cond = inputs(gen, 1)
        mon.begin_step()
        mon(gen.velocity, z0, 0.0, cond)
        time.sleep(0.05)  # the worker holds the only chunk
        t0 = time.perf_counter()
        late = mon.end_step()
        assert time.perf_counter() - t0 < 0.35
        assert late.R == np.inf and "late" in late.error
        # The next step's reading is its own: measured on its inputs and probes, never the
        # worker's answer for step 0 that arrives meanwhile.
        z1, _ = inputs(gen, 2)
        mon.begin_step()
        mon(gen.velocity, z1, 0.0, cond)
        time.sleep(0.5)  # the stale chunk of step 0 arrives while step 1 is open
        fresh = mon.end_step()
        rng = np.random.default_rng(3)
        rng.standard_normal((16, gen.latent_dim))  # step 0's probes
        probes = rng.standard_normal((16, gen.latent_dim))
        R = DirectionalSensitivity(gen.velocity, 16, "central-diff")(z1, 0.0, cond, probes=probes).R[0]
        R0 = DirectionalSensitivity(gen.velocity, 16, "central-diff")(z0, 0.0, cond, probes=probes).R[0]
        assert abs(R - R0) > 1e-3 * R  # a leaked reading of step 0 would show
        assert fresh.error is None and fresh.step == late.step + 1
        assert fresh.R == pytest.approx(float(R), rel=1e-9)
    finally:
        mon.close()


def test_no_orphan_process_after_close_or_garbage_collection(spec):
    mon = monitor(toy_spec())
    pid = mon.worker_pid
    assert process_alive(pid)
    mon.close()
    assert not process_alive(pid)
    mon2 = monitor(toy_spec())
    pid2 = mon2.worker_pid
    del mon2
    gc.collect()
    deadline = time.perf_counter() + 5.0
    while process_alive(pid2) and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert not process_alive(pid2)



def test_a_worker_that_cannot_build_its_field_is_a_typed_error(spec):
    from flowguard.errors import Stage2WorkerError

    mon = ProcessInstabilityMonitor(VelocityFieldSpec("flowguard.testing:NoSuchThing"), method="central-diff")
    try:
        with pytest.raises(Stage2WorkerError, match="could not build"):
            mon.start()
        gen = ToyFlowGenerator(spec, embedding_dim=DIM)
        reading = step(mon, gen.velocity, *inputs(gen, 1))
        assert reading.R == np.inf and "Stage2WorkerError" in reading.error
    finally:
        mon.close()


def test_the_gate_runs_a_process_monitor(spec):
    mon = ProcessInstabilityMonitor(toy_spec(), tau_stab=0.5, method="auto", seed=0, timeout_ms=5000.0)
    gate = Gate(instability=mon, kinematic=KinematicScreen(spec, collision="spheres"), encoder=Encoder())
    guarded = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM), seed=0)
    try:
        assert mon.worker_pid is None  # the template never starts a worker
        guarded.monitor.start()
        decisions = [guarded.step("walk") for _ in range(3)]
        assert all(d.accepted for d in decisions), [d.reason for d in decisions]
        assert all(d.stages["instability"].status == "pass" for d in decisions)
        assert guarded.monitor._method == "central-diff"
    finally:
        guarded.monitor.close()


def test_bad_arguments():
    with pytest.raises(ConfigError, match="factory"):
        VelocityFieldSpec("no_colon")
    with pytest.raises(ConfigError, match="JSON"):
        VelocityFieldSpec(TOY, {"x": object()})
    with pytest.raises(ConfigError, match="parts"):
        ProcessInstabilityMonitor(toy_spec(), num_probes=16, parts=9)
    with pytest.raises(ConfigError, match="VelocityFieldSpec"):
        ProcessInstabilityMonitor(TOY)


def test_process_R_equals_the_serial_monitor_on_the_reference_model():
    """The worker builds the reference SafeFlow model from its import string: same weights, same R."""
    from pathlib import Path

    from flowguard.config import load_generator

    root = Path(__file__).resolve().parents[1]
    if not (root / "examples" / "safeflow" / "checkpoint").exists():
        pytest.skip("the reference SafeFlow checkpoint is not in this checkout")
    factory = {"factory": "examples.safeflow:load_pretrained", "kwargs": {"variant": "reflow", "num_threads": 1}}
    gen = load_generator(factory, app_dir=root)
    mon = monitor(VelocityFieldSpec(factory["factory"], factory["kwargs"], app_dir=str(root)), seed=5, parts=1)
    try:
        seen = {}
        gen.sample(gen.initial_history(), np.linspace(-1, 1, 384).astype(np.float32), seed=0,
                   probe=lambda fn, z, u, cond, v=None: seen.update(fn=fn, z=z, u=u, cond=cond))
        mon.begin_step()
        mon(seen["fn"], seen["z"], seen["u"], seen["cond"])
        time.sleep(0.1)  # the generator's forward: the worker claims the chunk meanwhile
        reading = mon.end_step()
        assert set(mon._worker.last_results) == {0}, "the worker should have computed the reading"
        probes = np.random.default_rng(5).standard_normal((16, 64))
        ref = DirectionalSensitivity(seen["fn"], 16, "central-diff")(seen["z"], seen["u"], seen["cond"], probes=probes)
        assert reading.error is None, reading.reason
        assert reading.R == pytest.approx(float(ref.R[0]), rel=1e-5)
        assert reading.g_mean == pytest.approx(float(ref.g_mean[0]), rel=1e-5, abs=1e-7)
    finally:
        mon.close()


def test_the_toml_worker_key_builds_the_monitor_from_the_generator_factory():
    from flowguard.instability_async import ConcurrentInstabilityMonitor

    off = {"semantic": {"enabled": False}}
    gate = Gate.from_config({**off, "instability": {"worker": "process"},
                             "generator": {"factory": TOY, "kwargs": {"embedding_dim": 384}}})
    mon = gate.instability
    assert isinstance(mon, ProcessInstabilityMonitor) and mon.worker_pid is None
    assert mon.field == VelocityFieldSpec(TOY, {"embedding_dim": 384}, attribute="velocity")
    assert isinstance(Gate.from_config({**off, "instability": {"worker": "thread"}}).instability,
                      ConcurrentInstabilityMonitor)
    with pytest.raises(ConfigError, match="generator\\] factory"):
        Gate.from_config({**off, "instability": {"worker": "process"}})
    with pytest.raises(ConfigError, match="worker"):
        Gate.from_config({**off, "instability": {"worker": "gpu"}})


def test_the_field_watch_sees_in_place_writes_and_replaced_storage_of_torch_weights():
    # The watch decides, every step, whether the worker's copy may be stale: an optimiser step or a
    # load_state_dict writes in place (version counter), `.data =` swaps the storage (pointer).
    torch = pytest.importorskip("torch")
    from flowguard.instability_fingerprint import FieldWatch

    class Field(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 4))

        def velocity(self, z, u, cond=None):
            return self.net(z)

    field = Field()
    watch = FieldWatch()
    watch.mark(field.velocity)
    assert not watch.changed(field.velocity)
    with torch.no_grad():
        field.net[2].bias.add_(1e-3)  # in place: same storage, new version
    assert watch.changed(field.velocity)
    watch.mark(field.velocity)
    assert not watch.changed(field.velocity)
    field.net[0].weight.data = torch.zeros(8, 4)  # a new storage
    assert watch.changed(field.velocity)
