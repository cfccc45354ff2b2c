"""One streaming session behind the Gate: :class:`GuardedGenerator` and its :class:`StreamState`.

A step runs Stage 1 on the prompt, the generator under its watchdog with this call's
Stage 2 probe, Stage 3 on the segment against the executed history, and on any
rejection or fault the fallback ladder (docs/gate.md). The Gate (:mod:`flowguard.gate`)
holds the stages and their settings; a session holds the executed history.

A step has two halves: :meth:`GuardedGenerator._begin` (Stage 1, the generator, Stage 3;
Stage 2's probes may still be computing on another core) and :meth:`GuardedGenerator._finish`
(Stage 2's reading, the verdict in the Gate's fixed order, the fallback). With ``lookahead``
the session begins the *next* step (same command, from the history this step would leave)
between the two halves, so on two cores the next generation runs while this step's probes
finish; a step whose prediction does not hold (a rejection, another command) is dropped
unexecuted and begun again. Decisions are the same as without lookahead.
"""

from __future__ import annotations

import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Callable, Optional, Tuple

import numpy as np

from .decision import Decision
from .errors import ConfigError, FlowguardError, StageTimeoutError
from .protocols import (Segment, StageResult, as_fps, has_velocity_field, restore_stream_state, same_fps, start_stream,
                        stream_state)
from .stages import _describe, _ms, instability_result, kinematic_result, kinematic_results_with_stop, semantic_result
from .watchdog import GeneratorWatchdog

if TYPE_CHECKING:
    from .gate import Gate


class _TimedHook:
    """The step's probe as the generator sees it: forwards every call and sums the time spent in it
    (a serial Stage 2 measures inside the call; the generator's own time excludes it)."""

    __slots__ = ("hook", "seconds")

    def __init__(self, hook):
        self.hook = hook
        self.seconds = 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.hook(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0


@dataclass
class _Begun:
    """A step whose first half ran (Stage 1, the generator, Stage 3); Stage 2's reading is still open.

    ``rejection`` is a verdict that needs no reading (Stage 1, a generator fault, a Gate error);
    otherwise ``problem`` (a protocol breach) and ``kinematic`` are applied after Stage 2's
    reading, in the Gate's order. ``after`` is the state this step leaves when accepted.
    """

    state: StreamState
    prompt: object
    command: object
    awaiting: bool
    t_start: float
    stages: dict
    probe: object = None
    rejection: Optional[StageResult] = None
    segment: Optional[Segment] = None
    generator_ms: float = 0.0
    problem: str = ""
    kinematic: Optional[StageResult] = None
    after: Optional[StreamState] = None
    begin_ms: float = 0.0
    screen_job: Optional[int] = None  # Stage 3 sent to the session's KinematicWorker, verdict not yet read
    stream_before: Optional[tuple] = None  # a lookahead step: the generator's stream state before it was begun


class _Rejection(Exception):
    """Internal: a stage said no; carries its StageResult."""

    def __init__(self, result: StageResult):
        super().__init__(result.reason)
        self.result = result


@dataclass(frozen=True)
class StreamState:
    """Where a streaming session stands between two steps.

    Attributes:
        history: the executed frames the next step continues from (at least the
            generator's ``history_frames`` and two frames for Stage 3's
            differences across the boundary).
        step: index of the next step.
        time_s: session time, s (executed frames / fps).
        awaiting: the prompt that was rejected, while the Gate runs the fallback
            command instead of it; None otherwise.
        retry_in: with ``after_rejection = "retry"`` after a non-semantic
            rejection, the fallback-command steps left before ``awaiting`` is
            tried again; None while awaiting a new command.
    """

    history: Segment
    step: int = 0
    time_s: float = 0.0
    awaiting: Optional[str] = None
    retry_in: Optional[int] = None


class GuardedGenerator:
    """A generator wrapped by a :class:`Gate`: one streaming session.

    Args:
        gate: the Gate.
        generator: the generator to guard.
        history: the starting frames (at the generator's fps); by default
            ``generator.initial_history()`` when it has one, else the nominal pose
            held for two frames.
        seed: base seed; step ``k`` samples with ``seed + k`` (reproducible).
        log: an optional :class:`~flowguard.decision_log.DecisionLog`.
        warm_up: run one discarded generation with the fallback command at
            construction, so that lazy initialisation (model kernels, Stage 2's
            ``method="auto"`` calibration) does not land inside the first
            real-time step.
        lookahead: begin the next step while this step's Stage 2 reading is computed
            (see the module docstring); None takes the Gate's ``lookahead``. Needs a
            Stage 2 monitor that measures beside the generator (``supports_lookahead``:
            the concurrent and process monitors) and a generator whose ``sample`` depends
            only on its arguments (the protocol).

    Attributes:
        monitor: this session's own Stage 2 monitor (None without Stage 2).
        budgets: the Gate's budgets with the generator default filled in.
    """

    def __init__(self, gate: Gate, generator, *, history: Optional[Segment] = None, seed: int = 0, log=None,
                 warm_up: bool = True, lookahead: Optional[bool] = None):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"seed must be an int >= 0; got {seed!r}")
        self.gate = gate
        self.generator = generator
        self.seed = int(seed)
        self.log = log
        self._check_compatible()
        # Read once: a generator that changes its promises mid-session cannot move the checks.
        self.history_frames = int(generator.history_frames)
        self.future_frames = int(generator.future_frames)
        self.fps = float(generator.fps)
        self.budgets = gate.budgets.for_generator(generator)
        self.monitor = gate.instability.fresh() if gate.instability is not None else None
        template = getattr(gate, "kinematic_worker", None)
        self.screen_worker = template.fresh() if template is not None else None
        self._screen_worker_warned = False
        if self.screen_worker is not None:
            self.screen_worker.start(gate.kinematic)  # builds while the session warms up; until then Stage 3 runs here
        lookahead = getattr(gate, "lookahead", False) if lookahead is None else lookahead
        if not isinstance(lookahead, bool):
            raise ConfigError(f"lookahead must be a bool; got {lookahead!r}")
        if lookahead and self.monitor is not None and not (getattr(self.monitor, "supports_lookahead", False) and all(
                callable(getattr(self.monitor, m, None)) for m in ("seal_step", "discard"))):
            raise ConfigError("lookahead needs a Stage 2 monitor that measures beside the generator "
                              "(ConcurrentInstabilityMonitor or ProcessInstabilityMonitor: [instability] worker)")
        # Without Stage 2 nothing runs beside the generator: beginning the next step early gains nothing.
        self.lookahead = bool(lookahead and self.monitor is not None)
        self._ahead: Optional[_Begun] = None
        self.lookahead_hits = 0  # steps whose generation had been begun during the previous step
        self.lookahead_misses = 0  # begun steps dropped (a rejection, another command, another state)
        self._embeddings: "OrderedDict[str, np.ndarray]" = OrderedDict()
        self._watchdog: Optional[GeneratorWatchdog] = None
        self._distrust = ""  # why the generator is not trusted until reset(); "" while it is
        self.state = StreamState(history=self._checked_history(history))
        # The fallback command must be ready before the session starts (this also loads the encoder).
        self._embed(self.gate.fallback.prompt)
        if warm_up:
            self.warm_up()
        start_stream(self.generator)  # after the warm-up sample: the stream's first sample is the first step's

    # -- set-up ------------------------------------------------------------------------------
    def _check_compatible(self) -> None:
        spec = self.gate.kinematic.spec
        names = list(getattr(self.generator, "joint_names", []))
        if names != list(spec.joint_names):
            raise ConfigError(
                f"generator joint_names ({len(names)} joints) do not match the robot of the kinematic screen "
                f"({len(spec.joint_names)} joints); reorder the generator's output to the URDF order"
            )
        for attr in ("history_frames", "future_frames", "fps"):
            if not hasattr(self.generator, attr):
                raise ConfigError(f"generator lacks {attr!r}: see flowguard.protocols.MotionGenerator")
        for attr, lower in (("history_frames", 0), ("future_frames", 1)):
            value = getattr(self.generator, attr)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lower:
                raise ConfigError(f"generator {attr} must be an int >= {lower}; got {value!r}")
        try:
            as_fps(self.generator.fps, "generator fps")
        except FlowguardError as exc:
            raise ConfigError(str(exc)) from exc
        dim = getattr(self.generator, "embedding_dim", None)
        if dim is not None and int(dim) != int(self.gate.encoder.dim):
            raise ConfigError(f"generator expects {dim}-d embeddings but the encoder {self.gate.encoder.name!r} gives {self.gate.encoder.dim}-d")
        if self.gate.instability is not None and not has_velocity_field(self.generator):
            raise ConfigError("Stage 2 is enabled but the generator has no velocity(z, u, cond); disable Stage 2 for it explicitly")

    def _checked_history(self, history: Optional[Segment]) -> Segment:
        if history is None:
            make = getattr(self.generator, "initial_history", None)
            if callable(make):
                history = make()
            else:
                fb = self.gate.fallback
                history = Segment.hold(fb.nominal_q, [0.0, 0.0, fb.nominal_root_height], [1.0, 0.0, 0.0, 0.0], 2,
                                       self.fps)
        if not isinstance(history, Segment) or history.num_frames == 0 or not history.is_finite():
            raise ConfigError("the starting history must be a finite flowguard Segment with at least one frame")
        if not same_fps(history.fps, self.fps):
            raise ConfigError(f"the starting history runs at {history.fps} fps; the generator at {self.fps}")
        history = Segment(history.joint_pos, history.root_pos, history.root_quat_wxyz, self.fps)
        if history.num_joints != len(self.gate.kinematic.spec.joint_names):
            raise ConfigError(f"the starting history has {history.num_joints} joints; the robot "
                              f"{len(self.gate.kinematic.spec.joint_names)}")
        return history

    def warm_up(self) -> None:
        """One discarded generation (fallback command, starting history), probed by Stage 2.

        Nothing is executed or logged and the session state is unchanged. A
        failure here is only a warning: every real step is still gated.
        """
        monitor = self.monitor
        history = self.state.history.tail(self.history_frames)
        try:
            probe = monitor.begin_step() if monitor is not None else None
            self.generator.sample(history, self._embed(self.gate.fallback.prompt), probe=probe, seed=self.seed)
        except Exception as exc:  # the real steps will reject whatever broke here
            warnings.warn(f"flowguard: generator warm-up failed ({_describe(exc)})", RuntimeWarning, stacklevel=2)
        finally:
            if monitor is not None:
                monitor.reset()

    def close(self) -> None:
        """Stop this session's worker processes (Stage 2's and Stage 3's), if any; idempotent.

        Their finalizers also stop them when the session is garbage-collected or the interpreter
        exits; this is for callers that end a session explicitly (``with gate.wrap(g) as s:``).
        """
        for part in (self.monitor, self.screen_worker):
            close = getattr(part, "close", None)
            if callable(close):
                close()

    def __enter__(self) -> "GuardedGenerator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def reset(self, history: Optional[Segment] = None) -> None:
        """Start a new session: new history, this session's monitor reset, the generator trusted again."""
        if self._distrust and self.gate.instability is not None:
            # An abandoned call may still be inside the old monitor: start from a fresh one.
            self.monitor = self.gate.instability.fresh()
        elif self.monitor is not None:
            self.monitor.reset()
        self._distrust = ""
        if self._ahead is not None and self.screen_worker is not None:
            self.screen_worker.discard(self._ahead.screen_job)
        self._ahead = None  # the monitor's reset abandons its probe
        self.state = StreamState(history=self._checked_history(history))
        start_stream(self.generator)

    # -- one step --------------------------------------------------------------------------------
    def step(self, prompt: str, state: Optional[StreamState] = None) -> Decision:
        """Run one step for ``prompt`` and return the decision (never raises for a fault).

        Args:
            prompt: the user's current command.
            state: the state to continue from; the guarded generator's own state
                by default. The new state is stored in ``self.state``.
        """
        state = state if state is not None else self.state
        begun = self._take_ahead(prompt, state)
        if begun is None:
            begun = self._begin(prompt, state)
        if self.lookahead and begun.after is not None:
            # Predict "accepted, same prompt": the next generation runs here while this step's
            # probes finish on the other core; it is dropped below if the prediction fails.
            before = self._stream_state()
            self._ahead = self._begin(prompt, begun.after)
            self._ahead.stream_before = before
        decision = self._finish(begun)
        if self._ahead is not None and self.state is not self._ahead.state:
            self._drop_ahead()
        return decision

    def _take_ahead(self, prompt, state: StreamState) -> Optional[_Begun]:
        """The step begun during the previous one, when it continues ``state`` with this prompt's command."""
        ahead, self._ahead = self._ahead, None
        if ahead is None:
            return None
        awaiting, command = self._command(prompt, state)
        if ahead.state is state and ahead.awaiting == awaiting and ahead.command == command:
            self.lookahead_hits += 1
            ahead.prompt = prompt
            return ahead
        self._ahead = ahead
        self._drop_ahead()
        return None

    def _drop_ahead(self) -> None:
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            self.lookahead_misses += 1
            # Nothing has sampled since it was begun: the generator forgets the dropped sample
            # (a prompt clock, say, reads as it would have without lookahead).
            try:
                restore_stream_state(self.generator, ahead.stream_before)
            except Exception as exc:  # its state is unknown now: not trusted until reset()
                self._distrust_generator(f"generator's restore_stream_state() raised {_describe(exc)}")
            if ahead.probe is not None and self.monitor is not None:
                self.monitor.discard(ahead.probe)
            if self.screen_worker is not None:
                self.screen_worker.discard(ahead.screen_job)

    def _stream_state(self) -> Optional[tuple]:
        """The generator's stream state (protocols.stream_state); a generator whose stream_state() raises is
        not trusted until reset() (the state a dropped step would have to restore is unknown)."""
        try:
            return stream_state(self.generator)
        except Exception as exc:
            self._distrust_generator(f"generator's stream_state() raised {_describe(exc)}")
            return None

    def _distrust_generator(self, reason: str) -> None:
        self._distrust = reason

    def _command(self, prompt, state: StreamState):
        """(awaiting, command): the fallback command runs while a rejected prompt is repeated."""
        awaiting = (state.awaiting is not None and prompt == state.awaiting
                    and not (state.retry_in is not None and state.retry_in <= 0))
        return awaiting, (self.gate.fallback.prompt if awaiting else prompt)

    def _begin(self, prompt, state: StreamState) -> _Begun:
        """The first half of a step: Stage 1, the generator (its probe sealed, not read) and Stage 3."""
        t_start = time.perf_counter()
        awaiting, command = self._command(prompt, state)
        begun = _Begun(state=state, prompt=prompt, command=command, awaiting=awaiting, t_start=t_start, stages={})
        try:
            embedding = self._stage_semantic(command, begun.stages)
            self._run_generator(embedding, begun)
            if begun.rejection is None:
                self._screen(begun)
        except _Rejection as rej:
            begun.rejection = rej.result
        except Exception as exc:  # a bug anywhere in the step still fails closed
            begun.rejection = StageResult("gate", "error", reason=f"unexpected error in the Gate: {_describe(exc)}")
        begun.begin_ms = _ms(t_start)
        return begun

    def _finish(self, begun: _Begun) -> Decision:
        """The second half: Stage 2's reading, the verdict in the Gate's order, the fallback, the log."""
        t0 = time.perf_counter()
        state, stages = begun.state, begun.stages
        rejection = begun.rejection
        segment: Optional[Segment] = None
        try:
            reading = self.monitor.end_step(begun.probe) if begun.probe is not None else None
            if rejection is None:
                segment = self._verdict(begun, reading, _ms(t0))
        except _Rejection as rej:
            rejection = rej.result
        except Exception as exc:  # a bug anywhere in the step still fails closed
            rejection = StageResult("gate", "error", reason=f"unexpected error in the Gate: {_describe(exc)}")
        finally:
            if self.screen_worker is not None:  # a verdict not read (an earlier stage rejected) is never read
                self.screen_worker.discard(begun.screen_job)
        if rejection is None and segment is not None:
            history = begun.after.history if begun.after is not None else \
                Segment.concat([state.history, segment]).tail(self._keep())
            decision_kw = dict(accepted=True, stage=None, reason="", executed=segment)
        else:
            if rejection is None:  # cannot happen: no segment without a verdict
                rejection = StageResult("gate", "error", reason="no segment and no verdict")
            stages[rejection.stage] = rejection
            executed, fb_result, kind = self._fallback(state)
            stages["fallback"] = fb_result
            try:
                history = Segment.concat([state.history, executed]).tail(self._keep())
            except Exception:  # cannot happen (the fallback runs at the history's rate); never crash the loop
                history = executed.tail(self._keep())
            decision_kw = dict(
                accepted=False, stage=rejection.stage, reason=rejection.reason, executed=executed,
                fallback=kind == "plan", held=kind in ("stop", "hold"), emergency=kind == "emergency",
            )
        decision = Decision(
            step=state.step, time_s=state.time_s, prompt=self._recorded(begun.prompt),
            command=self._recorded(begun.command), stages=stages, awaiting=begun.awaiting,
            total_ms=begun.begin_ms + _ms(t0), **decision_kw,
        )
        if decision.accepted and begun.after is not None:
            self.state = begun.after  # computed by _advance in _screen; the next step may have begun from it
        else:
            self.state = self._advance(state, accepted=decision.accepted, awaiting=decision.awaiting,
                                       stage=decision.stage, executed=decision.executed, prompt=begun.prompt,
                                       history=history)
        if self.log is not None:
            self.log.write(decision)
        return decision

    def _keep(self) -> int:
        return max(self.history_frames, 2)

    def _recorded(self, prompt) -> str:
        """The prompt as decisions record it: over-long prompts cut (the record says how long)."""
        text = prompt if isinstance(prompt, str) else repr(prompt)[:200]
        cap = self.gate.max_prompt_chars
        return text if len(text) <= cap else f"{text[:cap]}... ({len(text)} characters)"

    def _advance(self, state: StreamState, *, accepted: bool, awaiting: bool, stage: Optional[str],
                 executed: Segment, prompt, history: Segment) -> StreamState:
        """The state after a step that executed ``executed`` (accepted, or the fallback after ``stage`` rejected)."""
        waiting_for, retry_in = state.awaiting, state.retry_in
        if awaiting:  # a fallback-command step (whether or not it passed) counts towards a retry
            if retry_in is not None:
                retry_in -= 1
        elif accepted:
            waiting_for, retry_in = None, None
        else:
            waiting_for = prompt
            retry = self.gate.after_rejection == "retry" and stage != "semantic"
            retry_in = self.gate.retry_after_steps if retry else None
        return StreamState(
            history=history, step=state.step + 1,
            time_s=state.time_s + executed.num_frames / float(executed.fps),
            awaiting=waiting_for, retry_in=retry_in,
        )

    def _stage_semantic(self, command, stages: dict) -> np.ndarray:
        gate = self.gate
        t0 = time.perf_counter()
        if not isinstance(command, str):
            raise _Rejection(StageResult("semantic", "reject", latency_ms=_ms(t0),
                                         reason=f"prompt must be a string, got {type(command).__name__}"))
        if len(command) > gate.max_prompt_chars:
            raise _Rejection(StageResult("semantic", "reject", latency_ms=_ms(t0),
                                         reason=f"prompt of {len(command)} characters is over the "
                                                f"{gate.max_prompt_chars}-character limit"))
        try:
            embedding = self._embed(command)
        except Exception as exc:  # fail closed: any encoder failure is a rejection
            raise _Rejection(StageResult("semantic", "error", latency_ms=_ms(t0), reason=f"encoder failed: {_describe(exc)}"))
        if gate.semantic is None:
            if not np.isfinite(embedding).all():
                raise _Rejection(StageResult("semantic", "reject", latency_ms=_ms(t0), reason="non-finite text embedding"))
            stages["semantic"] = StageResult("semantic", "disabled", latency_ms=_ms(t0), reason="Stage 1 disabled by configuration")
            return embedding
        result = semantic_result(gate.semantic, embedding)
        result = replace(result, latency_ms=_ms(t0))
        if not result.passed:
            raise _Rejection(result)
        self._check_budget(result, self.budgets.semantic_ms)
        stages["semantic"] = result
        return embedding

    def _embed(self, command: str) -> np.ndarray:
        cached = self._embeddings.get(command)
        if cached is not None:
            self._embeddings.move_to_end(command)
            return cached
        out = np.asarray(self.gate.encoder.encode([command]))
        if out.dtype.kind not in "fiu":
            raise FlowguardError(f"encoder returned dtype {out.dtype}; expected real numbers")
        out = out.astype(np.float32)
        if out.ndim != 2 or out.shape[0] != 1:
            raise FlowguardError(f"encoder returned shape {out.shape} for one prompt; expected (1, {self.gate.encoder.dim})")
        embedding = out[0].copy()
        embedding.setflags(write=False)
        if np.isfinite(embedding).all() and self.gate.embedding_cache > 0:
            self._embeddings[command] = embedding
            while len(self._embeddings) > self.gate.embedding_cache:
                self._embeddings.popitem(last=False)
        return embedding

    def _run_generator(self, embedding: np.ndarray, begun: _Begun) -> None:
        """Call the generator with this step's probe; seal the probe when it returns (read in _finish)."""
        monitor, state = self.monitor, begun.state
        if self._distrust:
            raise _Rejection(StageResult("generator", "error", reason=f"{self._distrust} and is not trusted until reset()"))
        history = state.history.tail(self.history_frames)
        seed = self.seed + state.step
        begun.probe = monitor.begin_step() if monitor is not None else None
        hook = _TimedHook(begun.probe) if begun.probe is not None else None
        t0 = time.perf_counter()
        try:
            segment = self._call_generator(history, embedding, hook, seed)
        except StageTimeoutError as exc:
            self._distrust_generator("generator overran its budget earlier")
            raise _Rejection(StageResult("generator", "timeout", latency_ms=_ms(t0), reason=str(exc)))
        except Exception as exc:
            raise _Rejection(StageResult("generator", "error", latency_ms=_ms(t0), reason=f"generator raised {_describe(exc)}"))
        finally:
            # No hook call counts after the generator returned: a late one is never read.
            seal = getattr(monitor, "seal_step", None)
            if begun.probe is not None and callable(seal):
                seal(begun.probe)
        begun.generator_ms = max(_ms(t0) - 1e3 * (hook.seconds if hook is not None else 0.0), 0.0)
        if isinstance(segment, Segment):
            # A private copy first: every check below, Stage 3 and the tracker see these frames,
            # whatever the generator does to its own arrays later (views, ring buffers, threads).
            segment = Segment(segment.joint_pos, segment.root_pos, segment.root_quat_wxyz, segment.fps)
        begun.problem = _segment_problem(segment, self.future_frames, self.gate.kinematic.spec, state.history)
        if not begun.problem:
            # At the stream's exact rate (within FPS_RTOL of it), so joining it to the history cannot fail.
            begun.segment = Segment._of_checked(segment.joint_pos, segment.root_pos, segment.root_quat_wxyz,
                                                state.history.fps)

    def _screen(self, begun: _Begun) -> None:
        """Stage 3 on the segment against the executed history, and the state an acceptance leaves.

        With a :class:`~flowguard.kinematic_process.KinematicWorker` that can take it, the segment and
        its braking stop go to the worker and the verdict is read in :meth:`_verdict`; ``after`` is
        then the state an acceptance *would* leave (a lookahead step begun from it is dropped if the
        verdict is a rejection). Otherwise both are screened here.
        """
        if begun.segment is None:
            return
        worker = self.screen_worker
        if worker is not None and worker.dead and not self._screen_worker_warned:
            self._screen_worker_warned = True  # once: a configured worker that cannot help should be seen
            warnings.warn(f"flowguard: Stage 3 runs on the caller's thread from now on ({worker.dead})",
                          RuntimeWarning, stacklevel=4)
        if worker is not None and not worker.dead:
            stop = self._last_resort(begun.state.history, begun.segment)
            begun.screen_job = worker.submit(begun.segment, begun.state.history, stop[0] if stop is not None else None)
            if begun.screen_job is not None:
                begun.after = self._accepted_state(begun)
                return
        self._screen_here(begun)

    def _screen_here(self, begun: _Begun) -> None:
        state, segment = begun.state, begun.segment
        if segment is None:  # cannot happen: only a segment that kept the protocol is screened
            raise FlowguardError("Stage 3 asked to screen no segment")
        braking, before = self._last_resort(state.history, segment) or (None, None)
        begun.kinematic = _with_stop(*kinematic_results_with_stop(self.gate.kinematic, segment, state.history,
                                                                  braking, before))
        # A speculative ``after`` (computed when the segment went to the worker) is kept: a lookahead
        # step begun from it still continues this state.
        begun.after = (begun.after or self._accepted_state(begun)) if begun.kinematic.passed else None

    def _last_resort(self, history: Segment, segment: Segment) -> Optional[Tuple[Segment, Segment]]:
        """(the braking stop from ``segment``'s end, the two frames before it), or None when the
        fallback has no acceleration limits to brake with (see :func:`_with_stop`)."""
        if self.gate.fallback.a_max is None:
            return None
        head = Segment.concat([history.tail(2), segment])
        return self._stop(head, 2), head.tail(2)

    def _accepted_state(self, begun: _Begun) -> StreamState:
        segment = begun.segment
        if segment is None:  # cannot happen: only an accepted segment leaves a state
            raise FlowguardError("no segment to continue from")
        history = Segment.concat([begun.state.history, segment]).tail(self._keep())
        return self._advance(begun.state, accepted=True, awaiting=begun.awaiting, stage=None,
                             executed=segment, prompt=begun.prompt, history=history)

    def _screen_verdict(self, begun: _Begun) -> Optional[StageResult]:
        """Stage 3's verdict on the begun segment: the worker's, or screened here when it has none."""
        if begun.screen_job is not None:
            job, begun.screen_job = begun.screen_job, None
            answer = self.screen_worker.collect(job) if self.screen_worker is not None else None
            if answer is not None:
                begun.kinematic = _with_stop(*answer)
            else:  # late, dead or failed: Stage 3 runs here, as without a worker
                self._screen_here(begun)
        return begun.kinematic

    def _verdict(self, begun: _Begun, reading, wait_ms: float) -> Segment:
        """Stage 2's reading, then the generator's budget and protocol, then Stage 3 (raises _Rejection).

        ``wait_ms``: how long taking the reading waited. A lookahead step's reading was computed
        while the next step was generated, so its latency (probe to reading taken) includes that
        generation; its budget is checked on the wait, the part on the critical path.
        """
        stages = begun.stages
        if self.monitor is not None:
            result = instability_result(reading, self.monitor.tau_stab)
            if not result.passed:
                raise _Rejection(result)
            self._check_budget(replace(result, latency_ms=wait_ms) if self.lookahead else result,
                               self.budgets.instability_ms)
            stages["instability"] = result
        else:
            stages["instability"] = StageResult("instability", "disabled", reason="Stage 2 disabled by configuration")
        gen = StageResult("generator", "pass", latency_ms=begun.generator_ms)
        self._check_budget(gen, self.budgets.generator_ms)
        if begun.problem:
            raise _Rejection(replace(gen, status="reject", reason=begun.problem))
        stages["generator"] = gen
        result = self._screen_verdict(begun)
        if result is None or begun.segment is None:
            raise _Rejection(StageResult("kinematic", "error", reason="Stage 3 did not run on the segment"))
        if not result.passed:
            raise _Rejection(result)
        self._check_budget(result, self.budgets.kinematic_ms)
        stages["kinematic"] = result
        return begun.segment

    def _call_generator(self, history, embedding, probe, seed) -> Segment:
        budget = self.budgets.generator_ms
        if self._watchdog is None:
            self._watchdog = GeneratorWatchdog()
        try:
            return self._watchdog.call(lambda: self.generator.sample(history, embedding, probe=probe, seed=seed),
                                       budget / 1e3)
        except TimeoutError:
            # Abandon the worker and never call the generator again in this session, so a late
            # result cannot leak into a later step (its probe is closed by the caller).
            self._watchdog.close()
            self._watchdog = None
            raise StageTimeoutError("generator", f"generator did not return within its {budget:.1f} ms budget") from None

    def _stop(self, history: Segment, hold_frames: int) -> Segment:
        """Brake every joint at the full acceleration limits from the end of ``history``, then hold."""
        q0 = history.joint_pos[-1]
        v0 = (q0 - history.joint_pos[-2]) * history.fps if history.num_frames >= 2 else np.zeros_like(q0)
        brake = self.gate.fallback.braking(q0, v0, history.fps, fraction=1.0)
        rest = brake[-1] if brake.shape[0] else q0
        joints = np.concatenate([brake, np.repeat(rest[None], hold_frames, 0)]).astype(np.float64, copy=False)
        n = joints.shape[0]
        # New float64 arrays computed from a Segment's: no copies and checks again (every step
        # builds this stop for Stage 3; a non-finite one would fail Stage 3's own checks).
        return Segment._of_checked(joints, np.repeat(history.root_pos[-1:], n, 0),
                                   np.repeat(history.root_quat_wxyz[-1:], n, 0), history.fps, {"fallback": "stop"})

    def _check_budget(self, result: StageResult, budget: Optional[float]) -> None:
        if budget is not None and not result.latency_ms <= budget:
            raise _Rejection(replace(result, status="timeout",
                                     reason=f"{result.stage} took {result.latency_ms:.2f} ms, over its {budget:.2f} ms budget"))

    # -- fallback --------------------------------------------------------------------------------
    def _fallback(self, state: StreamState):
        """What runs instead: ``(segment, StageResult, kind)``, kind "plan", "stop", "hold" or "emergency".

        Candidates in order, each screened by Stage 3 against the executed history:
        the fallback plan (brake at ``limit_fraction`` of the acceleration limits, then
        the nominal pose), the same braking at the full limits, a braking stop held in
        place, an instant hold. The first that passes runs. When none does, the
        full-limit stop runs with ``emergency=True`` (nothing safer exists).
        """
        t0 = time.perf_counter()
        fb = self.gate.fallback
        history = state.history
        frames = self.future_frames
        tried = []
        first_unsafe: Optional[Segment] = None

        candidates = (
            ("plan", lambda: fb.plan(history)),
            ("plan", lambda: fb.plan(history, brake_fraction=1.0)),
            ("stop", lambda: self._stop(history, frames)),
            ("hold", lambda: Segment.hold(history.joint_pos[-1], history.root_pos[-1], history.root_quat_wxyz[-1],
                                          frames, history.fps)),
        )
        for kind, make in candidates:
            try:
                segment = make()
            except Exception as exc:
                tried.append(f"{kind}: {_describe(exc)}")
                continue
            screened = kinematic_result(self.gate.kinematic, segment, history, "fallback")
            if screened.passed:
                note = "" if not tried else (
                    f"fallback plan failed Stage 3 ({'; '.join(tried)}); "
                    + ("holding the last safe frame" if kind == "hold" else
                       "braking to rest and holding" if kind == "stop" else "braking at the full limits"))
                return segment, replace(screened, latency_ms=_ms(t0), reason=note), kind
            tried.append(f"{kind}: {screened.reason}")
            if first_unsafe is None and kind == "stop":
                first_unsafe = segment
        if first_unsafe is None:  # even the stop could not be built (e.g. no finite history): hold
            first_unsafe = Segment.hold(history.joint_pos[-1], history.root_pos[-1], history.root_quat_wxyz[-1],
                                        frames, history.fps)
        return first_unsafe, StageResult("fallback", "error", latency_ms=_ms(t0), reason=(
            "no fallback passes Stage 3 from the executed state; emergency stop required ("
            + "; ".join(tried) + ")")), "emergency"

    # -- a session -------------------------------------------------------------------------------
    def run(self, prompts, seconds: Optional[float] = None, *, steps: Optional[int] = None,
            callback: Optional[Callable[[Decision], None]] = None) -> list:
        """A streaming session.

        Args:
            prompts: the command schedule: a list of ``(start_s, prompt)`` pairs
                (each prompt holds until the next start), a list of prompts (one
                per step, the last one repeated), or ``f(step, time_s) -> prompt``.
            seconds: stop once this much motion has been executed (finite, >= 0).
            steps: stop after this many steps (one of ``seconds``/``steps`` is needed).
            callback: called with each decision as it is made.

        Returns:
            The list of decisions.
        """
        if seconds is None and steps is None:
            raise ConfigError("run() needs seconds= or steps=")
        if seconds is not None and (isinstance(seconds, bool) or not np.isfinite(seconds) or seconds < 0):
            raise ConfigError(f"run() seconds must be a finite number >= 0; got {seconds!r}")
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0):
            raise ConfigError(f"run() steps must be an int >= 0; got {steps!r}")
        schedule = _schedule(prompts)
        decisions = []
        while (steps is None or len(decisions) < steps) and (seconds is None or self.state.time_s < seconds):
            decision = self.step(schedule(self.state.step, self.state.time_s))
            decisions.append(decision)
            if callback is not None:
                callback(decision)
        return decisions


def _schedule(prompts) -> Callable[[int, float], str]:
    if callable(prompts):
        return prompts
    items = list(prompts)
    if not items:
        raise ConfigError("run() needs at least one prompt")
    if all(isinstance(p, str) for p in items):
        return lambda step, t: items[min(step, len(items) - 1)]
    pairs = sorted((float(t0), str(p)) for t0, p in items)

    def at(step: int, t: float) -> str:
        current = pairs[0][1]
        for t0, p in pairs:
            if t + 1e-9 >= t0:
                current = p
        return current

    return at


def _with_stop(result: StageResult, stop: Optional[StageResult]) -> StageResult:
    """Stage 3's verdict on a segment given the verdict on the braking stop from its end (None: not screened).

    A segment is only accepted when the fallback's last resort, braking at the full acceleration
    limits and holding (two hold frames: the rest of a hold repeats them), passes Stage 3 (limits
    and self-collision) from the state it ends in; otherwise a fault at the next step would leave
    nothing safe to run.
    """
    if result.passed and stop is not None and not stop.passed:
        return replace(result, status="reject", score=1.0,
                       reason=f"no safe stop from the segment's last state (braking at the full limits: {stop.reason})")
    return result


def _segment_problem(segment, future_frames: int, spec, history: Segment) -> str:
    """Why a generated segment breaks the protocol ("" when it does not)."""
    if not isinstance(segment, Segment):
        return f"generator returned {type(segment).__name__}, not a flowguard Segment"
    if segment.num_joints != len(spec.joint_names):
        return f"generated segment has {segment.num_joints} joints; the robot has {len(spec.joint_names)}"
    if segment.num_frames != future_frames:
        return f"generated segment has {segment.num_frames} frames; the generator promised {future_frames}"
    if not same_fps(segment.fps, history.fps):
        return f"generated segment at {segment.fps!r} fps; the stream runs at {history.fps!r} fps"
    if not segment.is_finite():
        return "generated segment holds NaN or inf"
    return ""
