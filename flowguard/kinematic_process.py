"""Stage 3 in a second process: the kinematic screen of a segment beside the next generation.

With the session's lookahead (:class:`~flowguard.session.GuardedGenerator`), step t's verdict is
taken only after step t + 1 has been generated. :class:`KinematicWorker` uses that time: when the
generator returns step t's segment, the session sends it (with the executed frames before it and
the braking stop from its end, both screens of Stage 3) to a worker process holding its own copy
of the kinematic screen, and begins step t + 1 at once; the verdict is collected when step t is
finished. The generator's core then only builds the stop and hands the job over (measured on the
reference G1 generator: 0.3-0.6 ms of the caller's CPU saved per step, docs/sim.md); it pays where a
core is free for the worker.

**Stage 3 always runs.** The worker only moves where it runs. Whenever its answer is not there in
time (not started yet, late, dead, busy, or its screen differs from the Gate's), the session
screens the segment itself, exactly as without a worker, so a worker can cost latency but never
a wrong verdict: the worker computes with the same function (:func:`~flowguard.stages.kinematic_results_with_stop`)
on the same numbers, and its screen must have the Gate's screen's fingerprint
(:func:`screen_fingerprint`: the robot's limits, the URDF, the collision model, the checks).

**How the worker gets its screen.** A process cannot receive the screen object without pickle, so
the user names how to build it: a :class:`ScreenSpec` (the ``[kinematic]`` settings of a gate
TOML). Messages are :mod:`flowguard.arraywire` (a JSON header and raw array bytes).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import multiprocessing.connection
import os
import time
import weakref
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from . import arraywire
from .child_stop import stop_over_pipe
from .errors import ConfigError, Stage3WorkerError
from .protocols import Segment, StageResult

_IN_FLIGHT = 2
"""Jobs a worker holds at once: the lookahead keeps at most this step's and the next one's."""

_LATE_IN_A_ROW = 3
"""Late verdicts in a row after which a worker is given up (each one costs a step ``timeout_ms``)."""


@dataclasses.dataclass(frozen=True)
class ScreenSpec:
    """How a worker process builds its kinematic screen (the ``[kinematic]`` settings of a gate TOML).

    Attributes:
        robot: ``"g1"`` (the shipped Unitree G1) or the path of a URDF.
        limits_dir: folder of the G1 limit files (None: the shipped ones).
        checks: the enabled checks (:class:`~flowguard.KinematicScreen`).
        collision: ``"spheres"`` or ``"convex"``.
        margin: collision clearance, m (None: the model's default).
    """

    robot: str = "g1"
    limits_dir: Optional[str] = None
    checks: Tuple[str, ...] = ()
    collision: str = "spheres"
    margin: Optional[float] = None

    def __post_init__(self):
        object.__setattr__(self, "checks", tuple(self.checks))
        if not isinstance(self.robot, str) or not self.robot:
            raise ConfigError(f"ScreenSpec.robot must be 'g1' or a URDF path; got {self.robot!r}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    def build(self):
        """The :class:`~flowguard.KinematicScreen` these settings describe."""
        from .kinematic import KinematicScreen
        from .robot import RobotSpec

        spec = RobotSpec.g1(limits_dir=self.limits_dir) if self.robot == "g1" else RobotSpec.from_urdf(self.robot)
        kwargs: Dict[str, Any] = dict(collision=self.collision, margin=self.margin)
        if self.checks:
            kwargs["checks"] = self.checks
        return KinematicScreen(spec, **kwargs)


def screen_fingerprint(screen) -> str:
    """Hex blake2b of what a kinematic screen's verdicts depend on.

    Its class, checks, collision model and margin; the robot's joint names and every limit
    array; the sphere model (radii, pairs, offsets, margin) when it has one; and the bytes of
    the URDF its kinematics are loaded from (the convex model's meshes are read from the paths the
    URDF names, on the same machine). Two screens with one fingerprint give the same verdict on the
    same frames.
    """
    h = hashlib.blake2b(digest_size=16)
    kind = type(screen)
    h.update(f"{kind.__module__}.{kind.__qualname__}".encode())
    h.update(repr((tuple(getattr(screen, "checks", ())), getattr(screen, "collision", None),
                   getattr(screen, "margin", None))).encode())
    spec = screen.spec
    h.update(repr(tuple(spec.joint_names)).encode())
    for name in ("q_min", "q_max", "v_max", "a_max", "effort_max", "nominal_q", "nominal_root_pos",
                 "nominal_root_quat_wxyz"):
        h.update(name.encode())
        h.update(np.ascontiguousarray(np.asarray(getattr(spec, name), np.float64)).tobytes())
    spheres = getattr(spec, "spheres", None)
    if spheres is not None:
        for name, value in sorted(vars(spheres).items()):
            h.update(name.encode())
            if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
                h.update(np.ascontiguousarray(value).tobytes())
            else:
                h.update(repr(value).encode())
    h.update(repr(sorted(getattr(spec, "allowed_pairs", ()))).encode())
    urdf = Path(spec.urdf_path)
    h.update(urdf.read_bytes() if urdf.is_file() else f"missing:{urdf}".encode())
    return h.hexdigest()


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:200]


def _segment_tree(segment: Segment) -> dict:
    return {"q": segment.joint_pos, "root": segment.root_pos, "quat": segment.root_quat_wxyz}


def _segment(tree: dict, fps: float) -> Segment:
    return Segment(tree["q"], tree["root"], tree["quat"], fps)


def _worker_main(conn, spec_json: str) -> None:
    """Entry point of the worker process: build the screen, then screen each job until stopped."""
    from .stages import kinematic_results_with_stop

    try:
        screen = ScreenSpec(**json.loads(spec_json)).build()
        conn.send_bytes(arraywire.encode({"kind": "ready", "fingerprint": screen_fingerprint(screen),
                                          "pid": os.getpid()}))
    except BaseException as exc:  # the parent marks the worker dead and screens itself
        try:
            conn.send_bytes(arraywire.encode({"kind": "failed", "error": _describe(exc)}))
        finally:
            return
    while True:
        try:
            header, tree = arraywire.decode(conn.recv_bytes())
        except (EOFError, OSError):  # the parent is gone
            return
        if header.get("kind") != "screen":
            return  # "stop", or anything this worker does not know: stop rather than guess
        reply: dict = {"kind": "screened", "job": header.get("job")}
        try:
            fps = float(header["fps"])
            segment, history = _segment(tree["segment"], fps), _segment(tree["history"], fps)
            stop, before = None, None
            if tree.get("stop") is not None:
                # The stop brakes from the segment's end: its two frames before are the segment's last.
                stop, before = _segment(tree["stop"], fps), Segment.concat([history.tail(2), segment]).tail(2)
            results = [r for r in kinematic_results_with_stop(screen, segment, history, stop, before) if r is not None]
            reply["results"] = [dataclasses.asdict(r) for r in results]  # read back as StageResult(**r)
        except Exception as exc:
            reply["error"] = _describe(exc)
        conn.send_bytes(arraywire.encode(reply))


class KinematicWorker:
    """Stage 3 of one session in a worker process (see the module docstring).

    Args:
        spec: how the worker builds its screen (:class:`ScreenSpec`).
        timeout_ms: how long collecting a verdict waits for the worker before the session
            screens the segment itself, ms (> 0); after 3 late verdicts in a row the worker is
            given up (``dead`` says why) and the session screens every segment itself.
        startup_timeout_s: a worker not ready this long after it started is given up (> 0).
        start_method: ``"spawn"`` or ``"forkserver"`` (never ``"fork"``: torch's threads).

    A Gate holds a template (``Gate(kinematic_worker=...)``, ``[kinematic] worker = "process"``);
    each session takes :meth:`fresh` and :meth:`start`\\ s it with the Gate's screen.

    Attributes:
        screened_there: verdicts that came from the worker.
        dead: why this worker gives no more verdicts ("" while it may).
    """

    def __init__(self, spec: ScreenSpec, *, timeout_ms: float = 5.0, startup_timeout_s: float = 60.0,
                 start_method: str = "spawn"):
        if not isinstance(spec, ScreenSpec):
            raise ConfigError(f"spec must be a ScreenSpec; got {type(spec).__name__}")
        for name, value in (("timeout_ms", timeout_ms), ("startup_timeout_s", startup_timeout_s)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite number > 0; got {value!r}")
        if start_method not in ("spawn", "forkserver"):
            raise ConfigError(f"start_method must be 'spawn' or 'forkserver'; got {start_method!r}")
        self.spec = spec
        self.timeout_ms = float(timeout_ms)
        self.startup_timeout_s = float(startup_timeout_s)
        self.start_method = start_method
        self.screened_there = 0
        self.dead = ""
        self._process: Any = None
        self._conn: Any = None
        self._started = 0.0
        self._expected: Optional[str] = None
        self._ready = False
        self._jobs = 0
        self._pending: Dict[int, Optional[dict]] = {}  # job -> reply (None until it arrives)
        self._stop_sent: Dict[int, bool] = {}  # job -> whether a braking stop went with it
        self._late = 0  # verdicts in a row that did not come in time
        self._finalizer: Optional[weakref.finalize] = None

    def fresh(self) -> "KinematicWorker":
        """A new worker with the same settings, not started."""
        return KinematicWorker(self.spec, timeout_ms=self.timeout_ms, startup_timeout_s=self.startup_timeout_s,
                               start_method=self.start_method)

    @property
    def pid(self) -> Optional[int]:
        return None if self._process is None else self._process.pid

    @property
    def ready(self) -> bool:
        """Whether the worker built a screen with the expected fingerprint (reads pending news first)."""
        if self._process is not None and not self._ready and not self.dead:
            self._drain(0.0)
        return self._ready and not self.dead

    def start(self, screen) -> None:
        """Start the worker (returns at once); its verdicts count only when its screen has ``screen``'s fingerprint."""
        if self._process is not None:
            return
        try:
            self._expected = screen_fingerprint(screen)
        except Exception as exc:
            raise ConfigError(f"a KinematicWorker needs a KinematicScreen-like Gate screen (spec with limits and a "
                              f"URDF): {_describe(exc)}") from exc
        ctx: Any = multiprocessing.get_context(self.start_method)
        self._conn, child = ctx.Pipe(duplex=True)
        self._process = ctx.Process(target=_worker_main, args=(child, self.spec.to_json()),
                                    name="flowguard-stage3", daemon=True)
        self._started = time.perf_counter()
        self._process.start()
        child.close()
        self._finalizer = weakref.finalize(self, stop_over_pipe, self._process, self._conn)

    def wait_ready(self, timeout_s: Optional[float] = None) -> None:
        """Block until the worker is ready.

        Raises:
            Stage3WorkerError: it died, built another screen, or was not ready in time.
        """
        if self._process is None:
            raise Stage3WorkerError("the Stage 3 worker was never started (start(screen) first)")
        deadline = time.perf_counter() + (self.startup_timeout_s if timeout_s is None else timeout_s)
        while not self._ready and not self.dead:
            left = deadline - time.perf_counter()
            if left <= 0:
                self._fail(f"the Stage 3 worker was not ready within {self.startup_timeout_s:g} s")
                break
            self._drain(left)
        if self.dead:
            raise Stage3WorkerError(self.dead)

    def close(self) -> None:
        """Stop the worker (bounded: a lingering one is terminated, then killed)."""
        if self._finalizer is not None:
            self._finalizer()
        self._fail(self.dead or "the Stage 3 worker was closed")

    # -- one segment ------------------------------------------------------------------------
    def submit(self, segment: Segment, history: Segment, stop: Optional[Segment] = None) -> Optional[int]:
        """Send ``segment`` (after the executed ``history``: its last two frames are read) and, if given,
        the braking ``stop`` from the segment's end to the worker; the job id, or None when the worker
        cannot take it (not ready, dead, or holding as many jobs as it may): the caller screens here then."""
        if not self.ready or len(self._pending) >= _IN_FLIGHT:
            return None
        self._jobs += 1
        job = self._jobs
        tree = {"segment": _segment_tree(segment), "history": _segment_tree(history.tail(2)),
                "stop": None if stop is None else _segment_tree(stop)}
        try:
            self._conn.send_bytes(arraywire.encode({"kind": "screen", "job": job, "fps": float(segment.fps)}, tree))
        except Exception as exc:
            self._fail(f"cannot send to the Stage 3 worker ({_describe(exc)})")
            return None
        self._pending[job] = None
        self._stop_sent[job] = stop is not None
        return job

    def collect(self, job: int) -> Optional[Tuple[StageResult, Optional[StageResult]]]:
        """``(segment's verdict, stop's verdict or None)`` of ``job``, waiting at most ``timeout_ms``;
        None when it did not come (late, dead, failed): the caller screens here. The job is closed."""
        if job not in self._pending:
            return None
        deadline = time.perf_counter() + self.timeout_ms / 1e3
        while self._pending.get(job) is None and not self.dead:
            left = deadline - time.perf_counter()
            if left <= 0 or not self._drain(left):
                break
        reply = self._pending.pop(job, None)
        stop_sent = self._stop_sent.pop(job, False)
        if reply is None and not self.dead:
            self._late += 1
            if self._late >= _LATE_IN_A_ROW:
                self._fail(f"the Stage 3 worker was late {self._late} times in a row (> {self.timeout_ms:g} ms)")
            return None
        self._late = 0
        if reply is None or "results" not in reply:
            return None
        try:
            results = [StageResult(**r) for r in reply["results"]]
        except Exception:
            return None
        if not results or any(r.stage != "kinematic" for r in results):
            return None
        if results[0].passed and stop_sent and len(results) < 2:  # a passing segment's stop left unscreened
            return None
        self.screened_there += 1
        return results[0], (results[1] if len(results) > 1 else None)

    def discard(self, job: Optional[int]) -> None:
        """Forget ``job`` (a dropped step's): its verdict is never read."""
        if job is not None:
            self._pending.pop(job, None)
            self._stop_sent.pop(job, None)

    # -- internals --------------------------------------------------------------------------
    def _fail(self, why: str) -> None:
        if not self.dead:
            self.dead = why
        self._pending.clear()
        self._stop_sent.clear()

    def _drain(self, timeout: float) -> bool:
        """Read one message (waiting at most ``timeout`` s), then any already there; False when none came."""
        got = False
        while not self.dead:
            try:
                ready = multiprocessing.connection.wait([self._conn, self._process.sentinel], timeout)
                if self._conn in ready:
                    header, _ = arraywire.decode(self._conn.recv_bytes())
                elif ready:
                    self._fail(f"the Stage 3 worker process died (exit code {self._process.exitcode})")
                    break
                else:
                    break
            except Exception as exc:
                self._fail(f"the Stage 3 worker process died or sent an unreadable message ({_describe(exc)})")
                break
            got, timeout = True, 0.0
            self._handle(header)
        if not self._ready and not self.dead and time.perf_counter() - self._started > self.startup_timeout_s:
            self._fail(f"the Stage 3 worker was not ready within {self.startup_timeout_s:g} s")
        return got

    def _handle(self, header: dict) -> None:
        kind = header.get("kind")
        if kind == "ready":
            if header.get("fingerprint") == self._expected:
                self._ready = True
            else:
                self._fail(f"the Stage 3 worker's screen differs from the Gate's (fingerprint "
                           f"{header.get('fingerprint')} != {self._expected})")
        elif kind == "failed":
            self._fail(f"the Stage 3 worker could not build its screen: {header.get('error')}")
        elif kind == "screened":
            job = header.get("job")
            if job in self._pending:  # a discarded or collected job's late verdict is never read
                self._pending[job] = header
