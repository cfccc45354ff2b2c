"""The control loop's clock: wall time, or simulated time that measures its own margin.

Both give ``now()`` in seconds since the session started, which the generator thread
also reads (to time-stamp its segments and to pick the prompt of the moment).

* :class:`RealTimeClock`: the loop sleeps until each 20 ms tick; a segment is available
  when the generator thread has really delivered it.
* :class:`VirtualClock`: the loop runs as fast as the CPU lets it and ``now()`` is the
  simulated time of the tick. A segment's availability is its start time plus the
  wall time its Gate step took, i.e. when it would have arrived had the loop kept
  real time; the loop's own compute per tick is measured against the period (the
  margin). Use it where the controller cannot keep 50 Hz (a shared CPU) and judge the
  generator's deadlines and the controller's margin separately.
"""

from __future__ import annotations

import threading
import time


class RealTimeClock:
    """Wall time since :meth:`start`, s."""

    virtual = False

    def __init__(self):
        self._t0 = None

    def start(self) -> None:
        self._t0 = time.perf_counter()

    def now(self) -> float:
        if self._t0 is None:
            return 0.0
        return time.perf_counter() - self._t0

    def wait_until(self, t: float) -> float:
        """Sleep until session time ``t``; returns how late we already were (s, >= 0)."""
        late = self.now() - t
        if late < 0:
            time.sleep(-late)
            return 0.0
        return late


class VirtualClock:
    """Simulated time, advanced by the control loop at each tick, s."""

    virtual = True

    def __init__(self):
        self._t = 0.0
        self._lock = threading.Lock()

    def start(self) -> None:
        self.set(0.0)

    def now(self) -> float:
        with self._lock:
            return self._t

    def set(self, t: float) -> None:
        with self._lock:
            self._t = float(t)

    def wait_until(self, t: float) -> float:
        self.set(t)
        return 0.0
