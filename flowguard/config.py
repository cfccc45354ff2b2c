"""The Gate's configuration: a TOML file (or dict) parsed into typed, validated sections.

Unknown sections and keys are rejected with their name, values are type- and
range-checked when the configuration is parsed (so a bad value is a
:class:`~flowguard.errors.ConfigError` when the Gate is built, never a surprise at
run time), and a stage is only off when the file says ``enabled = false``
(Stage 3 cannot be turned off). Every default lives in :mod:`flowguard.defaults`.
Example (``examples/gate.toml`` is the reference generator's)::

    [semantic]
    calibration = "calibration/stage1_minilm.npz"
    calibration_sha256 = "..."   # optional: pin the file's content
    encoder = "minilm"

    [instability]
    tau_stab = 5.0

    [kinematic]
    robot = "g1"

    [fallback]
    after_rejection = "await"    # or "retry" (with retry_after_steps)

    [budgets]
    generator_ms = 250.0         # default: one step's motion time

    [generator]
    factory = "examples.safeflow:load_pretrained"

A config file is trusted input: ``[generator] factory`` names Python code that
is imported and called, and ``encoder_kwargs`` go to the encoder's constructor.
Load configuration only from sources you would run code from.

Relative paths are resolved against the directory of the TOML file (for a
dict: against ``base_dir`` or the current directory). This module parses only;
:meth:`flowguard.Gate.from_config` builds the stages.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Tuple

from . import defaults
from .errors import ConfigError

_NUM = (int, float)

# Keys whose values are files or folders, relative to the TOML's directory.
PATH_KEYS = (("semantic", "calibration"), ("kinematic", "limits_dir"))

LIMIT_CHECKS = ("position", "velocity", "acceleration")
ALL_CHECKS = LIMIT_CHECKS + ("self_collision",)
METHODS = ("auto", "jvp", "vjp", "forward-diff", "central-diff")
AFTER_REJECTION = ("await", "retry")


# ----------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class SemanticConfig:
    """``[semantic]``: Stage 1.

    Attributes:
        enabled: run Stage 1.
        calibration: the calibration ``.npz`` (required while enabled).
        calibration_sha256: hex sha256 of the calibration file's bytes; when set, a
            file with other content is refused (:class:`CalibrationFileError`).
        encoder: text encoder name (see :func:`flowguard.encoders.get_encoder`).
        encoder_kwargs: keyword arguments of the encoder.
        accept: re-threshold the loaded scorer to accept this share of its calibration set.
        max_prompt_chars: longest prompt the Gate encodes; longer ones are rejected.
    """

    enabled: bool = True
    calibration: Optional[str] = None
    calibration_sha256: Optional[str] = None
    encoder: str = defaults.ENCODER
    encoder_kwargs: dict = field(default_factory=dict)
    accept: Optional[float] = None
    max_prompt_chars: int = defaults.MAX_PROMPT_CHARS

    def validate(self) -> None:
        if self.enabled and self.calibration is None:
            raise ConfigError("[semantic] calibration is required while Stage 1 is enabled (or set enabled = false)")
        sha = self.calibration_sha256
        if sha is not None and (len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha.lower())):
            raise ConfigError(f"[semantic] calibration_sha256 must be 64 hex digits; got {sha!r}")
        if self.accept is not None and not (math.isfinite(self.accept) and 0 < self.accept <= 1):
            raise ConfigError(f"[semantic] accept must be a share in (0, 1]; got {self.accept!r}")
        _positive_int("semantic", "max_prompt_chars", self.max_prompt_chars, upper=10_000_000)


@dataclass(frozen=True)
class InstabilityConfig:
    """``[instability]``: Stage 2 (see :class:`~flowguard.InstabilityMonitor`)."""

    enabled: bool = True
    num_probes: int = defaults.NUM_PROBES
    method: str = defaults.METHOD
    tau_stab: float = defaults.TAU_STAB
    probe_time: float = defaults.PROBE_TIME
    delta: Optional[float] = None
    seed: int = defaults.INSTABILITY_SEED
    # "serial" (InstabilityMonitor), "thread" (ConcurrentInstabilityMonitor) or "process"
    # (ProcessInstabilityMonitor: a worker process builds its field from [generator] factory)
    worker: str = "serial"
    # Begin the next step while this step's probes finish on the worker (GuardedGenerator lookahead):
    # only with worker = "thread" or "process", where something runs beside the generator.
    lookahead: bool = False

    def validate(self) -> None:
        _positive_int("instability", "num_probes", self.num_probes, lower=2, upper=1_000_000)
        if self.worker not in ("serial", "thread", "process"):
            raise ConfigError(f"[instability] worker must be 'serial', 'thread' or 'process'; got {self.worker!r}")
        if self.lookahead and self.worker == "serial":
            raise ConfigError("[instability] lookahead = true needs worker = \"thread\" or \"process\" "
                              "(with a serial Stage 2 nothing runs beside the next generation)")
        if self.method not in METHODS:
            raise ConfigError(f"[instability] method must be one of {METHODS}; got {self.method!r}")
        if not (math.isfinite(self.tau_stab) and self.tau_stab >= 0):
            raise ConfigError(f"[instability] tau_stab must be a finite number >= 0; got {self.tau_stab!r}")
        if not math.isfinite(self.probe_time):
            raise ConfigError(f"[instability] probe_time must be finite; got {self.probe_time!r}")
        if self.delta is not None and not (math.isfinite(self.delta) and self.delta > 0):
            raise ConfigError(f"[instability] delta must be a finite number > 0; got {self.delta!r}")
        _seed("instability", self.seed)


@dataclass(frozen=True)
class KinematicConfig:
    """``[kinematic]``: Stage 3 (always on).

    Attributes:
        robot: "g1" or a URDF path.
        limits_dir: folder of the G1 limit files (default: the shipped ones).
        collision: "spheres", "convex" or "none" (no self-collision check).
        margin: collision clearance, m (None: the model's default).
        checks: the enabled checks; every limit check ("position", "velocity",
            "acceleration") is required: Stage 3 cannot be disabled or weakened
            by configuration.
        worker: "here" (Stage 3 on the caller's thread) or "process" (each session screens in
            a worker process of its own, :class:`~flowguard.kinematic_process.KinematicWorker`;
            with ``[instability] lookahead``, beside the next generation).
    """

    robot: str = defaults.ROBOT
    limits_dir: Optional[str] = None
    collision: str = defaults.COLLISION
    margin: Optional[float] = None
    checks: Tuple[str, ...] = defaults.CHECKS
    worker: str = "here"

    def validate(self) -> None:
        unknown = [c for c in self.checks if c not in ALL_CHECKS]
        if unknown:
            raise ConfigError(f"[kinematic] unknown checks {unknown}; known: {ALL_CHECKS}")
        missing = [c for c in LIMIT_CHECKS if c not in self.checks]
        if missing:
            raise ConfigError(f"[kinematic] checks must include every limit check; {missing} missing "
                              "(Stage 3 cannot be disabled; only self_collision is optional)")
        if self.worker not in ("here", "process"):
            raise ConfigError(f"[kinematic] worker must be 'here' or 'process'; got {self.worker!r}")
        if self.collision not in ("spheres", "convex", "none"):
            raise ConfigError(f"[kinematic] collision must be 'spheres', 'convex' or 'none'; got {self.collision!r}")
        if self.margin is not None and not (math.isfinite(self.margin) and self.margin >= 0):
            raise ConfigError(f"[kinematic] margin must be a finite number >= 0 m; got {self.margin!r}")


@dataclass(frozen=True)
class FallbackConfig:
    """``[fallback]``: what runs on a rejection, and what runs after it.

    Attributes:
        prompt: the command that replaces a rejected one.
        nominal_pose: joint angles of the nominal pose, rad (default: the robot's).
        nominal_root_height: pelvis height of the nominal pose, m (default: the robot's).
        interpolation_frames: minimum frames of the interpolation to the nominal pose.
        limit_fraction: share of the speed and acceleration limits the plan may use, (0, 1].
        after_rejection: after a *non-semantic* rejection (generator, Stage 2, Stage 3,
            a timeout): "await" runs the fallback command until the prompt changes
            (the paper's policy), "retry" runs it for ``retry_after_steps`` steps and
            then tries the same prompt again. A semantic rejection always awaits (the
            same prompt gets the same verdict).
        retry_after_steps: fallback steps before a retry (>= 1).
    """

    prompt: str = defaults.FALLBACK_PROMPT
    nominal_pose: Optional[Tuple[float, ...]] = None
    nominal_root_height: Optional[float] = None
    interpolation_frames: int = defaults.INTERPOLATION_FRAMES
    limit_fraction: float = defaults.LIMIT_FRACTION
    after_rejection: str = defaults.AFTER_REJECTION
    retry_after_steps: int = defaults.RETRY_AFTER_STEPS

    def validate(self) -> None:
        if not self.prompt.strip():
            raise ConfigError("[fallback] prompt must not be empty")
        if self.nominal_pose is not None:
            bad = [x for x in self.nominal_pose if not _number(x) or not math.isfinite(x)]
            if bad:
                raise ConfigError(f"[fallback] nominal_pose must be finite numbers (rad); got {bad[:3]}")
        if self.nominal_root_height is not None and not math.isfinite(self.nominal_root_height):
            raise ConfigError(f"[fallback] nominal_root_height must be finite (m); got {self.nominal_root_height!r}")
        _positive_int("fallback", "interpolation_frames", self.interpolation_frames, lower=2,
                      upper=defaults.MAX_INTERPOLATION_FRAMES)
        if not (math.isfinite(self.limit_fraction) and 0 < self.limit_fraction <= 1):
            raise ConfigError(f"[fallback] limit_fraction must be in (0, 1]; got {self.limit_fraction!r}")
        if self.after_rejection not in AFTER_REJECTION:
            raise ConfigError(f"[fallback] after_rejection must be one of {AFTER_REJECTION}; got {self.after_rejection!r}")
        _positive_int("fallback", "retry_after_steps", self.retry_after_steps, upper=1_000_000)


@dataclass(frozen=True)
class BudgetsConfig:
    """``[budgets]``: per-stage wall-time budgets, ms (finite, > 0).

    ``generator_ms`` left out means one step's motion time (``future_frames / fps``,
    see :class:`~flowguard.gate.StageBudgets`); the others left out mean no budget.
    """

    semantic_ms: Optional[float] = None
    generator_ms: Optional[float] = None
    instability_ms: Optional[float] = None
    kinematic_ms: Optional[float] = None

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"[budgets] {f.name} must be a finite number of ms > 0; got {value!r}")


@dataclass(frozen=True)
class GeneratorConfig:
    """``[generator]``: the generator to guard, as code to import (trusted input).

    Attributes:
        factory: ``"package.module:callable"``, imported and called with ``kwargs``.
        kwargs: keyword arguments of the factory.
        seed: base seed of the session (step k samples with seed + k), >= 0.
    """

    factory: Optional[str] = None
    kwargs: dict = field(default_factory=dict)
    seed: int = defaults.GENERATOR_SEED

    def validate(self) -> None:
        if self.factory is not None and ":" not in self.factory:
            raise ConfigError(f"[generator] factory must look like 'package.module:callable'; got {self.factory!r}")
        _seed("generator", self.seed)


@dataclass(frozen=True)
class TrackerConfig:
    """``[tracker]``: the closed-loop tracker of ``flowguard demo --sim``, as code to import (trusted input).

    Attributes:
        factory: ``"package.module:callable"`` returning an object with ``reset(q0)`` and
            ``step(frame)`` (see :mod:`flowguard.sim.tracking`); None: the default tracker.
        kwargs: keyword arguments of the factory.
    """

    factory: Optional[str] = None
    kwargs: dict = field(default_factory=dict)

    def validate(self) -> None:
        if self.factory is not None and ":" not in self.factory:
            raise ConfigError(f"[tracker] factory must look like 'package.module:callable'; got {self.factory!r}")


SECTIONS = {
    "semantic": SemanticConfig,
    "instability": InstabilityConfig,
    "kinematic": KinematicConfig,
    "fallback": FallbackConfig,
    "budgets": BudgetsConfig,
    "generator": GeneratorConfig,
    "tracker": TrackerConfig,
}


@dataclass(frozen=True)
class GateConfig:
    """A whole, validated Gate configuration (one typed section per table)."""

    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    instability: InstabilityConfig = field(default_factory=InstabilityConfig)
    kinematic: KinematicConfig = field(default_factory=KinematicConfig)
    fallback: FallbackConfig = field(default_factory=FallbackConfig)
    budgets: BudgetsConfig = field(default_factory=BudgetsConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    base_dir: str = "."

    def to_dict(self) -> dict:
        """The ``load_config`` dict: every section and key, plus ``"_base_dir"``."""
        out: dict = {"_base_dir": self.base_dir}
        for name in SECTIONS:
            section = dataclasses.asdict(getattr(self, name))
            out[name] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in section.items()}
        return out


# ----------------------------------------------------------------------------- parsing


def parse_config(config, base_dir: Optional[os.PathLike] = None) -> GateConfig:
    """Read, check and complete a configuration into a :class:`GateConfig`.

    Args:
        config: a path to a TOML file, a mapping of the same shape (as
            :func:`load_config` returns), or a :class:`GateConfig`.
        base_dir: directory that relative paths refer to (default: the TOML
            file's directory, or the current directory for a mapping).

    Raises:
        ConfigError: unreadable or non-UTF-8 file, unknown section or key, a
            wrong type or a value out of range.
    """
    if isinstance(config, GateConfig):
        return config
    raw, base = _read(config, base_dir)
    for section in raw:
        if section not in SECTIONS:
            raise ConfigError(f"unknown config section [{section}]; known sections: {', '.join(SECTIONS)}")
    # Names first, then types, then values: the first message is about the outermost mistake.
    for name, cls in SECTIONS.items():
        given = raw.get(name, {})
        if not isinstance(given, Mapping):
            raise ConfigError(f"[{name}] must be a table, got {type(given).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        for key in given:
            if key not in known:
                raise ConfigError(f"unknown key {key!r} in [{name}]; known keys: {', '.join(known)}")
    parsed = {}
    for name, cls in SECTIONS.items():
        fields = {f.name: f for f in dataclasses.fields(cls)}
        values = {key: _coerce(name, key, fields[key], value) for key, value in raw.get(name, {}).items()}
        for section, key in PATH_KEYS:
            if section == name and values.get(key) is not None and not Path(values[key]).is_absolute():
                values[key] = str(base / values[key])
        parsed[name] = cls(**values)
    for section in parsed.values():
        section.validate()
    return GateConfig(**parsed, base_dir=str(base))


def load_config(config, base_dir: Optional[os.PathLike] = None) -> dict:
    """:func:`parse_config` as a plain dict (every section and key, ``"_base_dir"``)."""
    return parse_config(config, base_dir).to_dict()


def _read(config, base_dir) -> tuple[dict, Path]:
    if isinstance(config, Mapping):
        raw = dict(config)
        given_base = raw.pop("_base_dir", None)  # an already-loaded config passes through
        return raw, Path(base_dir or given_base or Path.cwd())
    path = Path(config)
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {path}") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"config path is a directory, not a TOML file: {path}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path} is not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc}") from exc
    return raw, Path(base_dir) if base_dir is not None else path.resolve().parent


def _number(x) -> bool:
    return isinstance(x, _NUM) and not isinstance(x, bool)


def _coerce(section: str, key: str, f: dataclasses.Field, value: Any):
    """``value`` checked against the field's type (bool is never a number)."""
    kind = str(f.type)
    optional = kind.startswith("Optional")
    if value is None and optional:
        return None
    want = kind[len("Optional["):-1] if optional else kind
    ok = {
        "bool": isinstance(value, bool),
        "str": isinstance(value, str),
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": _number(value),
        "dict": isinstance(value, Mapping),
        "Tuple[str, ...]": isinstance(value, (list, tuple)) and all(isinstance(x, str) for x in value),
        "Tuple[float, ...]": isinstance(value, (list, tuple)) and all(_number(x) for x in value),
    }.get(want)
    if not ok:
        label = {"float": "number", "Tuple[str, ...]": "list of strings", "Tuple[float, ...]": "list of numbers"}.get(want, want)
        raise ConfigError(f"[{section}] {key} must be a {label}, got {value!r}")
    if want == "float":
        return float(value)
    if want.startswith("Tuple"):
        return tuple(value)
    if want == "dict":
        return dict(value)
    return value


def _positive_int(section: str, key: str, value: int, *, lower: int = 1, upper: int) -> None:
    if not (lower <= value <= upper):
        raise ConfigError(f"[{section}] {key} must be an int in [{lower}, {upper}]; got {value!r}")


def _seed(section: str, value: int) -> None:
    if not (0 <= value < 2**63):
        raise ConfigError(f"[{section}] seed must be an int in [0, 2**63); got {value!r}")


def file_sha256(path: os.PathLike) -> str:
    """Hex sha256 of a file's bytes (what ``[semantic] calibration_sha256`` pins)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ----------------------------------------------------------------------------- code named by a config


def resolve_import(target: str, app_dir: Optional[os.PathLike] = None):
    """The object named by ``"package.module:attr"`` (trusted input: this imports code).

    The module is imported by name (``flowguard`` never imports ``examples`` by
    itself). Like uvicorn's ``--app-dir``, ``app_dir`` is put on ``sys.path`` so
    a project checkout's packages resolve.
    """
    if not isinstance(target, str) or ":" not in target:
        raise ConfigError(f"expected an import string 'package.module:callable'; got {target!r}")
    module_name, _, attr = target.partition(":")
    if app_dir is not None and str(app_dir) not in sys.path:
        sys.path.insert(0, str(app_dir))
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"cannot import {module_name!r} ({exc}); run from the project root or pass --app-dir") from exc
    try:
        return getattr(module, attr)
    except AttributeError as exc:
        raise ConfigError(f"{module_name!r} has no attribute {attr!r}") from exc


def check_process_factory(owner: str, factory: Any, kwargs: Any) -> None:
    """ConfigError unless ``factory`` is an import string and ``kwargs`` are JSON-able: what a
    factory needs to be rebuilt in another process without pickle (``owner`` names it in the message)."""
    import json

    if not isinstance(factory, str) or ":" not in factory:
        raise ConfigError(f"{owner}.factory must look like 'package.module:callable'; got {factory!r}")
    try:
        json.dumps(kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{owner}.kwargs must be JSON-able (they cross to a process); {exc}") from None


def call_factory(factory: str, kwargs: Mapping, app_dir: Optional[os.PathLike] = None):
    """``factory(**kwargs)``, the factory resolved by :func:`resolve_import` (default: the current directory)."""
    return resolve_import(factory, app_dir or os.getcwd())(**dict(kwargs))


def load_generator(spec, app_dir: Optional[os.PathLike] = None):
    """Instantiate a generator from ``[generator]`` (a :class:`GeneratorConfig` or its dict).

    ``app_dir`` (default: the current directory) is where the factory's package
    is looked for, see :func:`resolve_import`. The factory is code from a trusted
    config; its own errors (TypeError for bad kwargs, ...) become ConfigError.
    """
    if isinstance(spec, GeneratorConfig):
        spec = dataclasses.asdict(spec)
    factory = spec.get("factory") if spec else None
    if not factory or ":" not in factory:
        raise ConfigError(f"[generator] factory must look like 'package.module:callable', got {factory!r}")
    make = resolve_import(factory, app_dir if app_dir is not None else Path.cwd())
    try:
        return make(**dict(spec.get("kwargs") or {}))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[generator] {factory}(**kwargs) failed: {type(exc).__name__}: {exc}") from exc

