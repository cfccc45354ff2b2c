"""The generator's watchdog: a call that overruns its time budget is abandoned, not awaited.

Python cannot stop a thread, so the generator runs in a daemon worker thread and the caller
stops waiting after the budget (the Gate then rejects the step and stops trusting the
generator until the session is reset). The worker of an abandoned call exits once that call
returns; a dropped watchdog closes its idle worker.
"""

from __future__ import annotations

import queue
import threading
import weakref
from typing import Any, Callable


class GeneratorWatchdog:
    """Runs the generator in a daemon worker thread and stops waiting after the budget.

    A worker that overran is abandoned (it cannot be stopped from here): :meth:`close`
    asks it to exit once its call returns. A watchdog that is dropped (its session
    garbage-collected) closes itself, so sessions do not leave idle threads behind;
    being a daemon, a worker never keeps the process from exiting.
    """

    def __init__(self):
        self._jobs: "queue.Queue" = queue.Queue()
        # The worker holds the queue, not this object, so that dropping the watchdog can stop it.
        self._thread = threading.Thread(target=_watchdog_worker, args=(self._jobs,), name="flowguard-generator",
                                        daemon=True)
        self._thread.start()
        self._closer = weakref.finalize(self, self._jobs.put, None)

    def close(self) -> None:
        """Let the worker exit after the call it is running, if any (idempotent)."""
        self._closer()

    def call(self, fn: Callable[[], Any], timeout_s: float):
        box: list = []
        done = threading.Event()
        self._jobs.put((fn, box, done))
        if not done.wait(timeout_s):
            raise TimeoutError
        ok, value = box[0]
        if not ok:
            raise value
        return value


def _watchdog_worker(jobs: "queue.Queue") -> None:
    """Run the jobs of one :class:`GeneratorWatchdog` until it puts ``None``."""
    while True:
        job = jobs.get()
        if job is None:
            return
        fn, box, done = job
        try:
            box.append((True, fn()))
        except BaseException as exc:  # handed to the caller, which fails closed
            box.append((False, exc))
        done.set()
        del job, fn, box, done  # hold nothing of a finished call while waiting for the next
