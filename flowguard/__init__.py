"""flowguard: a generator-agnostic 3-stage safety gate for text-driven humanoid motion.

Public names are imported lazily so that ``import flowguard`` stays fast and a
user of one gate does not pay for the others' dependencies (torch, pinocchio).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "MahalanobisScorer": "flowguard.semantic",
    "DirectionalSensitivity": "flowguard.instability",
    "InstabilityMonitor": "flowguard.instability",
    "KinematicScreen": "flowguard.kinematic",
    "ScreenReport": "flowguard.kinematic",
    "BatchReport": "flowguard.kinematic",
    "SemanticDecision": "flowguard.semantic",
    "StandFallback": "flowguard.fallback",
    "StageBudgets": "flowguard.gate",
    "StageResult": "flowguard.protocols",
    "StepProbe": "flowguard.instability",
    "GateConfig": "flowguard.config",
    "SemanticStage": "flowguard.protocols",
    "InstabilityStage": "flowguard.protocols",
    "KinematicStage": "flowguard.protocols",
    "RobotSpec": "flowguard.robot",
    "Gate": "flowguard.gate",
    "GuardedGenerator": "flowguard.session",
    "Decision": "flowguard.decision",
    "Segment": "flowguard.protocols",
    "MotionGenerator": "flowguard.protocols",
    "ProbeHook": "flowguard.protocols",
    "FlowguardError": "flowguard.errors",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'flowguard' has no attribute {name!r}")


def __dir__():
    return __all__
