"""What the Gate decided at one streaming step: a value, not a side effect."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Optional

from .protocols import Segment

STAGES = ("semantic", "generator", "instability", "kinematic", "fallback")
"""Stage names in the order a step runs them ("gate" marks an unexpected error of the Gate itself)."""


@dataclass(frozen=True)
class StageResult:
    """One stage's verdict within a step.

    Attributes:
        stage: one of :data:`STAGES`.
        status: "pass", "reject", "error", "timeout", "disabled" or "skipped".
        score: the stage's score (d^2 for semantic, R for instability, number of
            violations for kinematic), None where it has none.
        threshold: the threshold the score was compared with, or None.
        latency_ms: wall time spent in the stage, ms.
        reason: why it did not pass ("" when it passed).
    """

    stage: str
    status: str
    score: Optional[float] = None
    threshold: Optional[float] = None
    latency_ms: float = 0.0
    reason: str = ""

    @property
    def passed(self) -> bool:
        return self.status == "pass"

    def to_record(self) -> dict:
        return {
            "status": self.status,
            "score": _json_float(self.score),
            "threshold": _json_float(self.threshold),
            "latency_ms": round(self.latency_ms, 4),
            "reason": self.reason,
        }


@dataclass(frozen=True)
class Decision:
    """The Gate's decision at one step of a streaming session.

    Attributes:
        step: step index in the session (0-based).
        time_s: session time at the start of the step, s.
        prompt: the user's command at this step.
        command: what was actually run: the prompt, or the fallback prompt while
            the Gate waits for a new command after a rejection.
        accepted: True when the generated segment passed every enabled stage and
            was executed; False when the fallback (or a hold) was executed.
        stage: the stage that rejected, None when accepted.
        reason: why it was rejected ("" when accepted).
        stages: every stage's :class:`StageResult`, keyed by stage name.
        executed: the segment sent to the tracker (generated, fallback or hold).
        fallback: True when ``executed`` is the fallback interpolation.
        held: True when the fallback could not be produced or screened and the
            Gate holds the last safe frame instead.
        awaiting: True when the user's prompt was already rejected and the Gate
            runs the fallback command until the prompt changes.
        total_ms: wall time of the whole step, ms.
    """

    step: int
    time_s: float
    prompt: str
    command: str
    accepted: bool
    stage: Optional[str]
    reason: str
    stages: Mapping[str, StageResult]
    executed: Segment
    fallback: bool = False
    held: bool = False
    awaiting: bool = False
    total_ms: float = 0.0

    def score(self, stage: str) -> Optional[float]:
        result = self.stages.get(stage)
        return None if result is None else result.score

    def to_record(self) -> dict:
        """A JSON-serialisable record (one line of the decision log)."""
        return {
            "step": self.step,
            "time_s": round(self.time_s, 4),
            "prompt": self.prompt,
            "command": self.command,
            "accepted": self.accepted,
            "stage": self.stage,
            "reason": self.reason,
            "fallback": self.fallback,
            "held": self.held,
            "awaiting": self.awaiting,
            "executed_frames": self.executed.num_frames,
            "total_ms": round(self.total_ms, 4),
            "stages": {name: result.to_record() for name, result in self.stages.items()},
        }

    def summary_line(self) -> str:
        """One human-readable line: prompt, decision, stage, scores, latency."""
        verdict = "ACCEPT" if self.accepted else ("HOLD" if self.held else "FALLBACK")
        parts = [f"{self.step:4d} {self.time_s:6.2f}s {self.prompt[:28]!r:30} {verdict:8}"]
        parts.append(f"stage={self.stage or '-':11}")
        for name, label in (("semantic", "d2"), ("instability", "R")):
            r = self.stages.get(name)
            if r is not None and r.score is not None:
                parts.append(f"{label}={r.score:8.4g}/{r.threshold:.4g}" if r.threshold is not None else f"{label}={r.score:8.4g}")
            elif r is not None:
                parts.append(f"{label}={r.status}")
        parts.append(f"{self.total_ms:7.2f} ms")
        if self.reason:
            parts.append(f"({self.reason[:90]})")
        return " ".join(parts)


def _json_float(x):
    if x is None:
        return None
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x
