"""The 50 Hz control loop: one reference frame per tick, from the buffer or from a hold.

Each tick at ``t = k / fps``:

1. the next frame is taken from the segment being played; when that one is used up,
   the next :class:`~flowguard.sim.producer.PlannedSegment` of the current epoch that is
   available at ``t`` is started;
2. when none is (the buffer ran dry: a **deadline miss**), the loop plays a
   :class:`~flowguard.sim.hold.DecelerationHold` from the frames it executed, resyncs the
   producer onto them and keeps holding, one counted miss per tick, until a segment of
   the new epoch arrives (it starts from the resting pose, so nothing jumps);
3. the frame goes to ``tracker.step``; the tick's own compute time is measured against
   the period (the margin) and the robot's state is recorded.

Nothing the Gate did not approve reaches the tracker except the hold, which only brakes.
"""

from __future__ import annotations

import queue
import sys
import time
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from .. import defaults
from ..errors import ConfigError
from ..protocols import Segment
from .errors import TrackerError
from .producer import GateProducer, PlannedSegment
from .tracking import frame_of

SOURCE_GATE, SOURCE_HOLD = 0, 1


@dataclass
class SimResult:
    """What one closed-loop session did.

    Attributes:
        times: (F,) tick times, s.
        robot_q: (F, 7 + n) the robot's qpos after each tick (root_pos m, quat wxyz, joints rad).
        reference: (F, 7 + n) the frame sent to the tracker at each tick.
        source: (F,) int, 0 = an approved Gate segment, 1 = the deadline hold.
        item: (F,) int, index into ``played`` of the segment a tick came from (-1 for holds).
        tick_ms: (F,) compute time of each tick (frame selection + tracker step), ms.
        late_ms: (F,) how late each tick started against its wall deadline (real time only), ms.
        played: the PlannedSegments in the order they started playing.
        start_tick: (len(played),) tick at which each started.
        discarded: PlannedSegments dropped as stale (generated before a resync).
        miss_episodes: ``(start tick, ticks held)`` per deadline-miss episode.
        fell: the tracker reported a fall; ``fall_tick`` is its tick (or None).
        producer_error: the generator thread's exception as text, or None.
        period_s: the tick period, s. ``clock``: "realtime" or "virtual".
    """

    times: np.ndarray
    robot_q: np.ndarray
    reference: np.ndarray
    source: np.ndarray
    item: np.ndarray
    tick_ms: np.ndarray
    late_ms: np.ndarray
    played: List[PlannedSegment]
    start_tick: np.ndarray
    discarded: List[PlannedSegment]
    miss_episodes: List[tuple]
    fell: bool
    fall_tick: Optional[int]
    producer_error: Optional[str]
    period_s: float
    clock: str
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def deadline_misses(self) -> int:
        """Ticks at which no approved frame was available (each played a hold frame)."""
        return int(np.sum(self.source == SOURCE_HOLD))

    @property
    def success(self) -> bool:
        return not self.fell and self.producer_error is None

    @property
    def min_pelvis_height(self) -> float:
        return float(np.min(self.robot_q[:, 2])) if len(self.robot_q) else float("nan")

    @property
    def slack_s(self) -> np.ndarray:
        """(len(played),) how long each segment waited in the buffer before it was needed, s (>= 0).

        On the wall clock "needed" is when its first tick really ran (its nominal time plus how
        late the loop was), since the loop may lag behind its nominal tick times.
        """
        late = self.late_ms / 1e3 if self.clock == "realtime" and len(self.late_ms) else np.zeros(len(self.times))
        return np.asarray([self.times[k] + late[k] - p.ready_s for p, k in zip(self.played, self.start_tick)])


class ControlLoop:
    """Consume approved segments at ``fps``; hold (braking) and count a miss when none is ready.

    Args:
        producer: the :class:`GateProducer` or a
            :class:`~flowguard.sim.producer_process.ProcessGateProducer` (started and stopped by :meth:`run`).
        tracker: ``reset(q0)`` / ``step(frame)`` (see :mod:`flowguard.sim.tracking`).
        hold: a :class:`~flowguard.sim.hold.DecelerationHold`.
        seconds: simulated session length, s.
        wait_s: in virtual time, longest wall wait for the generator thread before a tick
            counts as a miss (a hung generator cannot stall the loop forever).
        stop_on_fall: end the session at the first fall.
        gil_switch_interval_s: Python's thread switch interval while the loop runs, s (restored
            afterwards; None leaves it alone): see ``defaults.SIM_GIL_SWITCH_INTERVAL_S``.
    """

    def __init__(self, producer: GateProducer, tracker, hold, *, seconds: float, wait_s: float = 10.0,
                 stop_on_fall: bool = True,
                 gil_switch_interval_s: Optional[float] = defaults.SIM_GIL_SWITCH_INTERVAL_S):
        if gil_switch_interval_s is not None and not 0 < gil_switch_interval_s <= 1:
            raise ConfigError(f"gil_switch_interval_s must be in (0, 1] s or None; got {gil_switch_interval_s!r}")
        self.gil_switch_interval_s = gil_switch_interval_s
        self.producer = producer
        self.tracker = tracker
        self.hold = hold
        self.seconds = float(seconds)
        self.wait_s = float(wait_s)
        self.stop_on_fall = stop_on_fall
        self._pending: Optional[PlannedSegment] = None

    def run(self) -> SimResult:
        clock = self.producer.clock
        fps = float(self.producer.fps)
        period = 1.0 / fps
        keep = max(int(self.producer.history_frames), 2)
        executed = self.producer.initial_history.tail(keep)
        n_ticks = int(round(self.seconds * fps))

        self.tracker.reset(frame_of(executed, executed.num_frames - 1))
        times, robot, ref, source, item_of, tick_ms, late_ms = [], [], [], [], [], [], []
        played, start_tick, discarded, episodes = [], [], [], []
        segment: Optional[Segment] = None
        index = 0
        hold_plan: Optional[Segment] = None  # while holding
        epoch = 0
        fell, fall_tick = False, None
        wall0 = time.perf_counter()
        self.producer.start()
        self.producer.prefill(self.wait_s * self.producer.queue.maxsize)
        clock.start()
        switch_before = sys.getswitchinterval()  # set inside the try's reach, so it is always restored
        if self.gil_switch_interval_s is not None:
            sys.setswitchinterval(self.gil_switch_interval_s)
        try:
            for k in range(n_ticks):
                t = k * period
                late = clock.wait_until(t)
                tick0 = time.perf_counter()
                frame_src = SOURCE_GATE
                if segment is not None and index < segment.num_frames:
                    frame, index = frame_of(segment, index), index + 1
                else:
                    nxt = None
                    if hold_plan is None or index >= hold_plan.num_frames:
                        nxt = self._next(t, epoch, discarded)
                    if nxt is not None:
                        segment, index, hold_plan = nxt.decision.executed, 0, None
                        played.append(nxt)
                        start_tick.append(k)
                        frame, index = frame_of(segment, 0), 1
                    else:  # deadline miss: brake and hold, fail closed
                        frame_src = SOURCE_HOLD
                        if hold_plan is None:
                            hold_plan = self.hold.plan(executed)
                            index = 0
                            rest = Segment.concat([executed, hold_plan]).tail(keep)
                            epoch = self.producer.resync(rest, (k + hold_plan.num_frames) * period)
                            segment = None
                            episodes.append([k, 0])
                        frame = frame_of(hold_plan, min(index, hold_plan.num_frames - 1))
                        index += 1
                        episodes[-1][1] += 1
                state = self.tracker.step(frame)
                q = np.asarray(getattr(state, "q", None), dtype=float)
                if q.shape != frame.shape:
                    raise TrackerError(f"tracker state q has shape {q.shape}; expected {frame.shape}")
                executed = _append(executed, frame, fps, keep)
                times.append(t)
                robot.append(q)
                ref.append(frame)
                source.append(frame_src)
                item_of.append(len(played) - 1 if frame_src == SOURCE_GATE else -1)
                tick_ms.append((time.perf_counter() - tick0) * 1e3)
                late_ms.append(late * 1e3)
                if bool(getattr(state, "fallen", False)) or not np.isfinite(q).all():
                    fell, fall_tick = True, k
                    if self.stop_on_fall:
                        break
        finally:
            self.producer.stop()
            sys.setswitchinterval(switch_before)
        err = self.producer.error
        dim = len(ref[0]) if ref else 0
        return SimResult(
            times=np.asarray(times), robot_q=np.asarray(robot).reshape(-1, dim), reference=np.asarray(ref).reshape(-1, dim),
            source=np.asarray(source, int), item=np.asarray(item_of, int), tick_ms=np.asarray(tick_ms),
            late_ms=np.asarray(late_ms), played=played, start_tick=np.asarray(start_tick, int), discarded=discarded,
            miss_episodes=[tuple(e) for e in episodes], fell=fell, fall_tick=fall_tick,
            producer_error=None if err is None else f"{type(err).__name__}: {err}",
            period_s=period, clock="virtual" if clock.virtual else "realtime", wall_s=time.perf_counter() - wall0,
        )

    def _next(self, t: float, epoch: int, discarded: list) -> Optional[PlannedSegment]:
        """The next segment of ``epoch`` available at loop time ``t``, or None (a miss)."""
        clock = self.producer.clock
        while True:
            item = self._pending
            self._pending = None
            if item is None:
                if self.producer.error is not None:
                    return None
                try:
                    if clock.virtual:  # wait for the thread in wall time; availability is judged below
                        item = self.producer.queue.get(timeout=self.wait_s)
                    else:
                        item = self.producer.queue.get_nowait()
                except queue.Empty:
                    return None
            if item.epoch != epoch:
                discarded.append(item)
                continue
            # Virtual time only: it would not have arrived yet. On the wall clock a queued segment
            # has arrived, however far this tick lags behind its nominal time t (comparing its wall
            # arrival time with a lagging tick's t called it "not yet", and held with a full buffer).
            if clock.virtual and item.ready_s > t + 1e-9:
                self._pending = item
                return None
            return item


def _append(executed: Segment, frame: np.ndarray, fps: float, keep: int) -> Segment:
    """The last ``keep`` executed frames after ``frame`` was sent."""
    last = Segment(frame[None, 7:], frame[None, :3], frame[None, 3:7], fps)
    return Segment.concat([executed, last]).tail(keep)
