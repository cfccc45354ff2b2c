"""The Gate's configuration: a TOML file (or dict), schema-checked.

Unknown sections and keys are rejected with their name, values are type-checked,
and a stage is only off when the file says ``enabled = false``. Example
(``examples/gate.toml`` is the reference generator's)::

    [semantic]
    calibration = "calibration/stage1_minilm.npz"
    encoder = "minilm"

    [instability]
    num_probes = 16
    method = "auto"
    tau_stab = 5.0
    probe_time = 0.0

    [kinematic]
    robot = "g1"
    collision = "spheres"

    [fallback]
    prompt = "stand"
    interpolation_frames = 25

    [budgets]
    generator_ms = 250.0

    [generator]
    factory = "examples.safeflow:load_pretrained"
    kwargs = { variant = "reflow" }

Relative paths are resolved against the directory of the TOML file (for a
dict: against ``base_dir`` or the current directory).
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from typing import Any, Mapping, Optional

from .errors import ConfigError

_NUM = (int, float)
# section -> key -> (accepted types, default)
# Keys whose values are files or folders, relative to the TOML's directory.
PATH_KEYS = (("semantic", "calibration"), ("kinematic", "limits_dir"))

SCHEMA: dict = {
    "semantic": {
        "enabled": (bool, True),
        "calibration": (str, None),
        "encoder": (str, "minilm"),
        "encoder_kwargs": (dict, {}),
        "accept": (_NUM, None),
    },
    "instability": {
        "enabled": (bool, True),
        "num_probes": (int, 16),
        "method": (str, "auto"),
        "tau_stab": (_NUM, 5.0),
        "probe_time": (_NUM, 0.0),
        "delta": (_NUM, None),
        "seed": (int, 0),
    },
    "kinematic": {
        "robot": (str, "g1"),
        "limits_dir": (str, None),
        "collision": (str, "spheres"),
        "margin": (_NUM, None),
        "checks": (list, ["position", "velocity", "acceleration", "self_collision"]),
    },
    "fallback": {
        "prompt": (str, "stand"),
        "nominal_pose": (list, None),
        "nominal_root_height": (_NUM, None),
        "interpolation_frames": (int, 25),
        "limit_fraction": (_NUM, 0.5),
    },
    "budgets": {
        "semantic_ms": (_NUM, None),
        "generator_ms": (_NUM, None),
        "instability_ms": (_NUM, None),
        "kinematic_ms": (_NUM, None),
    },
    "generator": {
        "factory": (str, None),
        "kwargs": (dict, {}),
        "seed": (int, 0),
    },
    "tracker": {  # used by `flowguard demo --sim` (flowguard.sim.tracking)
        "factory": (str, None),
        "kwargs": (dict, {}),
    },
}


def load_config(config, base_dir: Optional[os.PathLike] = None) -> dict:
    """Read, check and complete a configuration.

    Args:
        config: a path to a TOML file, or a mapping of the same shape.
        base_dir: directory that relative paths refer to (default: the TOML
            file's directory, or the current directory for a mapping).

    Returns:
        A dict with every section and key, defaults filled in, paths absolute,
        plus ``"_base_dir"``.

    Raises:
        ConfigError: unreadable file, unknown section or key, or a wrong type.
    """
    if isinstance(config, Mapping):
        raw = dict(config)
        given_base = raw.pop("_base_dir", None)  # an already-loaded config passes through
        base = Path(base_dir or given_base or Path.cwd())
    else:
        path = Path(config)
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            import tomli as tomllib  # type: ignore[no-redef]
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError(f"config file not found: {path}") from exc
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
        base = Path(base_dir) if base_dir is not None else path.resolve().parent

    out: dict = {"_base_dir": str(base)}
    for section in raw:
        if section not in SCHEMA:
            raise ConfigError(f"unknown config section [{section}]; known sections: {', '.join(SCHEMA)}")
    for section, keys in SCHEMA.items():
        given = raw.get(section, {})
        if not isinstance(given, Mapping):
            raise ConfigError(f"[{section}] must be a table, got {type(given).__name__}")
        for key in given:
            if key not in keys:
                raise ConfigError(f"unknown key {key!r} in [{section}]; known keys: {', '.join(keys)}")
        done = {}
        for key, (types, default) in keys.items():
            value = given.get(key, default)
            if value is not None and not _type_ok(value, types):
                want = types.__name__ if isinstance(types, type) else "number"
                raise ConfigError(f"[{section}] {key} must be a {want}, got {value!r}")
            done[key] = value
        out[section] = done
    for section, key in PATH_KEYS:
        value = out[section][key]
        if value is not None and not Path(value).is_absolute():
            out[section][key] = str(base / value)
    return out


def _type_ok(value, types) -> bool:
    if isinstance(value, bool) and types is not bool:
        return False
    return isinstance(value, types)


def build_gate(config, base_dir: Optional[os.PathLike] = None):
    """A :class:`~flowguard.Gate` from a configuration (see :func:`load_config`)."""
    import numpy as np

    from .fallback import StandFallback
    from .gate import Gate, StageBudgets

    cfg = load_config(config, base_dir)
    sem = cfg["semantic"]
    from .encoders import get_encoder

    encoder = get_encoder(sem["encoder"], **sem["encoder_kwargs"])
    scorer = None
    if sem["enabled"]:
        if sem["calibration"] is None:
            raise ConfigError("[semantic] calibration is required while Stage 1 is enabled (or set enabled = false)")
        from .semantic import MahalanobisScorer

        scorer = MahalanobisScorer.load(sem["calibration"], encoder_name=encoder.name, dim=encoder.dim)
        if sem["accept"] is not None:
            scorer = _with_accept(scorer, float(sem["accept"]))

    ins = cfg["instability"]
    monitor = None
    if ins["enabled"]:
        from .instability import InstabilityMonitor

        monitor = InstabilityMonitor(
            tau_stab=float(ins["tau_stab"]), probe_time=float(ins["probe_time"]),
            num_probes=int(ins["num_probes"]), method=ins["method"], seed=ins["seed"],
            **({"delta": float(ins["delta"])} if ins["delta"] is not None else {}),
        )

    kin = cfg["kinematic"]
    from .kinematic import KinematicScreen
    from .robot import RobotSpec

    if kin["robot"] == "g1":
        spec = RobotSpec.g1(limits_dir=kin["limits_dir"])
    else:
        robot = kin["robot"] if Path(kin["robot"]).is_absolute() else str(Path(cfg["_base_dir"]) / kin["robot"])
        spec = RobotSpec.from_urdf(robot)
    checks = tuple(kin["checks"])
    collision = kin["collision"]
    if collision == "none":
        checks = tuple(c for c in checks if c != "self_collision")
        collision = "spheres"
    screen = KinematicScreen(spec, checks=checks, collision=collision, margin=kin["margin"])

    fb = cfg["fallback"]
    nominal = np.asarray(fb["nominal_pose"] if fb["nominal_pose"] is not None else spec.nominal_q, dtype=float)
    if nominal.shape != (len(spec.joint_names),):
        raise ConfigError(f"[fallback] nominal_pose needs {len(spec.joint_names)} joint angles, got {nominal.shape[0]}")
    fallback = StandFallback.for_robot(
        spec, nominal_q=nominal, nominal_root_height=fb["nominal_root_height"],
        prompt=fb["prompt"], frames=fb["interpolation_frames"], limit_fraction=float(fb["limit_fraction"]),
    )
    budgets = StageBudgets(**{k: (None if v is None else float(v)) for k, v in cfg["budgets"].items()})
    gate = Gate(semantic=scorer, instability=monitor, kinematic=screen, fallback=fallback, encoder=encoder, budgets=budgets)
    gate.generator_spec = cfg["generator"]
    return gate


def _with_accept(scorer, accept: float):
    """Re-threshold a loaded scorer for another accept share, from its stored calibration scores."""
    rethreshold = getattr(scorer, "with_accept", None)
    if rethreshold is None:
        raise ConfigError("[semantic] accept needs a calibration file that stores its calibration scores")
    return rethreshold(accept)


def resolve_import(target: str, app_dir: Optional[os.PathLike] = None):
    """The object named by ``"package.module:attr"``.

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


def load_generator(spec: Mapping[str, Any], app_dir: Optional[os.PathLike] = None):
    """Instantiate a generator from ``{"factory": "module:callable", "kwargs": {...}}``.

    ``app_dir`` (default: the current directory) is where the factory's package
    is looked for, see :func:`resolve_import`.
    """
    factory = spec.get("factory") if spec else None
    if not factory or ":" not in factory:
        raise ConfigError(f"[generator] factory must look like 'package.module:callable', got {factory!r}")
    make = resolve_import(factory, app_dir if app_dir is not None else Path.cwd())
    return make(**dict(spec.get("kwargs") or {}))
