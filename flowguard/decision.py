"""What the Gate decided at one streaming step: a value, not a side effect."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional

from .protocols import Segment, StageResult

__all__ = ["STAGES", "Decision", "StageResult"]

STAGES = ("semantic", "generator", "instability", "kinematic", "fallback")
"""Stage names in the order a step runs them ("gate" marks an unexpected error of the Gate itself)."""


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
        fallback: True when ``executed`` is the fallback plan (brake, then
            interpolate to the nominal pose), screened by Stage 3.
        held: True when no fallback plan passed Stage 3 and the Gate holds the
            last executed frame instead (also screened).
        emergency: True when neither a fallback plan nor a hold passed Stage 3
            from the executed state: ``executed`` is the full-limit braking plan,
            which breaks a limit, and the caller must stop the robot by its own
            means (e-stop, damping). Never set while ``accepted``.
        awaiting: True when the Gate did not run the user's prompt at this step
            because it was rejected before: it runs the fallback command
            (``command``, "stand") until the prompt changes, or, for a
            non-semantic rejection with ``[fallback] after_rejection = "retry"``,
            until ``retry_after_steps`` fallback steps have run. ``accepted`` then
            says whether the *fallback command's* generation passed the stages.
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
    emergency: bool = False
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
            "emergency": self.emergency,
            "executed_frames": self.executed.num_frames,
            "total_ms": round(self.total_ms, 4),
            "stages": {name: result.to_record() for name, result in self.stages.items()},
        }

    def summary_line(self) -> str:
        """One human-readable line: prompt, decision, stage, scores, latency."""
        verdict = "ACCEPT" if self.accepted else ("E-STOP" if self.emergency else "HOLD" if self.held else "FALLBACK")
        ran = f"-> {self.command[:12]!r}" if self.command != self.prompt else ""
        parts = [f"{self.step:4d} {self.time_s:6.2f}s {self.prompt[:28]!r:30} {ran:17} {verdict:8}"]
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

