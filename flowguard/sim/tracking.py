"""What the closed loop needs from a tracker, and how one is built from the Gate TOML.

A tracker is anything with ``reset(q0) -> state`` and ``step(frame) -> state`` where
``frame`` and ``q0`` are ``(7 + n_joints,)`` arrays (root_pos m, root_quat_wxyz, joint_pos
rad) and ``state`` has ``q`` (the robot's measured qpos in the same layout) and ``fallen``.
``examples.tracker:Tracker`` (MuJoCo whole-body QP) is the reference one; the TOML names it
(built like the harness's components, :class:`flowguard.eval.components.Component`)::

    [tracker]
    factory = "examples.tracker:Tracker"
    kwargs = { qp_every = 2 }

so ``flowguard`` never imports ``examples``. This is a *streaming* protocol (one frame per
call, the reference unknown ahead), unlike :class:`flowguard.eval.tracker.Tracker`, which
is handed a whole reference motion.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Optional, Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigError
from ..protocols import Segment

DEFAULT_TRACKER = {"factory": "examples.tracker:Tracker", "kwargs": {"qp_every": 2}}
"""Used when the Gate TOML has no ``[tracker]`` table."""


@runtime_checkable
class Tracker(Protocol):
    """A closed-loop controller of the robot that follows one reference frame per call."""

    def reset(self, q0: np.ndarray) -> Any: ...

    def step(self, frame: np.ndarray) -> Any: ...


def load_tracker(spec: Optional[Mapping[str, Any]], app_dir: Optional[os.PathLike] = None) -> Tracker:
    """Instantiate ``{"factory": "module:callable", "kwargs": {...}}`` (default :data:`DEFAULT_TRACKER`).

    Raises:
        ConfigError: the factory is malformed, cannot be imported, or returns no tracker.
    """
    from ..eval.components import Component

    spec = dict(spec or {})
    if not spec.get("factory"):
        spec = {**DEFAULT_TRACKER, **{k: v for k, v in spec.items() if v}}
    factory = spec["factory"]
    if not isinstance(factory, str) or ":" not in factory:
        raise ConfigError(f"[tracker] factory must look like 'package.module:callable', got {factory!r}")
    tracker = Component.of(factory, spec.get("kwargs")).build(str(app_dir if app_dir is not None else Path.cwd()))
    if not isinstance(tracker, Tracker):
        raise ConfigError(f"[tracker] {factory} returned {type(tracker).__name__}, which lacks reset(q0) and step(frame)")
    return tracker


def frame_of(segment: Segment, i: int) -> np.ndarray:
    """Frame ``i`` of ``segment`` as one ``(7 + n_joints,)`` array: root_pos, root_quat_wxyz, joint_pos."""
    return np.concatenate([segment.root_pos[i], segment.root_quat_wxyz[i], segment.joint_pos[i]])


class KinematicTracker:
    """A tracker without physics: the robot is wherever the reference puts it.

    For dry runs and tests of the loop (no MuJoCo needed); ``fallen`` is the pelvis below
    ``fall_height``. ``step_s`` adds that much busy wall time per step, to model a
    controller's compute.
    """

    def __init__(self, fall_height: float = 0.3, step_s: float = 0.0):
        self.fall_height = float(fall_height)
        self.step_s = float(step_s)
        self.frames: list = []

    def reset(self, q0):
        self.frames = []
        return _KinematicState(np.asarray(q0, float).copy(), False)

    def step(self, frame):
        if self.step_s > 0:
            import time

            end = time.perf_counter() + self.step_s
            while time.perf_counter() < end:
                pass
        q = np.asarray(frame, float).copy()
        self.frames.append(q)
        return _KinematicState(q, bool(q[2] < self.fall_height))


class _KinematicState:
    __slots__ = ("q", "fallen")

    def __init__(self, q, fallen):
        self.q, self.fallen = q, fallen
