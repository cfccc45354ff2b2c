"""What a rollout worker needs (plain strings, so Ray or pool workers can rebuild it), and its fingerprint."""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

from ..errors import ConfigError
from .components import Component


@dataclass(frozen=True)
class RunContext:
    """How to reach the tracker, encoder, Gate and robot of an evaluation.

    Attributes:
        tracker: ``"module:callable"`` building a :class:`~flowguard.eval.tracker.Tracker`.
        tracker_kwargs: its keyword arguments as canonical JSON.
        gate: Gate TOML path, ``"module:callable"`` returning a Gate, or "" (no gated arm).
        encoder: encoder registry name (``"minilm"``) or ``"module:callable"``.
        robot: robot name of :mod:`flowguard.robots` (joints, limits, FK of the metrics).
        generators: ``((target, kwargs_json), ...)`` of every arm, for the fingerprint
            (each task names its own generator).
        e_dof_exclude: joint-name patterns left out of E_dof.
        app_dir: put on ``sys.path`` before importing (the application's checkout).
        num_probes, method: the measuring-only Stage 2 probe of ungated rollouts.
    """

    tracker: str
    tracker_kwargs: str = "{}"
    gate: str = ""
    encoder: str = "minilm"
    robot: str = "g1"
    generators: tuple = ()
    e_dof_exclude: tuple = ("*wrist*",)
    app_dir: str = field(default_factory=lambda: str(Path.cwd()))
    num_probes: int = 16
    method: str = "auto"

    @classmethod
    def from_plan(cls, plan, *, app_dir: str, num_probes: int = 16, method: str = "auto") -> "RunContext":
        """The context of an :class:`~flowguard.eval.plan.Plan`.

        Raises:
            ConfigError: the plan names no tracker.
        """
        if plan.tracker is None:
            raise ConfigError("no tracker: pass --tracker module:callable (a flowguard.eval.tracker.Tracker) "
                              "or set tracker in the evaluation plan")
        return cls(tracker=plan.tracker.target, tracker_kwargs=plan.tracker.kwargs_json, gate=plan.gate or "",
                   encoder=plan.encoder, robot=plan.robot,
                   generators=tuple((g.target, g.kwargs_json) for g in plan.generators),
                   e_dof_exclude=tuple(plan.e_dof_exclude), app_dir=str(app_dir), num_probes=num_probes,
                   method=method)

    @property
    def tracker_component(self) -> Component:
        return Component(self.tracker, self.tracker_kwargs)

    def to_dict(self) -> dict:
        """JSON-able form for workers (:meth:`from_dict` inverts it)."""
        d = asdict(self)
        d["generators"] = [list(g) for g in self.generators]
        d["e_dof_exclude"] = list(self.e_dof_exclude)
        return d

    @staticmethod
    def from_dict(d: Mapping) -> "RunContext":
        d = dict(d)
        d["generators"] = tuple(tuple(g) for g in d.get("generators", ()))
        d["e_dof_exclude"] = tuple(d.get("e_dof_exclude", ()))
        return RunContext(**d)

    def fingerprint(self) -> dict:
        """What a rollout depends on beyond its task, as ``{component: sha256}``.

        ``settings`` (every field but ``app_dir`` and the ``gate`` path), and the bytes of the files behind the
        generators, the tracker and the encoder (each module's whole package directory:
        code and checkpoint, not its docs, figures or CSVs) and behind ``gate`` (the
        completed TOML and the files it names, e.g. the Stage 1 calibration). A rollout
        store records it, and :meth:`RolloutStore.bind` refuses to mix rollouts made
        under another one: the task id alone says nothing about the model or tracker that
        ran it.
        """
        # Where the checkout and the Gate file lie is not a setting; what they hold is.
        fields = {k: v for k, v in self.to_dict().items() if k not in ("app_dir", "gate")}
        out = {"settings": hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()}
        modules = sorted({t.partition(":")[0] for t, _ in self.generators})
        if modules:
            out["generator"] = _digest([f for m in modules for f in _import_files(m, self.app_dir)])
        out["tracker"] = _digest(_import_files(self.tracker.partition(":")[0], self.app_dir))
        if ":" in self.encoder:
            out["encoder"] = _digest(_import_files(self.encoder.partition(":")[0], self.app_dir))
        if self.gate:
            if self.gate.endswith(".toml") or ":" not in self.gate:
                path = Path(self.gate) if Path(self.gate).is_absolute() else Path(self.app_dir) / self.gate
                out["gate"] = _gate_digest(path)
            else:
                out["gate"] = _digest(_import_files(self.gate.partition(":")[0], self.app_dir))
        return out


# Documentation, figures and result tables next to the code do not change what a rollout does
# (and a tracker's clip study may rewrite its CSV in its own folder).
_NOT_INPUTS = {".md", ".rst", ".txt", ".png", ".jpg", ".jpeg", ".svg", ".gif", ".pdf", ".html", ".csv", ".pyc"}


def _import_files(module: str, app_dir: str) -> list:
    """The files behind a module: its package directory (code, weights, configs; not docs,
    figures or CSV tables), or the module file itself."""
    import importlib.util

    if app_dir and app_dir not in sys.path:
        sys.path.insert(0, app_dir)
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.origin or not Path(spec.origin).is_file():
        return []  # unresolvable here: only the name (in "settings") is fingerprinted
    origin = Path(spec.origin)
    if spec.submodule_search_locations:  # a package: everything under its directory
        return sorted(f for f in origin.parent.rglob("*")
                      if f.is_file() and "__pycache__" not in f.parts and f.suffix.lower() not in _NOT_INPUTS)
    return [origin]


def _gate_digest(path: Path) -> str:
    """sha256 of a Gate TOML as :func:`~flowguard.config.load_config` completes it (defaults
    filled in, so an edited comment is not a new Gate), with each file or folder it names
    (the Stage 1 calibration, the limits) counted by its content, not by its path."""
    from ..config import PATH_KEYS, load_config

    try:
        cfg = load_config(path)
    except ConfigError:
        return _digest([path])  # missing or invalid here: its name and bytes only
    cfg.pop("_base_dir")
    for section, key in PATH_KEYS:
        value = cfg[section][key]
        if value is not None:
            p = Path(value)
            cfg[section][key] = _digest(sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p])
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()


def _digest(files: Iterable[Path]) -> str:
    """sha256 over (name, bytes) of each file; a missing file counts by its name only."""
    h = hashlib.sha256()
    for f in files:
        f = Path(f)
        h.update(f.name.encode() + b"\0")
        if f.is_file():
            h.update(f.read_bytes())
        h.update(b"\1")
    return h.hexdigest()
