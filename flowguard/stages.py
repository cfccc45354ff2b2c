"""Each stage role's verdict as the one result type the Gate composes, :class:`StageResult`.

The Gate never reads a stage's own result type: these three functions turn a
:class:`~flowguard.protocols.SemanticStage` verdict, an
:class:`~flowguard.protocols.InstabilityStage` reading and a
:class:`~flowguard.protocols.KinematicStage` report into a ``StageResult``
(status, score, threshold, latency in ms, reason). Anything a stage returns that
cannot be read is an "error", never a pass.
"""

from __future__ import annotations

import time
from typing import Optional, Tuple

import numpy as np

from .protocols import KinematicStage, SemanticStage, Segment, StageResult


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def semantic_result(stage: SemanticStage, embedding: np.ndarray) -> StageResult:
    """Stage 1 on one (D,) embedding: "pass" or "reject" with d^2 and its threshold, or "error"."""
    t0 = time.perf_counter()
    try:
        verdict = stage.decide(embedding[None, :])
        accepted = np.asarray(verdict.accepted)
        if accepted.dtype != np.bool_ or accepted.shape != (1,):
            raise TypeError(f"decide() returned accepted of dtype {accepted.dtype} shape {accepted.shape}; expected (1,) bool")
        score = float(np.asarray(verdict.score, dtype=np.float64)[0])
        threshold = float(verdict.threshold)
        why = verdict.reasons[0] if getattr(verdict, "reasons", None) else ""
    except Exception as exc:  # fail closed: a stage that cannot answer rejects
        return StageResult("semantic", "error", latency_ms=_ms(t0), reason=f"Stage 1 failed: {_describe(exc)}")
    latency = _ms(t0)
    if not bool(accepted[0]) or not np.isfinite(score) or not score <= threshold:
        return StageResult("semantic", "reject", score, threshold, latency,
                           why or f"out of distribution: d2 {score:.2f} > {threshold:.2f}")
    return StageResult("semantic", "pass", score, threshold, latency)


def instability_result(reading, tau_stab: float) -> StageResult:
    """Stage 2's reading of one step: "pass" only when probed, finite, error-free and ``R <= tau_stab``."""
    try:
        latency = float(getattr(reading, "latency_ms", 0.0) or 0.0)
        tau = float(tau_stab)
        if not reading.probed:
            return StageResult("instability", "error", None, tau, latency,
                               f"the generator never called the Stage 2 probe hook for this call ({reading.reason})"
                               if getattr(reading, "reason", "") else "the generator never called the Stage 2 probe hook")
        R = float(reading.R)
        if reading.error:
            return StageResult("instability", "error", R, tau, latency, f"Stage 2 failed: {reading.error}")
    except Exception as exc:
        return StageResult("instability", "error", reason=f"Stage 2 reading unreadable: {_describe(exc)}")
    if reading.nonfinite or not np.isfinite(R):
        return StageResult("instability", "reject", R, tau, latency, "non-finite velocity field or latent (R = inf)")
    if reading.triggered or not R <= tau:
        return StageResult("instability", "reject", R, tau, latency, f"generation unstable: R {R:.3f} > tau_stab {tau:.3f}")
    return StageResult("instability", "pass", R, tau, latency)


def kinematic_result(screen: KinematicStage, segment: Segment, history: Optional[Segment],
                     stage: str = "kinematic") -> StageResult:
    """Stage 3 on ``segment`` after ``history``: score = frames with a violation, threshold 0."""
    t0 = time.perf_counter()
    try:
        prev = history.joint_pos[-2:] if history is not None and history.num_frames else None
        report = screen.check(segment.joint_pos, 1.0 / float(segment.fps), prev=prev,
                              root_pos=segment.root_pos, root_quat_wxyz=segment.root_quat_wxyz)
    except Exception as exc:
        return StageResult(stage, "error", latency_ms=_ms(t0), reason=f"Stage 3 failed: {_describe(exc)}")
    return _from_report(report, stage, t0)


def kinematic_results_with_stop(screen: KinematicStage, segment: Segment, history: Optional[Segment],
                                stop: Optional[Segment], before: Optional[Segment]
                                ) -> Tuple[StageResult, Optional[StageResult]]:
    """Stage 3 on ``segment`` and, when it passes, on the braking ``stop`` after it (``before``: the
    two frames the stop follows); the stop's result is None when it was not screened.

    A screen with ``check_with_stop`` (:class:`~flowguard.KinematicScreen`) screens both in one
    pass (the same reports; it reads the stop's two frames before from the segment, so ``before``
    must be the last two frames of ``history`` + ``segment``, as the Gate's always are); any other
    :class:`~flowguard.protocols.KinematicStage` gets two calls.
    """
    both = getattr(screen, "check_with_stop", None)
    if stop is None or not callable(both):
        result = kinematic_result(screen, segment, history)
        return result, (kinematic_result(screen, stop, before) if stop is not None and result.passed else None)
    t0 = time.perf_counter()
    try:
        prev = history.joint_pos[-2:] if history is not None and history.num_frames else None
        first, second = both(segment.joint_pos, stop.joint_pos, 1.0 / float(segment.fps), prev=prev,
                             root_pos=segment.root_pos, root_quat_wxyz=segment.root_quat_wxyz,
                             stop_root_pos=stop.root_pos, stop_root_quat_wxyz=stop.root_quat_wxyz)
    except Exception as exc:
        return StageResult("kinematic", "error", latency_ms=_ms(t0), reason=f"Stage 3 failed: {_describe(exc)}"), None
    result = _from_report(first, "kinematic", t0)
    return result, (_from_report(second, "kinematic", t0) if second is not None and result.passed else None)


def _from_report(report, stage: str, t0: float) -> StageResult:
    """A screen's report as Stage 3's result: score = frames with a violation, threshold 0."""
    try:
        ok = report.ok is True or report.ok is np.True_
        n_bad = float(np.count_nonzero(np.asarray(report.frame_flags)))
        reason = "" if ok else (report.reason or "kinematic screen failed")
    except Exception as exc:
        return StageResult(stage, "error", latency_ms=_ms(t0), reason=f"Stage 3 failed: {_describe(exc)}")
    if ok and n_bad:
        return StageResult(stage, "error", n_bad, 0.0, _ms(t0), "Stage 3 said ok but flagged frames")
    return StageResult(stage, "pass" if ok else "reject", n_bad, 0.0, _ms(t0), reason)
