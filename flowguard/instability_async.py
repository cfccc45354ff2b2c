"""Stage 2 off the generator's critical path: the probe evaluations on a second core.

:class:`ConcurrentInstabilityMonitor` is an :class:`~flowguard.instability.InstabilityMonitor`
whose hook returns at once: at the probe time it copies ``(z, u, cond, v)``, splits the M
probe directions into ``parts`` chunks and hands them to a worker thread. The generator
goes on (the Euler update, decoding, its features) meanwhile; closing the step's probe
(:meth:`~InstabilityMonitor.end_step`) then evaluates the chunks the worker has not
started on the calling thread (work sharing) and waits for the rest. torch releases the GIL inside its ops, so
on two cores the probe batch and the rest of the step really run side by side (with one
torch intra-op thread per Python thread: ``torch.set_num_threads`` is process-wide). Each chunk
has its own :class:`~flowguard.instability.DirectionalSensitivity` (own buffers, own
condition cache), and R, g-bar are computed over all M probes exactly as in one batch
(``g_m`` of one probe does not depend on the others).

Every fail-closed rule of the serial monitor holds, plus one: a reading that is not
complete ``timeout_ms`` after the probe was closed is a failed reading (R = inf, ``error``
set), which the Gate rejects. A reading never leaks into a later step: it belongs to its
step's probe (:class:`~flowguard.instability.StepProbe`), and a probe closed while its
generator is still running abandons the job.

It plugs into the Gate as it is (``Gate(instability=ConcurrentInstabilityMonitor(...))``):
the Gate closes each step's probe right after ``generator.sample`` returns, and closing a
probe whose measurement is running is where the chunks are shared and waited for.
"""

from __future__ import annotations

import concurrent.futures
import math
import sys
import threading
import time
from typing import Any, Callable, List, Optional

import numpy as np

from .errors import ConfigError
from .instability import DirectionalSensitivity, InstabilityMonitor, InstabilityReading, StepProbe



def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:200]


def _set_torch_threads(n: Optional[int]) -> None:
    torch = sys.modules.get("torch")  # a numpy field never pays for importing torch
    if n is not None and torch is not None:
        torch.set_num_threads(int(n))


def _copy(x: Any) -> Any:
    """A private copy of the array leaves of ``x`` (the generator may reuse its buffers)."""
    if x is None or isinstance(x, (int, float, str)):
        return x
    if hasattr(x, "detach") and hasattr(x, "clone"):
        return x.detach().clone()
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, dict):
        return type(x)((k, _copy(v)) for k, v in x.items())
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(_copy(v) for v in x))
    if isinstance(x, (list, tuple)):
        return type(x)(_copy(v) for v in x)
    return x


class _Job:
    """The chunks of one measurement, shared by the worker and the caller."""

    def __init__(self, fn, z, u, uval, cond, v, probes: List[np.ndarray], parts: List[DirectionalSensitivity], t0: float,
                 token: int, eps: Optional[np.ndarray] = None):
        self.fn, self.z, self.u, self.uval, self.cond, self.v, self.token = fn, z, u, uval, cond, v, token
        self.probes, self.parts, self.t0, self.eps = probes, parts, t0, eps
        self.results: list = [None] * len(probes)
        self.errors: list = [None] * len(probes)
        self._next = 0
        self._finished = 0
        self._lock = threading.Lock()
        self.done = threading.Event()  # every chunk has a result or an error
        self.abandoned = False

    def drain(self) -> None:
        """Evaluate chunks until none is left to start."""
        while not self.abandoned:
            with self._lock:
                i = self._next
                if i >= len(self.probes):
                    return
                self._next += 1
            try:
                self.results[i] = self.parts[i]._evaluate(self.fn, self.z, self.u, self.cond, self.probes[i], self.v)
            except Exception as exc:  # becomes a failed reading in end_step
                self.errors[i] = exc
            with self._lock:
                self._finished += 1
                if self._finished == len(self.probes):
                    self.done.set()


class ProbeDraws:
    """The probe directions of successive measurements, from one seeded generator.

    A dropped (lookahead) step gives its draw back, and the next measurement takes it again,
    so a session's readings are the same whether or not steps were begun and dropped.
    """

    def __init__(self, seed: Optional[int]):
        self._rng = np.random.default_rng(seed)
        self._last: Optional[np.ndarray] = None
        self._returned: Optional[np.ndarray] = None

    def draw(self, shape: tuple) -> np.ndarray:
        """(M, *latent) float64 standard normal directions (normalised by the estimator)."""
        back, self._returned = self._returned, None
        eps = back if back is not None and back.shape == tuple(shape) else \
            self._rng.standard_normal(shape).astype(np.float64)
        self._last = eps
        return eps

    def give_back(self, eps: Optional[np.ndarray]) -> None:
        """Return the latest draw (a dropped step's); an older one is not returned."""
        if eps is not None and eps is self._last:
            self._returned = eps


class DeferredProbe(StepProbe):
    """A step's probe whose reading may still be computing when it is closed: until then it holds
    the monitor's job (anything but an :class:`InstabilityReading`), and closing it waits for
    ``monitor._collect(job)``. Shared by the thread and the process monitors."""

    def close(self) -> InstabilityReading:
        with self._lock:
            pending = self._reading
            job = pending if pending is not None and not isinstance(pending, InstabilityReading) else None
        if job is not None:
            reading = self._monitor._collect(job)
            with self._lock:
                if self._reading is job:
                    self._reading = reading
        return super().close()

    def abandon(self) -> None:
        with self._lock:
            pending = self._reading
        super().abandon()
        if pending is not None and not isinstance(pending, InstabilityReading):
            self._monitor._abandon(pending)


class ConcurrentInstabilityMonitor(InstabilityMonitor):
    """An :class:`InstabilityMonitor` that measures R concurrently with the rest of the step.

    Args:
        tau_stab, probe_time, num_probes, method, seed, delta, dtype, history_size: as for
            :class:`InstabilityMonitor`. ``method="auto"`` is resolved on the first probed
            call (measured synchronously, like :meth:`warm_up`), then fixed.
        parts: chunks the M probes are split into (>= 1; 2 suits two cores).
        worker_threads: torch intra-op threads to set from the worker thread (None: leave torch's
            setting alone). In torch 2.13's CPU build the setting is process-wide, so two
            Python threads on two cores want ``torch.set_num_threads(1)`` for the whole process.
        timeout_ms: longest wait when the probe is closed for the reading, ms (None: no limit).
    """

    def __init__(self, velocity_fn: Optional[Callable] = None, tau_stab: float = 5.0, probe_time: float = 0.0,
                 num_probes: int = 16, method: str = "auto", seed: Optional[int] = None, *, parts: int = 2,
                 worker_threads: Optional[int] = None, timeout_ms: Optional[float] = None, **kwargs):
        if isinstance(parts, bool) or not isinstance(parts, int) or not 1 <= parts <= num_probes // 2:
            raise ConfigError(f"parts must be an int in [1, num_probes // 2] (each chunk needs >= 2 probes); got {parts!r}")
        if timeout_ms is not None and not (isinstance(timeout_ms, (int, float)) and math.isfinite(timeout_ms) and timeout_ms > 0):
            raise ConfigError(f"timeout_ms must be a positive number or None; got {timeout_ms!r}")
        self.parts = int(parts)
        self.timeout_ms = None if timeout_ms is None else float(timeout_ms)
        self._method: Optional[str] = None if method == "auto" else method
        self._probe_draws = ProbeDraws(seed)
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="flowguard-stage2", initializer=_set_torch_threads,
            initargs=(worker_threads,))
        self._extra = dict(parts=parts, worker_threads=worker_threads, timeout_ms=timeout_ms)
        super().__init__(velocity_fn, tau_stab, probe_time, num_probes, method, seed, **kwargs)

    def fresh(self) -> "ConcurrentInstabilityMonitor":
        """A new monitor with the same settings and no state (each ``Gate.wrap()`` takes one)."""
        return ConcurrentInstabilityMonitor(**self._settings, **self._extra)

    supports_lookahead = True

    def _new_probe(self, token: int) -> StepProbe:
        return DeferredProbe(self, token)

    def _abandon(self, job: "_Job") -> None:
        job.abandoned = True  # the worker stops after the chunk it is on
        self._probe_draws.give_back(job.eps)

    def warm_up(self, z: Any, u: Any, cond: Any = None, v: Any = None, velocity_fn: Optional[Callable] = None) -> str:
        method = super().warm_up(z, u, cond, v, velocity_fn)
        self._method = method
        return method

    def close(self) -> None:
        """Stop the worker thread."""
        self._pool.shutdown(wait=False, cancel_futures=True)

    # -- internals ------------------------------------------------------------------------
    def _measure(self, fn, z, u, uval, cond, v, token):
        """Called by the step's probe at the probe time: start the measurement and return at once.

        Returns the running job, which the probe's ``close`` turns into the reading (the first
        call under ``method="auto"`` measures here, which calibrates, and returns the reading).
        """
        fn = fn if fn is not None else self.velocity_fn
        if self._method is None or fn is None:
            reading = super()._measure(fn, z, u, uval, cond, v, token)
            if self.sensitivity.calibration_ is not None:
                self._method = self.sensitivity.calibration_.method
            return reading
        t0 = time.perf_counter()
        try:
            eps = self._probe_draws.draw((self.num_probes,) + tuple(z.shape[1:]))
            job = _Job(fn, _copy(z), _copy(u), uval, _copy(cond), _copy(v), [np.asarray(c) for c in np.array_split(
                eps, self.parts)], self._chunk_estimators(), t0, token, eps)
            self._pool.submit(job.drain)  # the worker may find nothing left: close() shares the chunks
        except Exception as exc:  # a hook never raises into the generator
            return self._failed(uval, _describe(exc), 1e3 * (time.perf_counter() - t0), token)
        return job

    def _chunk_estimators(self) -> List[DirectionalSensitivity]:
        # New ones per job: an abandoned job's chunk may still run, and estimators keep caches.
        s = self.sensitivity
        return [DirectionalSensitivity(None, max(2, self.num_probes // self.parts), self._method, s.delta, s.dtype,
                                       None, s.backend) for _ in range(self.parts)]

    def _collect(self, job: _Job) -> InstabilityReading:
        started = time.perf_counter()
        job.drain()  # the calling thread takes the chunks the worker has not started
        timeout = None if self.timeout_ms is None else max(0.0, self.timeout_ms / 1e3 - (time.perf_counter() - started))
        complete = job.done.wait(timeout)
        latency = 1e3 * (time.perf_counter() - job.t0)
        # Late is late, whichever thread computed the chunks: the Gate must not wait for Stage 2.
        if not complete or (self.timeout_ms is not None and 1e3 * (time.perf_counter() - started) > self.timeout_ms):
            job.abandoned = True
            return self._failed(job.uval, f"Stage 2 reading late: not complete {self.timeout_ms:.1f} ms after the "
                                "generator returned", latency, job.token)
        for err in job.errors:
            if err is not None:
                return self._failed(job.uval, _describe(err), latency, job.token)
        if any(r is None for r in job.results):
            return self._failed(job.uval, "Stage 2 reading incomplete: a probe chunk did not run", latency, job.token)
        return combine_chunks(self.tau_stab, [r.g for r in job.results], [r.nonfinite for r in job.results],
                              int(sum(r.num_evals for r in job.results)), job.results[0].method, job.uval, latency,
                              job.token)


def combine_chunks(tau_stab: float, gs: List[np.ndarray], nonfinites: List[np.ndarray], num_evals: int,
                   method: Optional[str], uval: float, latency_ms: float, token: int) -> InstabilityReading:
    """The reading of one step from its probe chunks, exactly as from one batch of all M probes.

    Args:
        gs: per chunk, the (B, m_c) float64 sensitivities ``g`` of its probes (``g_m`` of one probe
            does not depend on the others, so the chunks concatenate to the (B, M) of one batch).
        nonfinites: per chunk, the (B,) bool rows with a non-finite latent, velocity or evaluation.
        num_evals: velocity evaluations per batch row, all chunks.
    """
    g = np.concatenate(gs, axis=1)  # (B, M)
    nonfinite = np.any(nonfinites, axis=0)
    with np.errstate(invalid="ignore"):
        R = np.sqrt(np.mean((g - g.mean(axis=1, keepdims=True)) ** 2, axis=1))
    return reading_of_rows(tau_stab, R.tolist(), g.mean(axis=1).tolist(), nonfinite.tolist(), num_evals, method,
                           uval, latency_ms, token)


def reading_of_rows(tau_stab: float, R: List[float], g_mean: List[float], nonfinite: List[bool], num_evals: int,
                    method: Optional[str], uval: float, latency_ms: float, token: int) -> InstabilityReading:
    """The reading of one step from its per-row R, mean g and non-finite flags (B rows): the row
    with the largest R decides; a non-finite row, or an R that is NaN or inf, is R = inf."""
    if not len(R) == len(g_mean) == len(nonfinite) or not len(R):
        raise ValueError(f"a reading needs as many R, g_mean and non-finite flags as rows (>= 1); got "
                         f"{len(R)}, {len(g_mean)}, {len(nonfinite)}")
    rows = [float("inf") if bad or not r < float("inf") else float(r) for r, bad in zip(R, nonfinite)]
    i = max(range(len(rows)), key=rows.__getitem__)
    Ri = rows[i]
    bad = any(bool(b) for b in nonfinite)
    triggered = bad or not Ri <= tau_stab
    if bad:
        reason = "non-finite latent or velocity: R = inf"
    elif triggered:
        reason = f"R {Ri:.4g} > tau_stab {tau_stab:.4g}"
    else:
        reason = f"R {Ri:.4g} <= tau_stab {tau_stab:.4g}"
    return InstabilityReading(Ri, float(g_mean[i]), uval, True, bad, triggered, None, reason, latency_ms,
                              method, num_evals, token)
