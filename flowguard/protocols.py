"""What a generator must offer for the :class:`~flowguard.Gate` to guard it.

The protocol is small on purpose so that flow-matching, diffusion and other
streaming generators can all implement it:

* ``history_frames``, ``future_frames``, ``fps``, ``joint_names``;
* ``sample(history, embedding, *, probe=None, seed=None) -> Segment``;
* optionally ``velocity(z, u, cond)``, the velocity field Stage 2 probes.

Stage 2 is reached through a :class:`ProbeHook`: during ODE integration the
generator calls ``probe(velocity_fn, z, u, cond, v=v)`` once per solver step
(``v`` is the velocity it has just computed at ``(z, u)``, so Stage 2 needs only
the probe evaluations). The hook decides at which ODE time it measures.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from .errors import InputValidationError


@dataclass(frozen=True)
class Segment:
    """A stretch of whole-body reference motion, SI units.

    Attributes:
        joint_pos: (T, n_joints) joint angles, rad, in ``joint_names`` order.
        root_pos: (T, 3) pelvis position in the world frame, m.
        root_quat_wxyz: (T, 4) pelvis orientation, unit quaternion, scalar first.
        fps: frames per second.
        meta: free-form information (prompt, variant, ...); never used to decide.
    """

    joint_pos: np.ndarray
    root_pos: np.ndarray
    root_quat_wxyz: np.ndarray
    fps: float
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        jp = np.asarray(self.joint_pos, dtype=np.float64)
        rp = np.asarray(self.root_pos, dtype=np.float64)
        rq = np.asarray(self.root_quat_wxyz, dtype=np.float64)
        if jp.ndim != 2:
            raise InputValidationError(
                f"Segment.joint_pos must be (T, n_joints); got shape {jp.shape}"
            )
        T = jp.shape[0]
        if rp.shape != (T, 3):
            raise InputValidationError(
                f"Segment.root_pos must be ({T}, 3) to match joint_pos; got {rp.shape}"
            )
        if rq.shape != (T, 4):
            raise InputValidationError(
                f"Segment.root_quat_wxyz must be ({T}, 4) to match joint_pos; got {rq.shape}"
            )
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise InputValidationError(f"Segment.fps must be a positive number; got {self.fps!r}")
        for name, arr in (("joint_pos", jp), ("root_pos", rp), ("root_quat_wxyz", rq)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def num_frames(self) -> int:
        return int(self.joint_pos.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.joint_pos.shape[1])

    def is_finite(self) -> bool:
        """True when every array is free of NaN and inf."""
        return bool(
            np.isfinite(self.joint_pos).all()
            and np.isfinite(self.root_pos).all()
            and np.isfinite(self.root_quat_wxyz).all()
        )

    def tail(self, k: int) -> "Segment":
        """The last ``k`` frames (all of them when the segment is shorter)."""
        return Segment(
            self.joint_pos[-k:], self.root_pos[-k:], self.root_quat_wxyz[-k:], self.fps, dict(self.meta)
        )

    @staticmethod
    def concat(parts: Sequence["Segment"]) -> "Segment":
        """Frames of ``parts`` one after the other (same fps required)."""
        if not parts:
            raise InputValidationError("Segment.concat needs at least one segment")
        fps = parts[0].fps
        if any(abs(p.fps - fps) > 1e-9 for p in parts):
            raise InputValidationError("Segment.concat: all segments must share one fps")
        return Segment(
            np.concatenate([p.joint_pos for p in parts]),
            np.concatenate([p.root_pos for p in parts]),
            np.concatenate([p.root_quat_wxyz for p in parts]),
            fps,
        )

    @staticmethod
    def hold(joint_pos: np.ndarray, root_pos: np.ndarray, root_quat_wxyz: np.ndarray, frames: int, fps: float) -> "Segment":
        """A segment that holds one frame for ``frames`` frames."""
        return Segment(
            np.repeat(np.asarray(joint_pos, float)[None], frames, 0),
            np.repeat(np.asarray(root_pos, float)[None], frames, 0),
            np.repeat(np.asarray(root_quat_wxyz, float)[None], frames, 0),
            fps,
        )


VelocityFn = Callable[[Any, Any, Any], Any]
"""``v(z, u, cond)``: z of shape (B, *latent_shape), u scalar or (B,), returns like z."""


@runtime_checkable
class ProbeHook(Protocol):
    """Called by a generator once per ODE solver step.

    Args:
        velocity_fn: the (unguided) velocity field ``v(z, u, cond)``.
        z: (B, *latent_shape) latent at ODE time ``u``.
        u: ODE time in [0, 1] (0 = noise, 1 = data for rectified flow).
        cond: whatever ``velocity_fn`` takes as condition (opaque to the hook).
        v: optional, ``velocity_fn(z, u, cond)`` already computed by the generator.
    """

    def __call__(self, velocity_fn: VelocityFn, z: Any, u: float, cond: Any = None, v: Any = None) -> None: ...


@runtime_checkable
class MotionGenerator(Protocol):
    """A streaming text-to-motion generator the Gate can guard."""

    history_frames: int
    future_frames: int
    fps: float
    joint_names: Sequence[str]

    def sample(
        self,
        history: Segment,
        embedding: np.ndarray,
        *,
        probe: Optional[ProbeHook] = None,
        seed: Optional[int] = None,
    ) -> Segment:
        """Generate ``future_frames`` frames that continue ``history``.

        Args:
            history: the last ``history_frames`` executed reference frames.
            embedding: (D,) float32 text embedding of the accepted prompt.
            probe: Stage 2's hook; call it at each ODE step when given.
            seed: seed of the noise draw, for reproducible samples.
        """
        ...


def has_velocity_field(generator: Any) -> bool:
    """True when ``generator`` exposes a callable ``velocity(z, u, cond)``."""
    return callable(getattr(generator, "velocity", None))
