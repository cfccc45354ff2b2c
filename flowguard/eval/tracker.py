"""What a closed-loop tracker must offer the harness: ``reset`` / ``step`` / ``result``.

The harness hands the tracker a whole reference motion, advances it one reference
frame at a time until it reports that the rollout is over (the robot fell or the
reference is exhausted), then asks for what was executed. Scoring is the
harness's job (:func:`flowguard.evaluation.tracking_metrics` over the robot's
joints), so a tracker only has to move the robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigError, InputValidationError

MOTION_KEYS = ("joint_pos", "root_pos", "root_quat_wxyz")


@dataclass(frozen=True)
class TrackedMotion:
    """Outcome of one tracked rollout.

    Attributes:
        executed: ``joint_pos`` (T_e, n) rad, ``root_pos`` (T_e, 3) m, ``root_quat_wxyz``
            (T_e, 4) of the executed frames; the rollout may stop early (a fall).
        reference: the same keys, (T, ...), the reference as the tracker actually
            followed it (e.g. resampled or shifted to the floor), frame-aligned with
            ``executed``; ``T >= T_e``.
        saturation: (T_e,) per-frame share of torque commands at the effort limit, or None.
    """

    executed: Mapping[str, np.ndarray]
    reference: Mapping[str, np.ndarray]
    saturation: Optional[np.ndarray] = None

    def __post_init__(self):
        for name in ("executed", "reference"):
            m = getattr(self, name)
            missing = [k for k in MOTION_KEYS if k not in m]
            if missing:
                raise InputValidationError(f"TrackedMotion.{name} is missing {missing}; need {MOTION_KEYS}")


@runtime_checkable
class Tracker(Protocol):
    """A closed-loop whole-body tracker (simulation or hardware)."""

    def reset(self, reference: Mapping[str, Any]) -> None:
        """Start a rollout of ``reference``: ``joint_pos`` (T, n) rad, ``root_pos`` (T, 3) m,
        ``root_quat_wxyz`` (T, 4), ``fps``; the robot is placed at its first frame."""
        ...

    def step(self) -> bool:
        """Track the next reference frame; return True while the rollout goes on, False
        once it is over (the robot fell, or every frame has been tracked)."""
        ...

    def result(self) -> TrackedMotion:
        """What was executed so far, and the reference it was compared against."""
        ...


def as_tracker(obj: Any, where: str) -> Tracker:
    """``obj`` when it implements :class:`Tracker`, else a :class:`ConfigError` naming what is missing."""
    missing = [m for m in ("reset", "step", "result") if not callable(getattr(obj, m, None))]
    if missing:
        raise ConfigError(f"{where} built a {type(obj).__name__}, which lacks {missing}: a tracker must implement "
                          "flowguard.eval.tracker.Tracker (reset(reference), step() -> bool, result())")
    return obj


def run_tracker(tracker: Tracker, reference: Mapping[str, Any]) -> TrackedMotion:
    """Reset ``tracker`` on ``reference`` and step it until the rollout is over.

    Raises:
        InputValidationError: the tracker never ends the rollout (more steps than
            ten times the reference's frames) or returns malformed motion.
    """
    tracker.reset(reference)
    limit = 10 * int(np.asarray(reference["joint_pos"]).shape[0]) + 10
    for _ in range(limit):
        if not tracker.step():
            break
    else:
        raise InputValidationError(f"the tracker did not end the rollout within {limit} steps")
    out = tracker.result()
    if not isinstance(out, TrackedMotion):
        raise InputValidationError(f"Tracker.result() must return a TrackedMotion; got {type(out).__name__}")
    return out
