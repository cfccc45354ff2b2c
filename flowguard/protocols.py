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

The three stages the :class:`~flowguard.Gate` composes have one protocol each
(:class:`SemanticStage`, :class:`InstabilityStage`, :class:`KinematicStage`), and
every stage's verdict within a step is one type, :class:`StageResult` (latencies
in ms everywhere).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Protocol, Sequence, Tuple, runtime_checkable

import numpy as np

from . import defaults
from .errors import InputValidationError

REAL_KINDS = "fiu"
"""numpy dtype kinds that hold real numbers (float, int, uint). Anything else (bool, complex,
datetime, strings, bytes, object, void) is refused: a cast would invent or drop information."""


def as_real_array(x: Any, name: str, *, copy: bool = False) -> np.ndarray:
    """``x`` as a float64 array, refusing anything that is not real numbers.

    Args:
        x: an array or nested sequence of real numbers.
        name: the argument's name, for the message.
        copy: always copy (otherwise only when the dtype changes).

    Raises:
        InputValidationError: bool, complex, datetime, string, object or void data.
    """
    arr = np.asarray(x) if not isinstance(x, np.ndarray) else x
    if arr.dtype.kind not in REAL_KINDS:
        raise InputValidationError(f"{name} must hold real numbers (float or int); got dtype {arr.dtype}")
    with np.errstate(over="ignore"):  # float128 beyond float64 becomes inf, which the finite checks catch
        return np.array(arr, dtype=np.float64, copy=True) if copy else np.asarray(arr, dtype=np.float64)


def as_fps(fps: Any, name: str = "fps") -> float:
    """A frame rate as a positive finite float (bool, complex, strings refused)."""
    if isinstance(fps, (bool, np.bool_)) or not isinstance(fps, (int, float, np.integer, np.floating)):
        raise InputValidationError(f"{name} must be a positive real number; got {fps!r}")
    value = float(fps)
    if not (math.isfinite(value) and value > 0):
        raise InputValidationError(f"{name} must be a positive finite number; got {fps!r}")
    return value


def same_fps(a: float, b: float) -> bool:
    """True when two frame rates are one stream rate (relative :data:`~flowguard.defaults.FPS_RTOL`).

    The Gate, :meth:`Segment.concat` and the fallback all use this one test, so a segment
    the Gate lets through can always be joined to the history.
    """
    return abs(float(a) - float(b)) <= defaults.FPS_RTOL * max(abs(float(a)), abs(float(b)))


@dataclass(frozen=True)
class Segment:
    """A stretch of whole-body reference motion, SI units.

    The arrays are private read-only float64 copies of what was passed (so later
    writes to the caller's buffers cannot change a screened segment); anything
    that is not real numbers (bool, complex, datetime, strings, object) raises
    :class:`~flowguard.errors.InputValidationError`.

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
        # Always a private copy: a generator may hand out views of a buffer it writes later
        # (ring buffers, tensor.numpy()); what Stage 3 screened must be what is executed.
        jp = as_real_array(self.joint_pos, "Segment.joint_pos", copy=True)
        rp = as_real_array(self.root_pos, "Segment.root_pos", copy=True)
        rq = as_real_array(self.root_quat_wxyz, "Segment.root_quat_wxyz", copy=True)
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
        object.__setattr__(self, "fps", as_fps(self.fps, "Segment.fps"))
        for name, arr in (("joint_pos", jp), ("root_pos", rp), ("root_quat_wxyz", rq)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "meta", dict(self.meta) if isinstance(self.meta, dict) else {})

    @classmethod
    def _of_checked(cls, joint_pos: np.ndarray, root_pos: np.ndarray, root_quat_wxyz: np.ndarray, fps: float,
                    meta: Optional[dict] = None) -> "Segment":
        """A segment of arrays that already are a Segment's: read-only float64 of matching shapes,
        no other writable reference (slices of Segments' arrays, or new arrays computed from them),
        and a checked fps. Skips the copies and checks of the constructor (the Gate joins and cuts
        segments every step)."""
        seg = object.__new__(cls)
        for name, arr in (("joint_pos", joint_pos), ("root_pos", root_pos), ("root_quat_wxyz", root_quat_wxyz)):
            if arr.flags.writeable:
                arr.setflags(write=False)
            object.__setattr__(seg, name, arr)
        object.__setattr__(seg, "fps", fps)
        object.__setattr__(seg, "meta", {} if meta is None else meta)
        return seg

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
        """The last ``k`` frames (all of them when the segment is shorter, none for ``k <= 0``)."""
        k = max(int(k), 0)
        start = max(self.joint_pos.shape[0] - k, 0) if k else self.joint_pos.shape[0]
        return Segment._of_checked(self.joint_pos[start:], self.root_pos[start:], self.root_quat_wxyz[start:],
                                   self.fps, dict(self.meta))

    @staticmethod
    def concat(parts: Sequence["Segment"]) -> "Segment":
        """Frames of ``parts`` one after the other (one stream rate, see :func:`same_fps`)."""
        if not parts:
            raise InputValidationError("Segment.concat needs at least one segment")
        fps = parts[0].fps
        if not all(same_fps(p.fps, fps) for p in parts):
            raise InputValidationError(f"Segment.concat: all segments must share one fps; got {[p.fps for p in parts]}")
        if not all(isinstance(p, Segment) for p in parts):
            raise InputValidationError("Segment.concat joins Segments only")
        joints = {p.joint_pos.shape[1] for p in parts}
        if len(joints) != 1:
            raise InputValidationError(f"Segment.concat: all segments must have one joint count; got {sorted(joints)}")
        # New float64 arrays computed from Segments' own: nothing else holds them.
        return Segment._of_checked(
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

    Call it as soon as the step's ``(z, u, cond)`` are known, before the step's own forward
    (``v=None``): a :class:`~flowguard.instability_async.ConcurrentInstabilityMonitor` then
    evaluates the probes on another core while the generator runs its forward. Passing ``v``
    (after the forward) saves one evaluation for forward differences but leaves nothing to overlap.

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
    """A streaming text-to-motion generator the Gate can guard.

    Optional: a ``start_stream()`` method, for a generator that keeps state between samples (for
    example the time since its prompt began). flowguard calls it (:func:`start_stream`) before the
    first sample of every stream: a Gate session's start and ``reset()``, after its warm-up sample,
    and each rollout of the evaluation harness.

    Optional too, for such a generator: ``stream_state()`` (its state between samples, opaque) and
    ``restore_stream_state(state)``. A Gate session with lookahead takes the state before it begins
    a step ahead and restores it when that step is dropped unexecuted (:func:`stream_state`), so a
    dropped sample leaves no trace and the session decides as one without lookahead would.
    """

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


def start_stream(generator: Any) -> None:
    """Tell ``generator`` a new stream begins: calls its ``start_stream()`` when it has one."""
    hook = getattr(generator, "start_stream", None)
    if callable(hook):
        hook()


def stream_state(generator: Any) -> Optional[Tuple[Any]]:
    """``(state,)`` of a generator with ``stream_state()`` and ``restore_stream_state()``, else None
    (a generator that keeps nothing between samples, or does not say)."""
    get = getattr(generator, "stream_state", None)
    if callable(get) and callable(getattr(generator, "restore_stream_state", None)):
        return (get(),)
    return None


def restore_stream_state(generator: Any, saved: Optional[Tuple[Any]]) -> None:
    """Give ``generator`` back a state taken by :func:`stream_state` (None: nothing to restore)."""
    if saved is not None:
        generator.restore_stream_state(saved[0])


def has_velocity_field(generator: Any) -> bool:
    """True when ``generator`` exposes a callable ``velocity(z, u, cond)``."""
    return callable(getattr(generator, "velocity", None))


@dataclass(frozen=True)
class StageResult:
    """One stage's verdict within a step: the one result type the Gate composes.

    Attributes:
        stage: "semantic", "generator", "instability", "kinematic", "fallback"
            (or "gate" for an unexpected error of the Gate itself).
        status: "pass", "reject", "error", "timeout", "disabled" or "skipped".
        score: the stage's score, None where it has none: Mahalanobis d^2 for
            semantic, R for instability, and for kinematic/fallback the number of
            frames with a violation (0 when it passed; ``threshold`` is 0).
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


def _json_float(x):
    if x is None:
        return None
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


# ----------------------------------------------------------------------------- stage roles


@runtime_checkable
class SemanticVerdict(Protocol):
    """What :meth:`SemanticStage.decide` returns (e.g. :class:`~flowguard.SemanticDecision`).

    Attributes:
        accepted: (N,) bool; score: (N,) d^2 (higher = riskier); threshold: float;
        reasons: (N,) strings ("" when accepted).
    """

    accepted: Any
    score: Any
    threshold: float


@runtime_checkable
class SemanticStage(Protocol):
    """Stage 1: decides whether a prompt's embedding is in distribution.

    :class:`~flowguard.MahalanobisScorer` implements it.
    """

    def decide(self, X: np.ndarray) -> SemanticVerdict:
        """Verdicts for (N, D) float32 embeddings."""
        ...


@runtime_checkable
class InstabilityReadingLike(Protocol):
    """What :meth:`InstabilityStage.end_step` returns (e.g. :class:`~flowguard.instability.InstabilityReading`).

    Attributes: R (float, inf when non-finite), probed, nonfinite, triggered (bool),
    error (str or None), latency_ms (float, ms).
    """

    R: float
    probed: bool
    nonfinite: bool
    triggered: bool
    error: Optional[str]
    latency_ms: float


@runtime_checkable
class InstabilityStage(Protocol):
    """Stage 2: a per-session monitor that hands the generator one probe hook per step.

    :class:`~flowguard.InstabilityMonitor` implements it. ``fresh()`` gives a monitor with
    the same settings and no state (one per streaming session); ``begin_step()`` returns the
    step's :class:`ProbeHook`; ``end_step(probe)`` closes it and returns its reading.

    Optional, for the Gate's lookahead (:class:`~flowguard.session.GuardedGenerator`):
    ``supports_lookahead = True``, ``seal_step(probe)`` (no more hook calls count; the reading is
    taken later, in order) and ``discard(probe)`` (a begun step dropped: no reading recorded).
    """

    tau_stab: float

    def fresh(self) -> "InstabilityStage": ...

    def begin_step(self) -> ProbeHook: ...

    def end_step(self, probe: Optional[ProbeHook] = None) -> InstabilityReadingLike: ...

    def reset(self) -> None: ...


@runtime_checkable
class KinematicReport(Protocol):
    """What :meth:`KinematicStage.check` returns (e.g. :class:`~flowguard.ScreenReport`).

    Attributes: ok (bool), reason (str), frame_flags ((T,) bool), latency_ms (float, ms).
    """

    ok: bool
    reason: str
    frame_flags: np.ndarray
    latency_ms: float


@runtime_checkable
class KinematicStage(Protocol):
    """Stage 3: the hard screen of a segment against the robot's limits.

    :class:`~flowguard.KinematicScreen` implements it; ``spec`` is its
    :class:`~flowguard.RobotSpec` and ``checks`` the enabled checks.
    """

    spec: Any
    checks: Sequence[str]

    def check(self, joint_pos: np.ndarray, dt: float, prev: Optional[np.ndarray] = None,
              root_pos: Optional[np.ndarray] = None, root_quat_wxyz: Optional[np.ndarray] = None) -> KinematicReport:
        """Screen ``(T, n)`` joint angles (rad) at frame period ``dt`` (s) after ``prev`` ``(k, n)``."""
        ...
