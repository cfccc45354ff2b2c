"""The Gate: three generator-agnostic stages around any streaming generator.

One step (paper, section III-A and III-D)::

    prompt -> encoder -> Stage 1 (semantic) --reject--> fallback -> Stage 3 -> executed
                             | accept
                             v
              generator.sample(history, embedding, probe=this call's Stage 2 probe)
                             | Stage 2 (instability) reads R at the probe time
                             v
                         Stage 3 (kinematic) --accept--> executed (a private copy of the segment)

The fail-closed contract (docs/gate.md): every failure (a rejection, an exception
anywhere in the step, NaN or inf, a shape, dtype or frame-rate mismatch, a stage
over its time budget, a probe reading that is missing or belongs to another call)
runs the fallback. Everything executed has passed Stage 3 against the executed
history: the fallback plan (brake from the executed state, then go to the nominal
pose), else a braking stop, else a hold. When none passes (a state from which no
stop stays inside the limits) the decision says ``emergency=True``. No
configuration lets an error through: the only way to skip Stage 1 or Stage 2 is
to build the Gate with that stage disabled on purpose, each decision record says
so, and Stage 3 cannot be disabled.

This module builds the Gate (its stages, budgets and config); one streaming session
is :class:`flowguard.session.GuardedGenerator`, and the generator's time budget is
kept by :mod:`flowguard.watchdog`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping, Optional, Union

import numpy as np

from . import defaults
from .config import LIMIT_CHECKS, GateConfig, file_sha256, parse_config
from .errors import CalibrationFileError, ConfigError, FlowguardError
from .fallback import StandFallback
from .session import GuardedGenerator, StreamState
from .stages import _describe

__all__ = ["Gate", "GuardedGenerator", "StageBudgets", "StreamState"]  # the session's names stay importable here


@dataclass(frozen=True)
class StageBudgets:
    """Per-stage wall-time budgets, ms (finite and > 0). None: see below.

    A stage that returns after its budget is a rejection: its result arrived too
    late for the real-time loop. The generator budget is also enforced while it
    runs (a watchdog thread), since a hung generator would otherwise stall the
    loop; a generator that did not return in time is not called again until
    ``reset()``. ``generator_ms=None`` means the stream rate: one step's motion
    time, ``future_frames / fps`` (160 ms for 8 frames at 50 fps), since a
    generator slower than the motion it produces cannot keep a robot fed. The
    other stages have no budget when None.
    """

    semantic_ms: Optional[float] = None
    generator_ms: Optional[float] = None
    instability_ms: Optional[float] = None
    kinematic_ms: Optional[float] = None

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not (
                    np.isfinite(value) and value > 0):
                raise ConfigError(f"budget {f.name} must be a finite number of ms > 0; got {value!r}")
            object.__setattr__(self, f.name, float(value))

    def for_generator(self, generator) -> "StageBudgets":
        """These budgets with ``generator_ms`` filled from the generator's stream rate when None."""
        if self.generator_ms is not None:
            return self
        step_ms = defaults.GENERATOR_BUDGET_FACTOR * 1e3 * int(generator.future_frames) / float(generator.fps)
        return replace(self, generator_ms=step_ms)


class Gate:
    """The 3-stage safety gate.

    Args:
        semantic: Stage 1, a :class:`~flowguard.protocols.SemanticStage` (a fitted and
            calibrated :class:`~flowguard.MahalanobisScorer`), or None to run without it.
        encoder: the text encoder the scorer was calibrated with (``encode``,
            ``name``, ``dim``); required. The generator also receives its embeddings.
        instability: Stage 2, an :class:`~flowguard.protocols.InstabilityStage` (an
            :class:`~flowguard.InstabilityMonitor`) used as the template of each session's
            own monitor (``wrap()`` calls its ``fresh()``), or None to run without Stage 2.
        kinematic: Stage 3, a :class:`~flowguard.protocols.KinematicStage` (a
            :class:`~flowguard.KinematicScreen`) with every limit check; always required.
        fallback: the :class:`~flowguard.fallback.StandFallback`; by default the
            kinematic screen's nominal pose and limits.
        budgets: per-stage time budgets.
        embedding_cache: prompts whose embeddings a session keeps.
        max_prompt_chars: longer prompts are rejected before anything is encoded or cached.
        after_rejection: "await" or "retry", the policy after a non-semantic rejection
            (see :class:`~flowguard.config.FallbackConfig`).
        retry_after_steps: fallback-command steps before a "retry".
        lookahead: sessions begin the next step while this step's Stage 2 reading is
            computed (:class:`~flowguard.session.GuardedGenerator`); for a concurrent or
            process monitor on a multi-core CPU.
        kinematic_worker: a :class:`~flowguard.kinematic_process.KinematicWorker` template, or
            None: each session screens its segments in a worker process of its own (with the
            lookahead, beside the next generation; see :mod:`flowguard.kinematic_process`).
            Stage 3 still runs on every segment: here whenever the worker has no verdict in time.

    Raises:
        ConfigError: a missing stage, a screen without every limit check, a nominal
            pose outside the limits, or a value out of range.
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
        embedding_cache: int = defaults.EMBEDDING_CACHE,
        max_prompt_chars: int = defaults.MAX_PROMPT_CHARS,
        after_rejection: str = defaults.AFTER_REJECTION,
        retry_after_steps: int = defaults.RETRY_AFTER_STEPS,
        lookahead: bool = False,
        kinematic_worker=None,
    ):
        if kinematic is None:
            raise ConfigError("Gate needs a kinematic screen (Stage 3 is the last line of defence and cannot be disabled)")
        missing = [c for c in LIMIT_CHECKS if c not in tuple(getattr(kinematic, "checks", ()))]
        if missing:
            raise ConfigError(f"the Gate's kinematic screen must run every limit check; {missing} missing "
                              "(Stage 3 cannot be disabled)")
        if encoder is None:
            raise ConfigError("Gate needs a text encoder: the generator is conditioned on its embeddings")
        if instability is not None and not callable(getattr(instability, "fresh", None)):
            raise ConfigError("instability must be an InstabilityStage with fresh() (e.g. an InstabilityMonitor)")
        if not isinstance(lookahead, bool):
            raise ConfigError(f"lookahead must be a bool; got {lookahead!r}")
        if kinematic_worker is not None and not all(
                callable(getattr(kinematic_worker, m, None)) for m in ("fresh", "start", "submit", "collect", "discard")):
            raise ConfigError("kinematic_worker must be a KinematicWorker (fresh, start, submit, collect, discard)")
        if after_rejection not in ("await", "retry"):
            raise ConfigError(f"after_rejection must be 'await' or 'retry'; got {after_rejection!r}")
        for name, value, lower in (("embedding_cache", embedding_cache, 0), ("max_prompt_chars", max_prompt_chars, 1),
                                   ("retry_after_steps", retry_after_steps, 1)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lower:
                raise ConfigError(f"{name} must be an int >= {lower}; got {value!r}")
        spec = kinematic.spec
        self.semantic = semantic
        self.encoder = encoder
        self.instability = instability
        self.kinematic = kinematic
        self.fallback = fallback if fallback is not None else StandFallback.for_robot(spec)
        q = self.fallback.nominal_q
        if q.shape != (len(spec.joint_names),):
            raise ConfigError(f"fallback nominal pose has {q.shape[0]} joints; the robot has {len(spec.joint_names)}")
        outside = np.flatnonzero((q < np.asarray(spec.q_min)) | (q > np.asarray(spec.q_max)))
        if len(outside):
            j = int(outside[0])
            raise ConfigError(f"fallback nominal pose is outside the robot's position limits at "
                              f"{spec.joint_names[j]} ({q[j]:.6g} rad)")
        self.budgets = budgets if budgets is not None else StageBudgets()
        self.embedding_cache = int(embedding_cache)
        self.max_prompt_chars = int(max_prompt_chars)
        self.after_rejection = after_rejection
        self.retry_after_steps = int(retry_after_steps)
        self.lookahead = lookahead
        self.kinematic_worker = kinematic_worker
        self.generator_spec: Optional[dict] = None
        self.config: Optional[GateConfig] = None

    @classmethod
    def from_config(cls, config: Union[str, os.PathLike, Mapping[str, Any], GateConfig],
                    base_dir: Optional[os.PathLike] = None) -> "Gate":
        """Build a Gate from a TOML file, a dict or a :class:`~flowguard.config.GateConfig`.

        A config file is trusted input (``[generator] factory`` is code); see
        :mod:`flowguard.config`. Every value is checked here, before anything runs.

        Raises:
            ConfigError: a bad value; CalibrationFileError: a calibration file that
                is missing, corrupted or does not match ``calibration_sha256``.
        """
        return _build(parse_config(config, base_dir))

    def wrap(self, generator, **kwargs) -> "GuardedGenerator":
        """Guard ``generator`` (a :class:`~flowguard.protocols.MotionGenerator`) in a new session."""
        return GuardedGenerator(self, generator, **kwargs)


def _build(cfg: GateConfig) -> Gate:
    from .encoders import get_encoder
    from .kinematic import KinematicScreen
    from .robot import RobotSpec

    sem = cfg.semantic
    try:
        encoder = get_encoder(sem.encoder, **sem.encoder_kwargs)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, FlowguardError):
            raise
        raise ConfigError(f"[semantic] encoder {sem.encoder!r} with encoder_kwargs failed: {_describe(exc)}") from exc
    scorer = None
    if sem.enabled:
        from .semantic import MahalanobisScorer

        if sem.calibration_sha256 is not None:
            try:
                digest = file_sha256(sem.calibration)
            except OSError as exc:
                raise CalibrationFileError(f"cannot read calibration file {sem.calibration}: {exc}") from exc
            if digest != sem.calibration_sha256.lower():
                raise CalibrationFileError(
                    f"calibration file {sem.calibration} has sha256 {digest}, but the config pins "
                    f"{sem.calibration_sha256}; re-run flowguard calibrate or update calibration_sha256")
        scorer = MahalanobisScorer.load(sem.calibration, encoder_name=encoder.name, dim=encoder.dim)
        if sem.accept is not None:
            rethreshold = getattr(scorer, "with_accept", None)
            if rethreshold is None:
                raise ConfigError("[semantic] accept needs a calibration file that stores its calibration scores")
            scorer = rethreshold(float(sem.accept))

    ins = cfg.instability
    monitor = None
    if ins.enabled:
        from .instability import InstabilityMonitor

        settings = dict(tau_stab=ins.tau_stab, probe_time=ins.probe_time, num_probes=ins.num_probes,
                        method=ins.method, seed=ins.seed, delta=ins.delta)
        if ins.worker == "process":
            from .instability_process import ProcessInstabilityMonitor, VelocityFieldSpec

            gen = cfg.to_dict()["generator"]
            if not gen.get("factory"):
                raise ConfigError("[instability] worker = \"process\" builds the worker's velocity field from "
                                  "[generator] factory; the config has none")
            field = VelocityFieldSpec(gen["factory"], dict(gen.get("kwargs") or {}), attribute="velocity")
            monitor = ProcessInstabilityMonitor(field, **settings)
        elif ins.worker == "thread":
            from .instability_async import ConcurrentInstabilityMonitor

            monitor = ConcurrentInstabilityMonitor(parts=1, **settings)
        else:
            monitor = InstabilityMonitor(**settings)

    kin = cfg.kinematic
    if kin.robot == "g1":
        spec = RobotSpec.g1(limits_dir=kin.limits_dir)
    else:
        robot = kin.robot if os.path.isabs(kin.robot) else os.path.join(cfg.base_dir, kin.robot)
        spec = RobotSpec.from_urdf(robot)
    checks = tuple(kin.checks)
    collision = kin.collision
    if collision == "none":
        checks = tuple(c for c in checks if c != "self_collision")
        collision = defaults.COLLISION
    screen = KinematicScreen(spec, checks=checks, collision=collision, margin=kin.margin)
    kinematic_worker = None
    if kin.worker == "process":
        from .kinematic_process import KinematicWorker, ScreenSpec

        robot_name = "g1" if kin.robot == "g1" else robot
        limits = None if kin.limits_dir is None else str(kin.limits_dir)
        kinematic_worker = KinematicWorker(ScreenSpec(robot=robot_name, limits_dir=limits, checks=checks,
                                                      collision=collision, margin=kin.margin))

    fb = cfg.fallback
    nominal = np.asarray(fb.nominal_pose if fb.nominal_pose is not None else spec.nominal_q, dtype=float)
    if nominal.shape != (len(spec.joint_names),):
        raise ConfigError(f"[fallback] nominal_pose needs {len(spec.joint_names)} joint angles, got {nominal.shape[0]}")
    fallback = StandFallback.for_robot(
        spec, nominal_q=nominal, nominal_root_height=fb.nominal_root_height,
        prompt=fb.prompt, frames=fb.interpolation_frames, limit_fraction=fb.limit_fraction,
    )
    budgets = StageBudgets(**{f.name: getattr(cfg.budgets, f.name) for f in fields(cfg.budgets)})
    gate = Gate(semantic=scorer, instability=monitor, kinematic=screen, fallback=fallback, encoder=encoder,
                budgets=budgets, max_prompt_chars=sem.max_prompt_chars,
                after_rejection=fb.after_rejection, retry_after_steps=fb.retry_after_steps,
                lookahead=bool(ins.enabled and ins.lookahead), kinematic_worker=kinematic_worker)
    gate.generator_spec = cfg.to_dict()["generator"]
    gate.config = cfg
    return gate
