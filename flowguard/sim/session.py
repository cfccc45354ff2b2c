"""One closed-loop session: a guarded generator, a producer (thread or process), the control loop."""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence, Tuple

from .clock import RealTimeClock, VirtualClock
from .hold import DecelerationHold
from .loop import ControlLoop, SimResult
from .producer import GateProducer, PlannedSegment
from .producer_process import GuardedFactory, ProcessGateProducer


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
    process: Optional[GuardedFactory] = None,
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
        process: step the Gate in a child process that builds its own guarded generator from this
            factory (:class:`~flowguard.sim.producer_process.ProcessGateProducer`; ``guarded`` then
            only gives the start, the frame rate and the robot, and must be the same session);
            None: a thread of this process steps ``guarded``.
    """
    clock = RealTimeClock() if realtime else VirtualClock()
    hold = hold if hold is not None else DecelerationHold.for_robot(guarded.gate.kinematic.spec)
    producer: Any
    if process is not None:
        producer = ProcessGateProducer(process, script, clock, capacity=capacity, on_decision=on_decision,
                                       initial_history=guarded.state.history, fps=float(guarded.generator.fps),
                                       history_frames=int(guarded.generator.history_frames))
    else:
        producer = GateProducer(guarded, script, clock, capacity=capacity, on_decision=on_decision)
    return ControlLoop(producer, tracker, hold, seconds=seconds, wait_s=wait_s).run()
