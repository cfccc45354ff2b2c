"""One closed-loop session: a guarded generator, a producer thread, the control loop."""

from __future__ import annotations

from typing import Callable, Optional, Sequence, Tuple

from .clock import RealTimeClock, VirtualClock
from .hold import DecelerationHold
from .loop import ControlLoop, SimResult
from .producer import GateProducer, PlannedSegment


def simulate(
    guarded,
    tracker,
    script: Sequence[Tuple[float, str]],
    seconds: float,
    *,
    realtime: bool = False,
    capacity: int = 2,
    hold: Optional[DecelerationHold] = None,
    on_decision: Optional[Callable[[PlannedSegment], None]] = None,
    wait_s: float = 10.0,
) -> SimResult:
    """Run ``script`` through ``guarded`` (a GuardedGenerator) into ``tracker`` for ``seconds``.

    Args:
        guarded: the Gate around the generator; its state is the session's start.
        tracker: ``reset(q0)`` / ``step(frame)``, see :mod:`flowguard.sim.tracking`.
        script: ``[(start_s, prompt), ...]`` on the loop's clock.
        seconds: simulated length, s.
        realtime: pace the loop on the wall clock (else virtual time, see :mod:`~flowguard.sim.clock`).
        capacity: approved segments the buffer may hold ahead of the controller.
        hold: the deadline-miss hold (default: braking within half the robot's acceleration limits).
        on_decision: called (in the generator thread) with each planned segment.
        wait_s: virtual time only: longest wall wait for one segment before the tick is a miss.
    """
    clock = RealTimeClock() if realtime else VirtualClock()
    hold = hold if hold is not None else DecelerationHold.for_robot(guarded.gate.kinematic.spec)
    producer = GateProducer(guarded, script, clock, capacity=capacity, on_decision=on_decision)
    return ControlLoop(producer, tracker, hold, seconds=seconds, wait_s=wait_s).run()
