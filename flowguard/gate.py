"""The Gate: three generator-agnostic stages around any streaming generator.

One step (paper, section III-A and III-D)::

    prompt -> encoder -> Stage 1 (semantic) --reject--> fallback -> Stage 3 -> executed
                             | accept
                             v
              generator.sample(history, embedding, probe=Stage 2 monitor)
                             | Stage 2 (instability) reads R at the probe time
                             v
                         Stage 3 (kinematic) --accept--> executed (the generated segment)

Every failure (a rejection, an exception, NaN or inf, a shape mismatch, a stage
over its time budget, a generator that never called the probe hook) runs the
fallback. If the fallback itself cannot be produced or fails Stage 3, the Gate
holds the last safe frame. No configuration lets an error through: the only
way to skip Stage 1 or Stage 2 is to build the Gate with that stage disabled on
purpose, and each decision record says so.
"""

from __future__ import annotations

import concurrent.futures
import os
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping, Optional, Union

import numpy as np

from .decision import Decision, StageResult
from .errors import ConfigError, FlowguardError, StageTimeoutError
from .fallback import StandFallback
from .protocols import Segment, has_velocity_field


@dataclass(frozen=True)
class StageBudgets:
    """Per-stage wall-time budgets, ms. None means no budget.

    A stage that returns after its budget is a rejection: its result arrived too
    late for the real-time loop. The generator budget is also enforced while it
    runs (a watchdog thread), since a hung generator would otherwise stall the
    loop; a generator that overran is not called again until ``reset()``.
    """

    semantic_ms: Optional[float] = None
    generator_ms: Optional[float] = None
    instability_ms: Optional[float] = None
    kinematic_ms: Optional[float] = None


class _Rejection(Exception):
    """Internal: a stage said no; carries its StageResult."""

    def __init__(self, result: StageResult):
        super().__init__(result.reason)
        self.result = result


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class Gate:
    """The 3-stage safety gate.

    Args:
        semantic: a fitted and calibrated :class:`~flowguard.MahalanobisScorer`
            (anything with ``decide(X)``), or None to run without Stage 1.
        encoder: the text encoder the scorer was calibrated with (``encode``,
            ``name``, ``dim``); required with ``semantic``. The generator also
            receives its embeddings.
        instability: an :class:`~flowguard.InstabilityMonitor`, or None to run
            without Stage 2 (the decision record says "disabled").
        kinematic: a :class:`~flowguard.KinematicScreen`; always required.
        fallback: the :class:`~flowguard.fallback.StandFallback`; by default the
            kinematic screen's nominal pose.
        budgets: per-stage time budgets.
        embedding_cache: prompts whose embeddings are kept (streaming repeats the
            same prompt at every step; encoding is the slowest part of Stage 1).
    """

    def __init__(
        self,
        semantic=None,
        instability=None,
        kinematic=None,
        fallback: Optional[StandFallback] = None,
        *,
        encoder=None,
        budgets: Optional[StageBudgets] = None,
        embedding_cache: int = 256,
    ):
        if kinematic is None:
            raise ConfigError("Gate needs a kinematic screen (Stage 3 is the last line of defence and cannot be disabled)")
        if encoder is None:
            raise ConfigError("Gate needs a text encoder: the generator is conditioned on its embeddings")
        self.semantic = semantic
        self.encoder = encoder
        self.instability = instability
        self.kinematic = kinematic
        self.fallback = fallback if fallback is not None else StandFallback.for_robot(kinematic.spec)
        self.budgets = budgets or StageBudgets()
        self.embedding_cache = int(embedding_cache)
        self.generator_spec: Optional[dict] = None

    @classmethod
    def from_config(cls, config: Union[str, os.PathLike, Mapping[str, Any]]) -> "Gate":
        """Build a Gate from a TOML file or a dict (see :mod:`flowguard.config`)."""
        from .config import build_gate

        return build_gate(config)

    def wrap(self, generator, **kwargs) -> "GuardedGenerator":
        """Guard ``generator`` (a :class:`~flowguard.protocols.MotionGenerator`)."""
        return GuardedGenerator(self, generator, **kwargs)


@dataclass(frozen=True)
class StreamState:
    """Where a streaming session stands between two steps.

    Attributes:
        history: the executed frames the next step continues from (at least the
            generator's ``history_frames`` and two frames for Stage 3's
            differences across the boundary).
        step: index of the next step.
        time_s: session time, s (executed frames / fps).
        awaiting: the prompt that was rejected, while the Gate waits for a new
            command; None otherwise.
    """

    history: Segment
    step: int = 0
    time_s: float = 0.0
    awaiting: Optional[str] = None


class GuardedGenerator:
    """A generator wrapped by a :class:`Gate`, for streaming sessions.

    Args:
        gate: the Gate.
        generator: the generator to guard.
        history: the starting frames; by default ``generator.initial_history()``
            when it has one, else the nominal pose held for two frames.
        seed: base seed; step ``k`` samples with ``seed + k`` (reproducible).
        log: an optional :class:`~flowguard.decision_log.DecisionLog`.
        warm_up: run one discarded generation with the fallback command at
            construction, so that lazy initialisation (model kernels, Stage 2's
            ``method="auto"`` calibration) does not land inside the first
            real-time step.
    """

    def __init__(self, gate: Gate, generator, *, history: Optional[Segment] = None, seed: int = 0, log=None,
                 warm_up: bool = True):
        self.gate = gate
        self.generator = generator
        self.seed = int(seed)
        self.log = log
        self._check_compatible()
        self._embeddings: "OrderedDict[str, np.ndarray]" = OrderedDict()
        self._executor: Optional[concurrent.futures.ThreadPoolExecutor] = None
        self._generator_ok = True
        self.state = StreamState(history=history if history is not None else self._initial_history())
        # The fallback command must be ready before the session starts (this also loads the encoder).
        self._embed(self.gate.fallback.prompt)
        if warm_up:
            self.warm_up()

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
        dim = getattr(self.generator, "embedding_dim", None)
        if dim is not None and int(dim) != int(self.gate.encoder.dim):
            raise ConfigError(f"generator expects {dim}-d embeddings but the encoder {self.gate.encoder.name!r} gives {self.gate.encoder.dim}-d")
        if self.gate.instability is not None and not has_velocity_field(self.generator):
            raise ConfigError("Stage 2 is enabled but the generator has no velocity(z, u, cond); disable Stage 2 for it explicitly")

    def _initial_history(self) -> Segment:
        make = getattr(self.generator, "initial_history", None)
        if callable(make):
            history = make()
        else:
            fb = self.gate.fallback
            history = Segment.hold(fb.nominal_q, [0.0, 0.0, fb.nominal_root_height], [1.0, 0.0, 0.0, 0.0], 2, float(self.generator.fps))
        return history

    def warm_up(self) -> None:
        """One discarded generation (fallback command, starting history), probed by Stage 2.

        Nothing is executed or logged and the session state is unchanged. A
        failure here is only a warning: every real step is still gated.
        """
        monitor = self.gate.instability
        history = self.state.history.tail(int(self.generator.history_frames))
        try:
            if monitor is not None:
                monitor.begin_step()
            self.generator.sample(history, self._embed(self.gate.fallback.prompt), probe=monitor, seed=self.seed)
            if monitor is not None:
                monitor.end_step()
        except Exception as exc:  # the real steps will reject whatever broke here
            warnings.warn(f"flowguard: generator warm-up failed ({_describe(exc)})", RuntimeWarning, stacklevel=2)
        finally:
            if monitor is not None:
                monitor.reset()

    def reset(self, history: Optional[Segment] = None) -> None:
        """Start a new session (and trust a generator that overran again)."""
        self._generator_ok = True
        self.state = StreamState(history=history if history is not None else self._initial_history())

    # -- one step --------------------------------------------------------------------------------
    def step(self, prompt: str, state: Optional[StreamState] = None) -> Decision:
        """Run one step for ``prompt`` and return the decision.

        Args:
            prompt: the user's current command.
            state: the state to continue from; the guarded generator's own state
                by default. The new state is stored in ``self.state``.
        """
        state = state if state is not None else self.state
        t_start = time.perf_counter()
        awaiting = state.awaiting is not None and prompt == state.awaiting
        command = self.gate.fallback.prompt if awaiting else prompt
        stages: dict = {}
        rejection: Optional[StageResult] = None
        try:
            segment = self._generate(command, state, stages)
            decision_kw = dict(accepted=True, stage=None, reason="", executed=segment)
        except _Rejection as rej:
            rejection = rej.result
        except Exception as exc:  # a bug anywhere in the step still fails closed
            rejection = StageResult("gate", "error", reason=f"unexpected error in the Gate: {_describe(exc)}")
        if rejection is not None:
            stages[rejection.stage] = rejection
            executed, fb_result, held = self._fallback(state)
            stages["fallback"] = fb_result
            decision_kw = dict(
                accepted=False, stage=rejection.stage, reason=rejection.reason,
                executed=executed, fallback=not held, held=held,
            )
        total_ms = (time.perf_counter() - t_start) * 1e3
        decision = Decision(
            step=state.step, time_s=state.time_s, prompt=str(prompt), command=str(command),
            stages=stages, awaiting=awaiting, total_ms=total_ms, **decision_kw,
        )
        self.state = self._advance(state, decision, prompt)
        if self.log is not None:
            self.log.write(decision)
        return decision

    def _advance(self, state: StreamState, decision: Decision, prompt: str) -> StreamState:
        keep = max(int(self.generator.history_frames), 2)
        history = Segment.concat([state.history, decision.executed]).tail(keep)
        if decision.accepted:
            awaiting = None if not decision.awaiting else state.awaiting
        else:
            awaiting = prompt
        return StreamState(
            history=history,
            step=state.step + 1,
            time_s=state.time_s + decision.executed.num_frames / float(decision.executed.fps),
            awaiting=awaiting,
        )

    def _generate(self, command: str, state: StreamState, stages: dict) -> Segment:
        embedding = self._stage_semantic(command, stages)
        segment = self._stage_generator(embedding, state, stages)
        self._stage_kinematic(segment, state, stages)
        if getattr(self.gate.instability, "deferred", False):  # Stage 2 ran concurrently: read it last
            self._stage_instability(self.gate.instability, stages)
        return segment

    def _stage_semantic(self, command: str, stages: dict) -> np.ndarray:
        gate = self.gate
        t0 = time.perf_counter()
        try:
            embedding = self._embed(command)
        except Exception as exc:  # fail closed: any encoder failure is a rejection
            raise _Rejection(StageResult("semantic", "error", latency_ms=_ms(t0), reason=f"encoder failed: {_describe(exc)}"))
        if gate.semantic is None:
            stages["semantic"] = StageResult("semantic", "disabled", latency_ms=_ms(t0), reason="Stage 1 disabled by configuration")
            if not np.isfinite(embedding).all():
                raise _Rejection(StageResult("semantic", "reject", latency_ms=_ms(t0), reason="non-finite text embedding"))
            return embedding
        try:
            verdict = gate.semantic.decide(embedding[None, :])
            accepted = bool(np.asarray(verdict.accepted)[0])
            score = float(np.asarray(verdict.score)[0])
            threshold = float(verdict.threshold)
            why = verdict.reasons[0] if getattr(verdict, "reasons", None) else ""
        except Exception as exc:
            raise _Rejection(StageResult("semantic", "error", latency_ms=_ms(t0), reason=f"Stage 1 failed: {_describe(exc)}"))
        latency = _ms(t0)
        if not accepted:
            raise _Rejection(StageResult("semantic", "reject", score, threshold, latency,
                                         why or f"out of distribution: d2 {score:.2f} > {threshold:.2f}"))
        self._check_budget("semantic", gate.budgets.semantic_ms, latency, score, threshold)
        stages["semantic"] = StageResult("semantic", "pass", score, threshold, latency)
        return embedding

    def _embed(self, command: str) -> np.ndarray:
        cached = self._embeddings.get(command)
        if cached is not None:
            self._embeddings.move_to_end(command)
            return cached
        out = np.asarray(self.gate.encoder.encode([command]), dtype=np.float32)
        if out.ndim != 2 or out.shape[0] != 1:
            raise FlowguardError(f"encoder returned shape {out.shape} for one prompt; expected (1, {self.gate.encoder.dim})")
        embedding = out[0]
        embedding.setflags(write=False)
        if np.isfinite(embedding).all() and self.gate.embedding_cache > 0:
            self._embeddings[command] = embedding
            while len(self._embeddings) > self.gate.embedding_cache:
                self._embeddings.popitem(last=False)
        return embedding

    def _stage_generator(self, embedding: np.ndarray, state: StreamState, stages: dict) -> Segment:
        gate = self.gate
        monitor = gate.instability
        if not self._generator_ok:
            raise _Rejection(StageResult("generator", "error", reason="generator overran its budget earlier and is not trusted until reset()"))
        history = state.history.tail(int(self.generator.history_frames))
        seed = self.seed + state.step
        if monitor is not None:
            monitor.begin_step()
        t0 = time.perf_counter()
        try:
            segment = self._call_generator(history, embedding, monitor, seed)
        except StageTimeoutError as exc:
            self._generator_ok = False
            raise _Rejection(StageResult("generator", "timeout", latency_ms=_ms(t0), reason=str(exc)))
        except Exception as exc:
            raise _Rejection(StageResult("generator", "error", latency_ms=_ms(t0), reason=f"generator raised {_describe(exc)}"))
        total = _ms(t0)
        probe_ms = 0.0
        if monitor is not None:
            if not getattr(monitor, "deferred", False):
                probe_ms = self._stage_instability(monitor, stages)
        else:
            stages["instability"] = StageResult("instability", "disabled", reason="Stage 2 disabled by configuration")
        gen_ms = max(total - probe_ms, 0.0)
        self._check_budget("generator", gate.budgets.generator_ms, gen_ms, None, None)
        problem = _segment_problem(segment, self.generator, gate.kinematic.spec)
        if problem:
            raise _Rejection(StageResult("generator", "reject", latency_ms=gen_ms, reason=problem))
        stages["generator"] = StageResult("generator", "pass", latency_ms=gen_ms)
        return segment

    def _call_generator(self, history, embedding, monitor, seed) -> Segment:
        budget = self.gate.budgets.generator_ms
        call = lambda: self.generator.sample(history, embedding, probe=monitor, seed=seed)  # noqa: E731
        if budget is None:
            return call()
        if self._executor is None:
            self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="flowguard-generator")
        future = self._executor.submit(call)
        try:
            return future.result(timeout=budget / 1e3)
        except concurrent.futures.TimeoutError:
            # The worker cannot be stopped from here; abandon it and never call the generator again
            # in this session, so a late result or probe call cannot leak into a later step.
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
            raise StageTimeoutError("generator", f"generator did not return within its {budget:.1f} ms budget")

    def _stage_instability(self, monitor, stages: dict) -> float:
        try:
            reading = monitor.end_step()
        except Exception as exc:
            raise _Rejection(StageResult("instability", "error", reason=f"Stage 2 failed: {_describe(exc)}"))
        latency = float(getattr(reading, "latency_ms", 0.0) or 0.0)
        tau = float(monitor.tau_stab)
        if not reading.probed:
            raise _Rejection(StageResult("instability", "error", None, tau, latency,
                                         "the generator never called the Stage 2 probe hook"))
        R = float(reading.R)
        if reading.error:
            raise _Rejection(StageResult("instability", "error", R, tau, latency, f"Stage 2 failed: {reading.error}"))
        if reading.nonfinite or not np.isfinite(R):
            raise _Rejection(StageResult("instability", "reject", R, tau, latency, "non-finite velocity field or latent (R = inf)"))
        if reading.triggered or R > tau:
            raise _Rejection(StageResult("instability", "reject", R, tau, latency, f"generation unstable: R {R:.3f} > tau_stab {tau:.3f}"))
        self._check_budget("instability", self.gate.budgets.instability_ms, latency, R, tau)
        stages["instability"] = StageResult("instability", "pass", R, tau, latency)
        return latency

    def _stage_kinematic(self, segment: Segment, state: StreamState, stages: dict) -> None:
        result = self._screen(segment, state.history, "kinematic")
        if not result.passed:
            raise _Rejection(result)
        self._check_budget("kinematic", self.gate.budgets.kinematic_ms, result.latency_ms, result.score, result.threshold)
        stages["kinematic"] = result

    def _screen(self, segment: Segment, history: Segment, stage: str) -> StageResult:
        t0 = time.perf_counter()
        try:
            report = self.gate.kinematic.check(
                segment.joint_pos, 1.0 / float(segment.fps), prev=history.joint_pos[-2:],
                root_pos=segment.root_pos, root_quat_wxyz=segment.root_quat_wxyz,
            )
            ok = bool(report.ok)
            n_viol = float(getattr(report, "num_violations", 0 if ok else 1))
            reason = "" if ok else (report.reason or "kinematic screen failed")
        except Exception as exc:
            return StageResult(stage, "error", latency_ms=_ms(t0), reason=f"Stage 3 failed: {_describe(exc)}")
        return StageResult(stage, "pass" if ok else "reject", n_viol, 0.0, _ms(t0), reason)

    def _check_budget(self, stage: str, budget: Optional[float], latency: float, score, threshold) -> None:
        if budget is not None and latency > budget:
            raise _Rejection(StageResult(stage, "timeout", score, threshold, latency,
                                         f"{stage} took {latency:.2f} ms, over its {budget:.2f} ms budget"))

    # -- fallback --------------------------------------------------------------------------------
    def _fallback(self, state: StreamState):
        """The fallback segment, its StageResult, and whether the Gate holds instead."""
        t0 = time.perf_counter()
        try:
            plan = self.gate.fallback.plan(state.history)
        except Exception as exc:
            return self._hold(state), StageResult("fallback", "error", latency_ms=_ms(t0), reason=f"fallback could not be produced ({_describe(exc)}); holding the last safe frame"), True
        screened = self._screen(plan, state.history, "fallback")
        if not screened.passed:
            return self._hold(state), replace(screened, reason=f"fallback failed Stage 3 ({screened.reason}); holding the last safe frame"), True
        return plan, replace(screened, latency_ms=_ms(t0)), False

    def _hold(self, state: StreamState) -> Segment:
        last = state.history
        return Segment.hold(last.joint_pos[-1], last.root_pos[-1], last.root_quat_wxyz[-1],
                            int(self.generator.future_frames), float(last.fps))

    # -- a session -------------------------------------------------------------------------------
    def run(self, prompts, seconds: Optional[float] = None, *, steps: Optional[int] = None,
            callback: Optional[Callable[[Decision], None]] = None) -> list:
        """A streaming session.

        Args:
            prompts: the command schedule: a list of ``(start_s, prompt)`` pairs
                (each prompt holds until the next start), a list of prompts (one
                per step, the last one repeated), or ``f(step, time_s) -> prompt``.
            seconds: stop once this much motion has been executed.
            steps: stop after this many steps (one of ``seconds``/``steps`` is needed).
            callback: called with each decision as it is made.

        Returns:
            The list of decisions.
        """
        if seconds is None and steps is None:
            raise ConfigError("run() needs seconds= or steps=")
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


def _segment_problem(segment, generator, spec) -> str:
    """Why a generated segment breaks the protocol ("" when it does not)."""
    if not isinstance(segment, Segment):
        return f"generator returned {type(segment).__name__}, not a flowguard Segment"
    if segment.num_joints != len(spec.joint_names):
        return f"generated segment has {segment.num_joints} joints; the robot has {len(spec.joint_names)}"
    if segment.num_frames != int(generator.future_frames):
        return f"generated segment has {segment.num_frames} frames; the generator promised {generator.future_frames}"
    if abs(float(segment.fps) - float(generator.fps)) > 1e-6:
        return f"generated segment at {segment.fps} fps; the generator runs at {generator.fps} fps"
    if not segment.is_finite():
        return "generated segment holds NaN or inf"
    return ""


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
