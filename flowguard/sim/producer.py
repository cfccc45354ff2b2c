"""The generator side of the closed loop: Gate steps in a thread, ahead of the controller.

:class:`GateProducer` calls ``guarded.step(prompt)`` over and over and puts each
decision's executed segment (the generated one, or the Gate's fallback) into a bounded
queue, so generation runs at most ``capacity`` segments ahead of what the controller
plays. Each item is time-stamped on the loop's clock (see :mod:`flowguard.sim.clock`).

After a deadline miss the controller played frames the Gate never saw; it then calls
:meth:`GateProducer.resync` with the frames it actually executed. The producer bumps its
epoch, continues the Gate from those frames (so Stage 3 screens the next segment
against what the robot was really sent), and every segment of an older epoch is
discarded by the controller.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, Optional, Sequence, Tuple

from ..decision import Decision
from ..protocols import Segment


@dataclass(frozen=True)
class PlannedSegment:
    """One Gate decision on its way to the controller.

    Attributes:
        decision: the Gate's :class:`~flowguard.decision.Decision` (``executed`` is what plays).
        epoch: the resync epoch it was generated in.
        started_s: loop-clock time the Gate step started, s.
        ready_s: loop-clock time it became available to the controller, s.
        latency_s: wall time of the Gate step, s.
    """

    decision: Decision
    epoch: int
    started_s: float
    ready_s: float
    latency_s: float


def prompt_at(script: Sequence[Tuple[float, str]], t: float) -> str:
    """The prompt of a ``[(start_s, prompt), ...]`` script at time ``t`` (each holds until the next)."""
    pairs = sorted((float(t0), str(p)) for t0, p in script)
    current = pairs[0][1]
    for t0, p in pairs:
        if t + 1e-9 >= t0:
            current = p
    return current


class GateProducer:
    """A thread that steps a guarded generator and fills a bounded queue.

    Args:
        guarded: a :class:`~flowguard.session.GuardedGenerator` (its state is only
            touched from the producer thread).
        script: ``[(start_s, prompt), ...]``, read on the loop clock at each step's start.
        clock: the loop's clock (``now()``, ``virtual``).
        capacity: segments the queue holds ahead of the controller (>= 1).
        on_decision: called in the producer thread with each PlannedSegment (logging).
    """

    def __init__(self, guarded, script, clock, capacity: int = 2,
                 on_decision: Optional[Callable[[PlannedSegment], None]] = None):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1; got {capacity}")
        self.guarded = guarded
        self.script = list(script)
        self.clock = clock
        self.queue: "queue.Queue[PlannedSegment]" = queue.Queue(maxsize=int(capacity))
        self.on_decision = on_decision
        self.error: Optional[BaseException] = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._epoch = 0
        self._resync: Optional[Tuple[int, Segment, float]] = None
        self._last_ready = 0.0
        self._prefilling = True
        self._thread = threading.Thread(target=self._run, name="flowguard-gate-producer", daemon=True)

    @property
    def epoch(self) -> int:
        with self._lock:
            return self._epoch

    @property
    def fps(self) -> float:
        return float(self.guarded.generator.fps)

    @property
    def history_frames(self) -> int:
        return int(self.guarded.generator.history_frames)

    @property
    def initial_history(self) -> Segment:
        """The frames the session starts from (read before :meth:`start`)."""
        return self.guarded.state.history

    def start(self) -> None:
        self._thread.start()

    def prefill(self, timeout: float) -> int:
        """Wait until the queue is full (the controller starts with a full buffer); returns its size.

        Segments finished before this returns count as ready at time 0.
        """
        deadline = time.perf_counter() + timeout
        while self.queue.qsize() < self.queue.maxsize and self.error is None and time.perf_counter() < deadline:
            time.sleep(0.002)
        self._prefilling = False
        return self.queue.qsize()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread (it finishes the step in flight)."""
        self._stop.set()
        self._thread.join(timeout)

    def resync(self, executed: Segment, time_s: float) -> int:
        """Continue the Gate from ``executed`` (the frames the robot was really sent); returns the new epoch.

        Segments generated before this call (an older epoch) must be discarded by the consumer.
        """
        with self._lock:
            self._epoch += 1
            self._resync = (self._epoch, executed, float(time_s))
            epoch = self._epoch
        # Free the producer if it is blocked on a full queue of now-stale segments.
        try:
            while True:
                self.queue.get_nowait()
        except queue.Empty:
            pass
        return epoch

    # -- thread --------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                epoch = self._apply_resync()
                started = self.clock.now()
                if self.clock.virtual:
                    started = max(started, self._last_ready)
                prompt = prompt_at(self.script, started)
                t0 = time.perf_counter()
                decision = self.guarded.step(prompt)
                latency = time.perf_counter() - t0
                if self._prefilling:  # before the controller starts: ready when it starts
                    started = ready = 0.0
                else:
                    ready = started + latency if self.clock.virtual else self.clock.now()
                self._last_ready = ready
                item = PlannedSegment(decision, epoch, started, ready, latency)
                if self.on_decision is not None:
                    self.on_decision(item)
                while not self._stop.is_set():
                    try:
                        self.queue.put(item, timeout=0.05)
                        break
                    except queue.Full:
                        if self.epoch != epoch:
                            break  # stale: a resync happened while we waited
        except BaseException as exc:  # the controller sees it and fails closed (holds)
            self.error = exc

    def _apply_resync(self) -> int:
        with self._lock:
            pending, self._resync = self._resync, None
            epoch = self._epoch
        if pending is not None:
            _, executed, time_s = pending
            keep = max(int(self.guarded.generator.history_frames), 2)
            state = self.guarded.state
            self.guarded.state = replace(state, history=executed.tail(keep), time_s=time_s)
        return epoch
