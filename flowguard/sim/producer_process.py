"""The Gate producer in its own process, so the 50 Hz control loop never waits for its GIL.

:class:`ProcessGateProducer` is a drop-in for :class:`~flowguard.sim.producer.GateProducer`
(the same ``start`` / ``prefill`` / ``resync`` / ``stop`` / ``queue`` / ``error`` / ``epoch``
contract the :class:`~flowguard.sim.loop.ControlLoop` reads). A child process builds its own
guarded generator from a :class:`GuardedFactory` (an import string and JSON kwargs: for the CLI,
:func:`guarded_from_config` on the Gate TOML) and steps it ahead of the controller; every
decision comes back over a pipe as :mod:`flowguard.arraywire` (the decision record as JSON, the
executed segment as arrays: no pickle) and resyncs go down.

Fail-closed semantics, as for the thread:

* **bounded buffer**: the child takes a slot of a ``capacity`` semaphore before it sends a
  segment, the controller frees it when it takes the segment; so at most ``capacity`` segments
  are ever generated ahead (the child blocks, as the thread blocks on a full queue);
* **epochs**: :meth:`resync` bumps the epoch at once in the parent and sends the executed frames
  down; segments of an older epoch still in the pipe are discarded by the controller;
* **a dead or failed child** (it raised, could not build its Gate, was killed) sets
  :attr:`error`: the controller holds, the run is unsuccessful, and no wait is unbounded (the
  child's sentinel is waited on with every read);
* the child's first history must equal the parent's (same config, same seed), else the
  producer fails before the session starts;
* :meth:`stop` (also on garbage collection) ends the child, killing it if it lingers.

The loop's clock reaches the child through shared memory (:class:`SharedClock`): the wall-clock
start (``time.perf_counter`` is system-wide on Linux) or the simulated time of the current tick.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import multiprocessing
import multiprocessing.connection
import os
import queue
import sys
import time
import traceback
import weakref
from types import SimpleNamespace
from typing import Any, Callable, Deque, Optional, Sequence, Tuple

import numpy as np

from .. import arraywire
from ..child_stop import stop_over_pipe
from ..decision import Decision
from ..config import call_factory, check_process_factory
from ..errors import ConfigError, ProducerProcessError
from ..protocols import Segment, StageResult
from .producer import PlannedSegment, prompt_at

_T0, _VIRTUAL_T, _STARTED, _PREFILLING = range(4)


@dataclasses.dataclass(frozen=True)
class GuardedFactory:
    """How the producer process builds its guarded generator (JSON only: no pickle).

    Attributes:
        factory: ``"package.module:callable"`` returning a :class:`~flowguard.session.GuardedGenerator`.
        kwargs: JSON-able keyword arguments.
        app_dir: directory put on ``sys.path`` in the child (None: the parent's working directory).
    """

    factory: str
    kwargs: dict = dataclasses.field(default_factory=dict)
    app_dir: Optional[str] = None

    def __post_init__(self):
        check_process_factory("GuardedFactory", self.factory, self.kwargs)

    def build(self):
        return call_factory(self.factory, self.kwargs, self.app_dir)


def guarded_from_config(config: Optional[str] = None, app_dir: str = ".", seed: Optional[int] = None,
                        toy: bool = False):
    """The guarded generator ``flowguard demo`` builds: the Gate of ``config`` around its ``[generator]``."""
    from ..commands.demo import _generator, default_gate

    gate = default_gate(config, app_dir)
    generator, _ = _generator(gate, SimpleNamespace(toy=toy, app_dir=app_dir))
    seed = seed if seed is not None else int((gate.generator_spec or {}).get("seed") or 0)
    return gate.wrap(generator, seed=seed)


class SharedClock:
    """The loop's clock, mirrored into shared memory for the producer process.

    Wraps a :class:`~flowguard.sim.clock.RealTimeClock` or :class:`~flowguard.sim.clock.VirtualClock`
    (the parent uses it exactly as it would the wrapped one).
    """

    def __init__(self, clock, shared):
        self.inner = clock
        self.virtual = bool(clock.virtual)
        self.shared = shared

    def start(self) -> None:
        self.inner.start()
        self.shared[_VIRTUAL_T] = 0.0
        self.shared[_T0] = time.perf_counter()
        self.shared[_STARTED] = 1.0

    def now(self) -> float:
        return self.inner.now()

    def wait_until(self, t: float) -> float:
        late = self.inner.wait_until(t)
        self.shared[_VIRTUAL_T] = float(t)
        return late


class _ClockReader:
    """The child's view of :class:`SharedClock`."""

    def __init__(self, shared, virtual: bool):
        self.shared, self.virtual = shared, virtual

    def now(self) -> float:
        if self.shared[_STARTED] == 0.0:
            return 0.0
        return float(self.shared[_VIRTUAL_T]) if self.virtual else time.perf_counter() - float(self.shared[_T0])


# -- messages --------------------------------------------------------------------------------


def _segment_tree(seg: Segment) -> dict:
    return {"joint_pos": seg.joint_pos, "root_pos": seg.root_pos, "root_quat_wxyz": seg.root_quat_wxyz,
            "fps": float(seg.fps)}


def _segment(tree: dict) -> Segment:
    return Segment(tree["joint_pos"], tree["root_pos"], tree["root_quat_wxyz"], float(tree["fps"]))


def _json_float(x) -> Optional[float]:
    return None if x is None else float(x)  # "nan"/"inf" strings of StageResult.to_record read back too


def decision_from_record(record: dict, executed: Segment) -> Decision:
    """The :class:`Decision` of ``Decision.to_record()`` and its executed segment (times rounded to 0.1 us)."""
    stages = {name: StageResult(name, r["status"], _json_float(r["score"]), _json_float(r["threshold"]),
                                float(r["latency_ms"]), r["reason"]) for name, r in record["stages"].items()}
    return Decision(int(record["step"]), float(record["time_s"]), record["prompt"], record["command"],
                    bool(record["accepted"]), record["stage"], record["reason"], stages, executed,
                    bool(record["fallback"]), bool(record["held"]), bool(record["awaiting"]),
                    bool(record["emergency"]), float(record["total_ms"]))


# -- the child process ---------------------------------------------------------------------------


def _producer_main(conn, factory_json: str, script_json: str, shared, slots, virtual: bool) -> None:
    """Entry point of the producer process (see the module docstring)."""
    try:
        guarded = GuardedFactory(**json.loads(factory_json)).build()
        keep = max(int(guarded.generator.history_frames), 2)
        conn.send_bytes(arraywire.encode(
            {"kind": "ready", "pid": os.getpid(), "fps": float(guarded.generator.fps), "keep": keep},
            _segment_tree(guarded.state.history.tail(keep))))
        script = [(float(t), str(p)) for t, p in json.loads(script_json)]
        clock = _ClockReader(shared, virtual)
        epoch, last_ready, pending = 0, 0.0, None
        while True:
            control = _read_controls(conn)
            if control.get("stop"):
                return
            if control.get("resync") is not None:
                pending = control["resync"]
            if pending is not None:
                epoch, history, time_s = pending
                pending = None
                guarded.state = dataclasses.replace(guarded.state, history=history.tail(keep), time_s=time_s)
            started = clock.now()
            if virtual:
                started = max(started, last_ready)
            prompt = prompt_at(script, started)
            t0 = time.perf_counter()
            decision = guarded.step(prompt)
            latency = time.perf_counter() - t0
            if shared[_PREFILLING] != 0.0:  # before the controller starts: ready when it starts
                started = ready = 0.0
            else:
                ready = started + latency if virtual else clock.now()
            last_ready = ready
            message = arraywire.encode(
                {"kind": "item", "epoch": epoch, "started_s": started, "ready_s": ready, "latency_s": latency,
                 "record": decision.to_record()},
                _segment_tree(decision.executed))
            while True:  # a slot of the bounded buffer, or a resync that makes this segment stale
                if slots.acquire(timeout=0.05):
                    conn.send_bytes(message)
                    break
                control = _read_controls(conn)
                if control.get("stop"):
                    return
                if control.get("resync") is not None:
                    pending = control["resync"]
                    break  # stale: generated before the resync
    except (EOFError, BrokenPipeError):  # the parent is gone
        return
    except BaseException as exc:  # the controller sees it and fails closed (holds)
        try:
            conn.send_bytes(arraywire.encode({"kind": "error", "error": f"{type(exc).__name__}: {exc}",
                                              "traceback": traceback.format_exc()[-4000:]}))
        except Exception:
            pass


def _read_controls(conn) -> dict:
    """Every control message already waiting: {"stop": bool, "resync": (epoch, Segment, time_s) or None}."""
    out: dict = {"stop": False, "resync": None}
    while conn.poll(0):
        header, tree = arraywire.decode(conn.recv_bytes())
        if header.get("kind") == "resync":
            out["resync"] = (int(header["epoch"]), _segment(tree), float(header["time_s"]))
        else:  # "stop", or anything unknown: stop rather than guess
            out["stop"] = True
    return out


def _end(process, conn) -> None:
    stop_over_pipe(process, conn, 2.0)


class _PipeQueue:
    """The controller's side of the bounded buffer: segments received from the child, in order.

    ``get``/``get_nowait`` read the pipe in the calling thread (no extra thread competes with the
    loop) and free one slot of the buffer per segment taken.
    """

    def __init__(self, producer: "ProcessGateProducer", maxsize: int):
        self._producer = producer
        self.maxsize = int(maxsize)
        self.local: Deque[PlannedSegment] = collections.deque()

    def qsize(self) -> int:
        return len(self.local)

    def _take(self) -> PlannedSegment:
        item = self.local.popleft()
        self._producer._slots.release()
        return item

    def get_nowait(self) -> PlannedSegment:
        return self.get(timeout=0.0)

    def get(self, timeout: Optional[float] = None) -> PlannedSegment:
        if self.local:
            return self._take()
        deadline = None if timeout is None else time.perf_counter() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.perf_counter())
            if not self._producer._receive(left):
                raise queue.Empty
            if self.local:
                return self._take()
            if deadline is not None and time.perf_counter() >= deadline:
                raise queue.Empty


class ProcessGateProducer:
    """Steps a guarded generator in a child process and fills a bounded buffer (see the module docstring).

    Args:
        factory: how the child builds its guarded generator.
        script: ``[(start_s, prompt), ...]``, read on the loop clock at each step's start.
        clock: the loop's clock (wrapped in a :class:`SharedClock`).
        capacity: segments buffered ahead of the controller (>= 1).
        on_decision: called in the controller's thread with each PlannedSegment when it arrives.
        initial_history: the frames the session starts from (the parent's ``guarded.state.history``).
        fps, history_frames: the parent's generator's (the child's must equal these three, else
            :attr:`error` is set: the parent and the child must build the same session).
        startup_timeout_s: longest wait for the child to build its Gate, s.
        start_method: ``"spawn"`` or ``"forkserver"``.
    """

    def __init__(self, factory: GuardedFactory, script: Sequence[Tuple[float, str]], clock, capacity: int = 2,
                 on_decision: Optional[Callable[[PlannedSegment], None]] = None, *,
                 initial_history: Segment, fps: float, history_frames: int, startup_timeout_s: float = 120.0,
                 start_method: str = "spawn"):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1; got {capacity}")
        if not isinstance(factory, GuardedFactory):
            raise ConfigError(f"factory must be a GuardedFactory; got {type(factory).__name__}")
        if start_method not in ("spawn", "forkserver"):
            raise ConfigError(f"start_method must be 'spawn' or 'forkserver'; got {start_method!r}")
        if not (math.isfinite(startup_timeout_s) and startup_timeout_s > 0):
            raise ConfigError(f"startup_timeout_s must be a positive number; got {startup_timeout_s!r}")
        self.factory = factory
        self.script = [(float(t), str(p)) for t, p in script]
        self._ctx: Any = multiprocessing.get_context(start_method)  # a SpawnContext / ForkServerContext
        self._shared = self._ctx.RawArray("d", 4)
        self._shared[_PREFILLING] = 1.0
        self.clock = SharedClock(clock, self._shared)
        self._slots = self._ctx.BoundedSemaphore(int(capacity))
        self.queue = _PipeQueue(self, capacity)
        self.on_decision = on_decision
        self.initial_history = initial_history
        self.startup_timeout_s = float(startup_timeout_s)
        self.fps = float(fps)
        self.history_frames = int(history_frames)
        self._ready = False
        self._error: Optional[BaseException] = None
        self._epoch = 0
        self._process: Any = None
        self._conn: Any = None
        self._stopping = False
        self._finalizer: Optional[weakref.finalize] = None

    # -- the ControlLoop contract ----------------------------------------------------------------
    @property
    def epoch(self) -> int:
        return self._epoch

    @property
    def error(self) -> Optional[BaseException]:
        if self._error is None and self._process is not None and not self._stopping and not self._process.is_alive():
            self._receive(0.0)  # its last words (an "error" message) first
            if self._error is None:
                self._error = ProducerProcessError(
                    f"the Gate producer process died (exit code {self._process.exitcode})")
        return self._error

    @property
    def pid(self) -> Optional[int]:
        return None if self._process is None else self._process.pid

    def start(self) -> None:
        """Start the child and wait until it has built its Gate (failures set :attr:`error`)."""
        conn, child = self._ctx.Pipe(duplex=True)
        self._conn = conn
        self._process = self._ctx.Process(
            target=_producer_main, name="flowguard-gate-producer", daemon=True,
            args=(child, json.dumps(dataclasses.asdict(self.factory)), json.dumps(self.script), self._shared,
                  self._slots, self.clock.virtual))
        self._process.start()
        child.close()
        self._finalizer = weakref.finalize(self, _end, self._process, conn)
        deadline = time.perf_counter() + self.startup_timeout_s
        while not self._ready and self._error is None:
            left = deadline - time.perf_counter()
            if left <= 0:
                self._error = ProducerProcessError(f"the Gate producer process was not ready within "
                                                   f"{self.startup_timeout_s:g} s")
                break
            if not self._receive(left) and not self._process.is_alive():
                _ = self.error
                break

    def prefill(self, timeout: float) -> int:
        """Wait until the buffer is full (the controller starts with a full buffer); returns its size."""
        deadline = time.perf_counter() + timeout
        while len(self.queue.local) < self.queue.maxsize and self.error is None:
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            self._receive(left)
        self._shared[_PREFILLING] = 0.0
        return len(self.queue.local)

    def resync(self, executed: Segment, time_s: float) -> int:
        """Continue the child's Gate from ``executed``; returns the new epoch (older segments are stale)."""
        self._epoch += 1
        try:
            self._conn.send_bytes(arraywire.encode({"kind": "resync", "epoch": self._epoch, "time_s": float(time_s)},
                                                   _segment_tree(executed)))
        except (OSError, ValueError, AttributeError) as exc:
            if self._error is None:
                self._error = ProducerProcessError(f"cannot resync the Gate producer process ({type(exc).__name__})")
        # Free the child if it waits for a slot held by now-stale segments: those buffered here and
        # those already in the pipe (segments still in flight are discarded by the controller).
        while self._conn is not None and self._error is None and self._conn.poll(0) and self._receive(0.0):
            pass
        while self.queue.local:
            self.queue._take()
        return self._epoch

    def stop(self, timeout: float = 5.0) -> None:
        """End the child (asked to stop, then terminated and killed if it lingers).

        A child that died during the session is found here at the latest (and stays in :attr:`error`),
        so a session whose producer died near its end is not reported successful.
        """
        if self._process is not None and not self._stopping:
            while self._conn is not None and self._error is None and self._conn.poll(0) and self._receive(0.0):
                pass  # its last words (an "error" message) first
            _ = self.error
        self._stopping = True
        if self._finalizer is not None:
            self._finalizer()

    # -- internals -------------------------------------------------------------------------------
    def _receive(self, timeout: Optional[float]) -> bool:
        """Read one message from the child (waiting at most ``timeout`` s); False when none came."""
        if self._conn is None or self._error is not None:
            return False
        try:
            ready = multiprocessing.connection.wait([self._conn, self._process.sentinel], timeout)
            if self._conn not in ready:
                if ready and self._error is None and not self._stopping:
                    self._error = ProducerProcessError(
                        f"the Gate producer process died (exit code {self._process.exitcode})")
                return False
            header, tree = arraywire.decode(self._conn.recv_bytes())
        except (EOFError, OSError) as exc:
            if self._error is None and not self._stopping:
                self._error = ProducerProcessError(f"the Gate producer process died (its pipe broke: "
                                                   f"{type(exc).__name__}; exit code {self._process.exitcode})")
            return False
        kind = header.get("kind")
        if kind == "item":
            decision = decision_from_record(header["record"], _segment(tree))
            item = PlannedSegment(decision, int(header["epoch"]), float(header["started_s"]),
                                  float(header["ready_s"]), float(header["latency_s"]))
            self.queue.local.append(item)
            if self.on_decision is not None:
                self.on_decision(item)
        elif kind == "ready":
            self._ready = True
            history = _segment(tree)
            keep = max(self.history_frames, 2)
            mine = self.initial_history.tail(keep)
            same = (float(header["fps"]) == self.fps and int(header["keep"]) == keep
                    and mine.num_frames == history.num_frames and mine.fps == history.fps
                    and all(np.array_equal(getattr(mine, k), getattr(history, k))
                            for k in ("joint_pos", "root_pos", "root_quat_wxyz")))
            if not same:
                self._error = ProducerProcessError(
                    "the producer process's Gate starts from another history or frame rate than the "
                    "parent's (another config or seed?)")
        elif kind == "error":
            self._error = ProducerProcessError(f"the Gate producer process failed: {header.get('error')}")
            print(header.get("traceback", ""), file=sys.stderr)
        return True

