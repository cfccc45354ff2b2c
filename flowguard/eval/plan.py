"""Arms as data: the named generator configurations an evaluation compares, and its setup.

An evaluation plan is a TOML file (schema-checked; unknown keys are errors)::

    robot = "g1"                      # a name of flowguard.robots
    encoder = "minilm"                # encoder registry name or "module:callable"
    gate = "gate.toml"                # the Gate of the gated arms, relative to this file
    e_dof_exclude = ["*wrist*"]       # joint-name patterns left out of E_dof

    tracker = { factory = "my_pkg.tracking:MyTracker", kwargs = { gains = "soft" } }

    [[arm]]
    name = "my model"
    generator = { factory = "my_pkg:load", kwargs = { steps = 4 } }

    [[arm]]
    name = "my model + Gate"
    generator = { factory = "my_pkg:load", kwargs = { steps = 4 } }
    gated = true

    [experiments]
    executability = ["my model", "my model + Gate"]    # rows of the executability table
    stage2 = "my model"                                # the ungated arm whose tau_stab is fitted
    gate = ["my model", "my model + Gate"]             # ungated and gated arm of the sessions
    latency = ["my model"]                             # generators timed, stages added to the last

Without a file, :func:`single_generator_plan` makes the two arms above from one
``--generator`` import string.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional

from ..errors import ConfigError
from ..evaluation import E_DOF_EXCLUDE
from .components import Component

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

EXPERIMENTS = ("executability", "stage2", "gate", "latency")


@dataclass(frozen=True)
class Arm:
    """One row of a results table: a generator configuration, behind the Gate or not.

    Attributes:
        name: the row label.
        generator: what builds the generator.
        gated: run through the Gate.
        label: optional longer label for the latency table (default ``name``).
    """

    name: str
    generator: Component
    gated: bool = False
    label: str = ""


@dataclass(frozen=True)
class Plan:
    """Everything an evaluation needs besides the prompts and sizes.

    Attributes:
        arms: the arms, by name.
        experiments: experiment -> arm names (``stage2``: one ungated arm; ``gate``:
            ungated then gated arm).
        tracker: what builds the tracker, or None (then ``--tracker`` is required).
        gate: the Gate TOML of the gated arms (a path or ``"module:callable"``), or None.
        robot: robot name of :mod:`flowguard.robots`.
        encoder: encoder registry name or ``"module:callable"``.
        e_dof_exclude: joint-name patterns left out of E_dof.
        source: the file it was read from ("" when built in code).
    """

    arms: Mapping[str, Arm]
    experiments: Mapping[str, tuple]
    tracker: Optional[Component] = None
    gate: Optional[str] = None
    robot: str = "g1"
    encoder: str = "minilm"
    e_dof_exclude: tuple = E_DOF_EXCLUDE
    source: str = ""

    def __post_init__(self):
        unknown = set(self.experiments) - set(EXPERIMENTS)
        if unknown:
            raise ConfigError(f"{self._where()}: unknown experiments {sorted(unknown)}; known: {list(EXPERIMENTS)}")
        for exp, names in self.experiments.items():
            missing = [n for n in names if n not in self.arms]
            if missing:
                raise ConfigError(f"{self._where()}: [experiments] {exp} names arms {missing} that no [[arm]] defines")
        if "stage2" in self.experiments:
            names = self.experiments["stage2"]
            if len(names) != 1 or self.arms[names[0]].gated:
                raise ConfigError(f"{self._where()}: [experiments] stage2 must name one ungated arm; got {list(names)}")
        if "gate" in self.experiments:
            names = self.experiments["gate"]
            if len(names) != 2 or self.arms[names[0]].gated or not self.arms[names[1]].gated:
                raise ConfigError(f"{self._where()}: [experiments] gate must name an ungated then a gated arm; "
                                  f"got {list(names)}")

    def _where(self) -> str:
        return self.source or "evaluation plan"

    def arms_of(self, experiment: str) -> list:
        """The arms of ``experiment``, in the plan's order.

        Raises:
            ConfigError: the plan does not set the experiment up.
        """
        if experiment not in self.experiments:
            raise ConfigError(f"{self._where()} has no [experiments] {experiment} entry")
        return [self.arms[n] for n in self.experiments[experiment]]

    @property
    def generators(self) -> tuple:
        """Every distinct generator component of the plan (what the rollouts depend on)."""
        return tuple(dict.fromkeys(a.generator for a in self.arms.values()))


def single_generator_plan(generator: Component, *, tracker: Optional[Component] = None, gate: Optional[str] = None,
                          robot: str = "g1", encoder: str = "minilm",
                          e_dof_exclude: tuple = E_DOF_EXCLUDE) -> Plan:
    """Two arms of one generator, ``"model"`` and ``"model + Gate"``, in every experiment."""
    arms = {"model": Arm("model", generator, False), "model + Gate": Arm("model + Gate", generator, True)}
    both = ("model", "model + Gate")
    return Plan(arms, {"executability": both, "stage2": ("model",), "gate": both, "latency": ("model",)},
                tracker=tracker, gate=gate, robot=robot, encoder=encoder, e_dof_exclude=tuple(e_dof_exclude))


_TOP_KEYS = {"robot", "encoder", "gate", "e_dof_exclude", "tracker", "arm", "experiments"}
_ARM_KEYS = {"name", "generator", "gated", "label"}


def load_plan(path: str | Path) -> Plan:
    """Read an evaluation plan TOML (schema in the module docstring).

    ``gate`` (when it is a file) is resolved against the file's directory.

    Raises:
        ConfigError: missing file, invalid TOML, unknown keys, wrong types, unknown arms.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"evaluation plan {path} not found")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    where = str(path)
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    arms: dict[str, Arm] = {}
    for i, a in enumerate(_typed(raw, "arm", list, [], where)):
        if not isinstance(a, Mapping):
            raise ConfigError(f"{where}: [[arm]] {i} must be a table")
        bad = set(a) - _ARM_KEYS
        if bad or "name" not in a or "generator" not in a:
            raise ConfigError(f"{where}: [[arm]] {i} needs name and generator (optional gated, label); "
                              f"unknown keys {sorted(bad)}")
        name = _typed(a, "name", str, None, f"{where} [[arm]] {i}")
        if name in arms:
            raise ConfigError(f"{where}: two arms are named {name!r}")
        arms[name] = Arm(name, Component.parse(a["generator"], f"{where} [[arm]] {name!r} generator"),
                         _typed(a, "gated", bool, False, f"{where} [[arm]] {name!r}"),
                         _typed(a, "label", str, "", f"{where} [[arm]] {name!r}"))
    if not arms:
        raise ConfigError(f"{where}: defines no [[arm]]")
    experiments = {}
    for exp, names in _typed(raw, "experiments", Mapping, {}, where).items():
        names = [names] if isinstance(names, str) else names
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ConfigError(f"{where}: [experiments] {exp} must be an arm name or a list of arm names")
        experiments[exp] = tuple(names)
    gate = _typed(raw, "gate", str, None, where)
    if gate is not None and (gate.endswith(".toml") or ":" not in gate) and not Path(gate).is_absolute():
        gate = str((path.parent / gate).resolve())
    tracker = Component.parse(raw["tracker"], f"{where} tracker") if "tracker" in raw else None
    exclude = _typed(raw, "e_dof_exclude", list, list(E_DOF_EXCLUDE), where)
    return Plan(arms, experiments, tracker=tracker, gate=gate, robot=_typed(raw, "robot", str, "g1", where),
                encoder=_typed(raw, "encoder", str, "minilm", where), e_dof_exclude=tuple(str(x) for x in exclude),
                source=where)


def _typed(table: Mapping, key: str, kind: Any, default: Any, where: str) -> Any:
    if key not in table:
        return default
    value = table[key]
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        name = getattr(kind, "__name__", str(kind))
        raise ConfigError(f"{where}: {key} must be a {name}; got {value!r}")
    return value
