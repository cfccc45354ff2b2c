"""Stage 2 in a second process: the probe evaluations beside the generator, without sharing its GIL.

:class:`ProcessInstabilityMonitor` is an :class:`~flowguard.instability.InstabilityMonitor` whose
hook returns at once: at the probe time it sends ``(z, u, cond)`` and the step's M probe directions
(split into ``parts`` chunks) to a persistent worker process, which evaluates chunks with its own
copy of the velocity field while the generator runs its forward and decoder and the Gate runs
Stage 3. Closing the step's probe (:meth:`~InstabilityMonitor.end_step`) evaluates, with the
generator's own field, the chunks the worker has not claimed yet (work sharing through a shared
claim counter) and waits for the rest. R and g-bar are computed over all M probes as in one batch.

**How the worker gets the field.** A process cannot receive the user's model object without
pickle, so the user names how to build it: a :class:`VelocityFieldSpec` (an import string and
JSON kwargs, like ``[generator] factory`` in a gate TOML, plus the attribute of the built object
that is the field, ``"velocity"`` for a :class:`~flowguard.protocols.MotionGenerator`). The worker
calls it once at start. Its copy must compute with the same weights as the generator's: the worker
sends :func:`~flowguard.instability_fingerprint.field_fingerprint` of its field when it is ready,
the parent compares it with the fingerprint of the field the generator hands to the hook (again
whenever those weights are modified or replaced), and a mismatch is a failed reading.

Fail-closed rules: those of the serial monitor, plus

* a reading not complete ``timeout_ms`` after the probe was closed is a failed reading (R = inf);
* every message carries the step id; a chunk of an earlier step is never read for a later one,
  and a new step withdraws the old step's unclaimed chunks;
* a worker that died (or never became ready within ``startup_timeout_s``) makes every later
  reading a failed one naming :class:`~flowguard.errors.Stage2WorkerError`; waiting is always
  bounded (the process's sentinel and ``timeout_ms``), never a hang;
* :meth:`close` (also on garbage collection and at interpreter exit) stops the worker, killing it
  if it does not stop within a second; the worker exits by itself when the parent's end of its
  pipe closes.

Messages are :mod:`flowguard.arraywire` (a JSON header and raw array bytes): nothing is pickled.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import multiprocessing
import multiprocessing.connection
import os
import sys
import time
import weakref
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from . import arraywire
from .child_stop import stop_over_pipe
from .config import call_factory, check_process_factory
from .errors import ConfigError, Stage2WorkerError
from .instability import DirectionalSensitivity, InstabilityMonitor, InstabilityReading
from .instability_async import DeferredProbe, ProbeDraws, _copy, _describe, combine_chunks, reading_of_rows
from .instability_fingerprint import FieldWatch, field_fingerprint

_LOCK_TIMEOUT_S = 1.0


@dataclasses.dataclass(frozen=True)
class VelocityFieldSpec:
    """How a worker process builds its own copy of the velocity field (JSON only: no pickle).

    Attributes:
        factory: ``"package.module:callable"``, resolved like ``[generator] factory``.
        kwargs: JSON-able keyword arguments of the factory.
        attribute: attribute of the factory's result that is ``v(z, u, cond)`` (``"velocity"``
            for a generator); None: the result itself is the field.
        app_dir: directory put on ``sys.path`` in the worker (None: the parent's current directory).
        torch_threads: torch intra-op threads in the worker (None: leave the factory's setting).
    """

    factory: str
    kwargs: Dict[str, Any] = dataclasses.field(default_factory=dict)
    attribute: Optional[str] = "velocity"
    app_dir: Optional[str] = None
    torch_threads: Optional[int] = 1

    def __post_init__(self):
        check_process_factory("VelocityFieldSpec", self.factory, self.kwargs)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    def build(self) -> Callable:
        """The field, built in this process (what the worker runs)."""
        obj = call_factory(self.factory, self.kwargs, self.app_dir)
        if self.torch_threads is not None and "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(int(self.torch_threads))
        fn = obj if self.attribute is None else getattr(obj, self.attribute, None)
        if not callable(fn):
            raise ConfigError(f"{self.factory}(...).{self.attribute} is not a callable velocity field")
        return fn


# -- the worker process ------------------------------------------------------------------


_SLOTS = 2
"""Jobs the worker may hold at once: the step being read and, with the Gate's lookahead, the next one."""


def _claim(claim, lock, job: int, parts: int) -> Optional[int]:
    """The next unclaimed chunk of ``job``, or None (its slot holds another job now, or all claimed).

    ``claim`` holds ``_SLOTS`` pairs (job id, next chunk); job ``j`` lives in slot ``j % _SLOTS``.
    """
    if not lock.acquire(timeout=_LOCK_TIMEOUT_S):
        raise Stage2WorkerError("Stage 2 claim lock not acquired within 1 s (a process died holding it?)")
    try:
        k = 2 * (job % _SLOTS)
        if claim[k] != job or claim[k + 1] >= parts:
            return None
        i = int(claim[k + 1])
        claim[k + 1] = i + 1
        return i
    finally:
        lock.release()


def _close_slots(claim) -> None:
    for k in range(0, 2 * _SLOTS, 2):
        claim[k], claim[k + 1] = -1, 1 << 30


def _worker_main(conn, spec_json: str, claim, lock) -> None:
    """Entry point of the worker process: build the field, then evaluate claimed chunks until stopped."""
    try:
        spec = VelocityFieldSpec(**json.loads(spec_json))
        fn = spec.build()
        conn.send_bytes(arraywire.encode({"kind": "ready", "fingerprint": field_fingerprint(fn), "pid": os.getpid()}))
    except BaseException as exc:  # the parent turns this into Stage2WorkerError
        try:
            conn.send_bytes(arraywire.encode({"kind": "failed", "error": _describe(exc)}))
        finally:
            return
    try:
        _serve(conn, fn, claim, lock)
    except (EOFError, OSError):  # the parent is gone (closed its end while a reply was being sent)
        return


def _serve(conn, fn, claim, lock) -> None:
    """Evaluate claimed chunks of each probe job the parent sends, until it says stop."""
    estimators: Dict[tuple, DirectionalSensitivity] = {}
    while True:
        header, tree = arraywire.decode(conn.recv_bytes())
        if header.get("kind") != "probe":
            return  # "stop", or anything this worker does not know: stop rather than guess
        step, parts = int(header["step"]), int(header["parts"])
        i = _claim(claim, lock, step, parts)
        if i is None:
            conn.send_bytes(arraywire.encode({"kind": "done", "step": step}))
        while i is not None:
            chunk = tree["probes"][i]
            key = (i, chunk.shape[0], header["method"], header["delta"], header["backend"])
            est = estimators.get(key)
            if est is None:
                est = estimators[key] = DirectionalSensitivity(None, chunk.shape[0], header["method"], header["delta"],
                                                               None, None, header["backend"])
            reply: dict = {"kind": "chunk", "step": step, "chunk": i}
            try:
                with _evaluation_mode(header["backend"], header["method"]):
                    res = est._evaluate(fn, tree["z"], tree["u"], tree["cond"], chunk, None)
                reply.update(num_evals=int(res.num_evals), method=res.method)
                if parts == 1:  # the whole reading: its rows' R, as the serial monitor computes them
                    reply.update(_rows(res))
                    payload = None
                else:
                    payload = {"g": np.asarray(res.g, np.float64), "nonfinite": np.asarray(res.nonfinite, bool)}
            except Exception as exc:
                reply["error"] = _describe(exc)
                payload = None
            # The last chunk says the job is done (one message fewer for the parent to read).
            i = _claim(claim, lock, step, parts)
            reply["done"] = i is None
            conn.send_bytes(arraywire.encode(reply, payload))


def _evaluation_mode(backend: str, method: str):
    """torch.inference_mode for a torch field's difference methods in the worker (nothing there ever
    needs autograd: the forwards skip its bookkeeping, ~5 % faster); the autodiff methods set their
    own grad mode, and a numpy field needs none."""
    if backend == "torch" and method in ("forward-diff", "central-diff"):
        import torch

        return torch.inference_mode()
    return contextlib.nullcontext()


def _rows(res) -> dict:
    """Per batch row R, mean g and the non-finite flag of a result that holds all M probes."""
    return {"R": [float(x) for x in res.R], "g_mean": [float(x) for x in res.g_mean],
            "nonfinite": [bool(x) for x in res.nonfinite]}


def _stop_worker(process, conn, claim, lock) -> None:
    """Stop a worker: withdraw its chunks, ask it to stop, then terminate and kill if it lingers."""
    try:
        if lock.acquire(timeout=0.1):
            _close_slots(claim)
            lock.release()
    except Exception:
        pass
    stop_over_pipe(process, conn)


class _Worker:
    """The worker process and its side of the protocol (owned by one monitor)."""

    def __init__(self, spec: VelocityFieldSpec, start_method: str):
        ctx: Any = multiprocessing.get_context(start_method)  # a SpawnContext / ForkServerContext
        self.claim = ctx.RawArray("q", 2 * _SLOTS)
        _close_slots(self.claim)
        self.lock = ctx.Lock()
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=_worker_main, args=(child, spec.to_json(), self.claim, self.lock),
                                   name="flowguard-stage2", daemon=True)
        self.started = time.perf_counter()
        self.process.start()
        child.close()
        self.fingerprint: Optional[str] = None
        self.dead: Optional[str] = None  # why no reading from this worker can count any more
        self.outstanding: set = set()  # jobs sent whose "done" has not arrived yet
        self.results: Dict[int, Dict[int, dict]] = {}  # job -> chunk -> reply, for the jobs still read
        self.last_results: Dict[int, dict] = {}  # chunk -> reply of the job read last (tests, bench)
        self._finalizer = weakref.finalize(self, _stop_worker, self.process, self.conn, self.claim, self.lock)

    def age_s(self) -> float:
        return time.perf_counter() - self.started

    @property
    def pid(self) -> Optional[int]:
        return self.process.pid

    def close(self) -> None:
        self._finalizer()

    def _fail(self, why: str) -> str:
        if self.dead is None:
            self.dead = why
        return self.dead

    def _receive(self, timeout: Optional[float]) -> bool:
        """Read one message (waiting at most ``timeout`` s); False when none came. Marks a dead worker."""
        if self.dead is not None:
            return False
        try:
            # A reply already there (the usual case with the lookahead) is read without building a
            # selector over the pipe and the process sentinel (~20 us on the caller's critical path).
            ready = [self.conn] if self.conn.poll(0) else \
                multiprocessing.connection.wait([self.conn, self.process.sentinel], timeout)
            if self.conn in ready:
                header, tree = arraywire.decode(self.conn.recv_bytes())
            elif ready:
                self._fail(f"Stage2WorkerError: the Stage 2 worker process died (exit code {self.process.exitcode})")
                return False
            else:
                return False
        except (EOFError, OSError) as exc:
            self._fail(f"Stage2WorkerError: the Stage 2 worker process died (its pipe broke: {type(exc).__name__}; "
                       f"exit code {self.process.exitcode})")
            return False
        except Exception as exc:
            self._fail(f"Stage2WorkerError: unreadable message from the worker ({_describe(exc)})")
            return False
        kind = header.get("kind")
        if kind == "ready":
            self.fingerprint = str(header["fingerprint"])
        elif kind == "failed":
            self._fail(f"Stage2WorkerError: the worker could not build the velocity field: {header.get('error')}")
        elif kind == "done":
            self.outstanding.discard(header.get("step"))
        elif kind == "chunk":
            chunks = self.results.get(header.get("step"))
            if chunks is not None:  # a withdrawn job's chunk is never read
                chunks[int(header["chunk"])] = dict(header, **(tree or {}))
            if header.get("done"):
                self.outstanding.discard(header.get("step"))
        return True

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.perf_counter() + timeout_s
        while self.fingerprint is None and self.dead is None:
            left = deadline - time.perf_counter()
            if left <= 0:
                self._fail(f"Stage2WorkerError: the worker was not ready within {timeout_s:g} s")
                break
            self._receive(left)
        if self.dead is not None:
            raise Stage2WorkerError(self.dead.removeprefix("Stage2WorkerError: "))

    def drain(self) -> None:
        """Read every message already there (never blocks)."""
        while self._receive(0.0):
            pass

    def has_room(self, job: int) -> bool:
        """Whether ``job`` can be sent now: fewer than ``_SLOTS`` jobs unfinished, none of them
        withdrawn (a job queued behind an abandoned one would be late) and its slot free."""
        return (len(self.outstanding) < _SLOTS and all(j in self.results for j in self.outstanding)
                and not any(j % _SLOTS == job % _SLOTS for j in self.outstanding))

    def submit(self, job: int, parts: int, header: dict, tree: dict) -> None:
        """Open ``job``'s chunks for claiming and send the worker its inputs."""
        if not self.lock.acquire(timeout=_LOCK_TIMEOUT_S):
            raise Stage2WorkerError("Stage 2 claim lock not acquired within 1 s")
        try:
            k = 2 * (job % _SLOTS)
            self.claim[k], self.claim[k + 1] = job, 0
        finally:
            self.lock.release()
        self.results[job] = {}
        self.outstanding.add(job)
        try:
            self.conn.send_bytes(arraywire.encode(dict(header, kind="probe", step=job, parts=parts), tree))
        except (OSError, ValueError) as exc:
            self._fail(f"Stage2WorkerError: the Stage 2 worker process died (cannot send to it: "
                       f"{type(exc).__name__}; exit code {self.process.exitcode})")
            raise Stage2WorkerError(self.dead) from None

    def withdraw(self, job: int) -> Dict[int, dict]:
        """No more chunks of ``job`` may be claimed or read (its reading closed, or the step dropped).

        Returns the chunk replies that had arrived for it."""
        if self.lock.acquire(timeout=_LOCK_TIMEOUT_S):
            k = 2 * (job % _SLOTS)
            if self.claim[k] == job:
                self.claim[k], self.claim[k + 1] = -1, 1 << 30
            self.lock.release()
        return self.results.pop(job, {})


class _Job:
    """One step's measurement: the inputs kept for the chunks evaluated here, and what was claimed."""

    def __init__(self, fn, z, u, uval, cond, probes: List[np.ndarray], t0: float, token: int, remote: bool,
                 job_id: int):
        self.fn, self.z, self.u, self.uval, self.cond = fn, z, u, uval, cond
        self.probes, self.t0, self.token, self.remote, self.job_id = probes, t0, token, remote, job_id
        self.eps: Optional[np.ndarray] = None  # the (M, *latent) draw, given back if the step is dropped


class ProcessInstabilityMonitor(InstabilityMonitor):
    """An :class:`InstabilityMonitor` that evaluates the probes in a worker process.

    Args:
        field: how the worker builds its copy of the velocity field (:class:`VelocityFieldSpec`).
        tau_stab, probe_time, num_probes, method, seed, delta, history_size: as for
            :class:`InstabilityMonitor` (``dtype`` is not supported: the worker computes in z's
            dtype). ``method="auto"`` is resolved on the first probed call, measured here and
            synchronously (like :meth:`warm_up`), then fixed.
        parts: chunks the M probes are split into (>= 1, each of >= 2 probes); the worker claims
            them from the first, closing the probe evaluates the unclaimed ones here. 1 (the
            default) suits a small field whose call has a large fixed cost (the reference model:
            ~3 ms for 1 row, ~10 ms for 32) and a generator that probes before its forward.
        timeout_ms: longest wait when the probe is closed for the worker's chunks, ms.
        startup_timeout_s: longest wait for the worker to build its field, s.
        start_method: ``"spawn"`` or ``"forkserver"`` (never ``"fork"``: torch's threads).

    The worker starts at the first probed call (the Gate's warm-up), so a template monitor
    handed to :class:`~flowguard.Gate` never starts one; each :meth:`fresh` copy has its own.
    """

    def __init__(self, field: VelocityFieldSpec, tau_stab: float = 5.0, probe_time: float = 0.0,
                 num_probes: int = 16, method: str = "auto", seed: Optional[int] = None, *, parts: int = 1,
                 timeout_ms: float = 1000.0, startup_timeout_s: float = 120.0, start_method: str = "spawn",
                 **kwargs):
        if not isinstance(field, VelocityFieldSpec):
            raise ConfigError(f"field must be a VelocityFieldSpec; got {type(field).__name__}")
        if isinstance(parts, bool) or not isinstance(parts, int) or not 1 <= parts <= num_probes // 2:
            raise ConfigError(f"parts must be an int in [1, num_probes // 2] (each chunk needs >= 2 probes); got {parts!r}")
        for name, value in (("timeout_ms", timeout_ms), ("startup_timeout_s", startup_timeout_s)):
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number; got {value!r}")
        if start_method not in ("spawn", "forkserver"):
            raise ConfigError(f"start_method must be 'spawn' or 'forkserver'; got {start_method!r}")
        if kwargs.get("dtype") is not None:
            raise ConfigError("ProcessInstabilityMonitor computes in z's dtype; dtype must be None")
        if kwargs.pop("velocity_fn", None) is not None:
            raise ConfigError("ProcessInstabilityMonitor takes the field as a VelocityFieldSpec, not a velocity_fn")
        self.field = field
        self.parts = int(parts)
        self.timeout_ms = float(timeout_ms)
        self.startup_timeout_s = float(startup_timeout_s)
        self.start_method = start_method
        self._method: Optional[str] = None if method == "auto" else method
        self._probe_draws = ProbeDraws(seed)
        self._worker: Optional[_Worker] = None
        self._watch = FieldWatch()
        self._field_ok: Optional[str] = None  # None: not verified for the watched field; "" ok; else why not
        self._local: Dict[tuple, DirectionalSensitivity] = {}
        self._jobs = 0  # job ids of the worker protocol: unique, unlike step tokens (a dropped step's is reused)
        self.chunks = {"worker": 0, "here": 0}  # chunks evaluated by the worker / in this process (bench)
        self._extra = dict(field=field, parts=parts, timeout_ms=timeout_ms, startup_timeout_s=startup_timeout_s,
                           start_method=start_method)
        super().__init__(None, tau_stab, probe_time, num_probes, method, seed, **kwargs)
        self._settings.pop("velocity_fn", None)

    def fresh(self) -> "ProcessInstabilityMonitor":
        """A new monitor with the same settings, no state and its own worker (started on first use)."""
        return ProcessInstabilityMonitor(**self._settings, **self._extra)

    @property
    def worker_pid(self) -> Optional[int]:
        """The worker process's id, or None before it started."""
        return None if self._worker is None else self._worker.pid

    def start(self) -> None:
        """Start the worker (if not yet) and wait until its field is built.

        Raises:
            Stage2WorkerError: the worker died, could not build the field, or was not ready in time.
        """
        if self._worker is None:
            self._worker = _Worker(self.field, self.start_method)
        self._worker.wait_ready(self.startup_timeout_s)

    def close(self) -> None:
        """Stop the worker process (bounded: killed if it does not stop within a second)."""
        if self._worker is not None:
            self._worker.close()

    def _new_probe(self, token: int) -> DeferredProbe:
        return DeferredProbe(self, token)

    supports_lookahead = True

    def _abandon(self, job: "_Job") -> None:
        if job.remote and self._worker is not None:
            self._worker.withdraw(job.job_id)  # its late chunks are never read; "done" still frees the slot
        self._probe_draws.give_back(job.eps)

    def warm_up(self, z: Any, u: Any, cond: Any = None, v: Any = None, velocity_fn: Optional[Callable] = None) -> str:
        method = super().warm_up(z, u, cond, v, velocity_fn)
        self._method = method
        return method

    # -- internals ------------------------------------------------------------------------
    def _measure(self, fn, z, u, uval, cond, v, token):
        """At the probe time: hand the step to the worker and return at once (the job)."""
        if self._method is None or fn is None:
            reading = super()._measure(fn, z, u, uval, cond, v, token)
            if self.sensitivity.calibration_ is not None:
                self._method = self.sensitivity.calibration_.method
            if self._worker is None and fn is not None:
                self._worker = _Worker(self.field, self.start_method)  # builds while the session warms up
            return reading
        t0 = time.perf_counter()
        try:
            why, remote = self._worker_state(fn, self._jobs + 1)
            if why:
                return self._failed(uval, why, 1e3 * (time.perf_counter() - t0), token)
            latent = tuple(z.shape[1:])
            eps = self._probe_draws.draw((self.num_probes,) + latent)
            probes = [eps] if self.parts == 1 else \
                [np.ascontiguousarray(c) for c in np.array_split(eps, self.parts)]
            self._jobs += 1
            job = _Job(fn, _copy(z), _copy(u), uval, _copy(cond), probes, t0, token, remote, self._jobs)
            job.eps = eps
            if remote:
                s = self.sensitivity
                self._worker.submit(job.job_id, self.parts,
                                    {"method": self._method, "delta": s.delta, "backend": s.backend},
                                    {"z": job.z, "u": job.u, "cond": job.cond, "probes": probes})
        except Exception as exc:  # a hook never raises into the generator
            return self._failed(uval, _describe(exc), 1e3 * (time.perf_counter() - t0), token)
        return job

    def _worker_state(self, fn, job: int) -> Tuple[str, bool]:
        """(why the step must fail, or ""; whether the worker takes part in this step).

        While the worker is still building its field, or holds as many jobs as it has slots,
        the step is measured here (with the generator's field: the serial monitor's reading).
        """
        if self._worker is None:
            self._worker = _Worker(self.field, self.start_method)
        worker = self._worker
        if worker.fingerprint is None or not worker.has_room(job):
            worker.drain()  # news of a finished job or of the field built (a dead worker shows at the next read)
        if worker.fingerprint is None and worker.dead is None and worker.age_s() > self.startup_timeout_s:
            worker._fail(f"Stage2WorkerError: the worker was not ready within {self.startup_timeout_s:g} s")
        if worker.dead is not None:
            return worker.dead, False
        if worker.fingerprint is None:
            return "", False
        if self._field_ok is None or self._watch.changed(fn):
            self._watch.mark(fn)
            mine = field_fingerprint(fn)
            self._field_ok = "" if mine == worker.fingerprint else (
                f"Stage2WorkerError: the worker's velocity field differs from the generator's (weights checksum "
                f"{worker.fingerprint} != {mine}); a stale model must not give readings")
        return self._field_ok, not self._field_ok and worker.has_room(job)

    def _local_estimator(self, i: int, m: int) -> DirectionalSensitivity:
        key = (i, m, self._method)
        est = self._local.get(key)
        if est is None:
            s = self.sensitivity
            est = self._local[key] = DirectionalSensitivity(None, m, self._method, s.delta, None, None, s.backend)
        return est

    def _evaluate_here(self, job: _Job, k: int) -> dict:
        res = self._local_estimator(k, job.probes[k].shape[0])._evaluate(job.fn, job.z, job.u, job.cond,
                                                                         job.probes[k], None)
        out = {"num_evals": res.num_evals, "method": res.method}
        out.update(_rows(res) if self.parts == 1 else {"g": res.g, "nonfinite": res.nonfinite})
        return out

    def _collect(self, job: _Job) -> InstabilityReading:
        started = time.perf_counter()
        worker = self._worker
        results: Dict[int, dict] = {}
        try:
            if job.remote:  # take here every chunk the worker has not claimed, then wait for the ones it has
                while (k := _claim(worker.claim, worker.lock, job.job_id, self.parts)) is not None:
                    results[k] = self._evaluate_here(job, k)
            else:
                for k in range(self.parts):
                    results[k] = self._evaluate_here(job, k)
        except Exception as exc:
            if job.remote:
                worker.withdraw(job.job_id)
            return self._failed(job.uval, _describe(exc), 1e3 * (time.perf_counter() - job.t0), job.token)
        remote: Dict[int, dict] = {}
        if job.remote:
            deadline = started + self.timeout_ms / 1e3
            arrived = worker.results.get(job.job_id, {})
            while len(results) + len(arrived) < self.parts and worker.dead is None:
                left = deadline - time.perf_counter()
                if left <= 0:
                    break
                worker._receive(left)
            remote = worker.withdraw(job.job_id)
            worker.last_results = remote
            results.update({k: r for k, r in remote.items() if k not in results})
            if len(results) < self.parts:
                latency = 1e3 * (time.perf_counter() - job.t0)
                if worker.dead is not None:
                    return self._failed(job.uval, worker.dead, latency, job.token)
                return self._failed(job.uval, f"Stage 2 reading late: the worker's chunks not complete "
                                    f"{self.timeout_ms:.1f} ms after the generator returned", latency, job.token)
        latency = 1e3 * (time.perf_counter() - job.t0)
        ordered = [results[k] for k in range(self.parts)]
        mine = len(results) - len(remote)
        self.chunks["here"] += mine
        self.chunks["worker"] += self.parts - mine
        for r in ordered:
            if r.get("error"):
                return self._failed(job.uval, str(r["error"]), latency, job.token)
        num_evals = int(sum(int(r["num_evals"]) for r in ordered))
        try:
            if self.parts == 1:  # one chunk: the rows' R as computed where it ran (no arrays to combine)
                r = ordered[0]
                return reading_of_rows(self.tau_stab, r["R"], r["g_mean"], r["nonfinite"], num_evals, r["method"],
                                       job.uval, latency, job.token)
            return combine_chunks(self.tau_stab, [np.asarray(r["g"], np.float64) for r in ordered],
                                  [np.asarray(r["nonfinite"], bool) for r in ordered], num_evals,
                                  ordered[0]["method"], job.uval, latency, job.token)
        except Exception as exc:  # a malformed reply (missing rows, wrong types) is no reading
            return self._failed(job.uval, f"Stage 2 reading unreadable: {_describe(exc)}", latency, job.token)
