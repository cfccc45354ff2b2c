"""Robot descriptions shipped with flowguard, and a registry of robots by name.

Each shipped robot is a data package ``flowguard/robots/<name>/`` (limits,
collision spheres, allowed collision pairs as TOML) read with
:mod:`importlib.resources`, so a wheel install finds it without a source
checkout. The tools that regenerate and audit the G1 files live outside the
package, in the repository's ``g1_limits/`` (they need the URDF, Pinocchio,
Coal and the real clips, none of which a user of the data needs).

    >>> from flowguard.robots import get_robot
    >>> get_robot("g1").n_joints
    29

Other robots: ``register_robot("mybot", lambda: RobotSpec.from_urdf("mybot.urdf"))``
and then ``robot = "mybot"`` wherever a robot is named by string (the evaluation
harness's configs).
"""

from __future__ import annotations

from importlib.resources import files
from typing import TYPE_CHECKING, Callable

from flowguard.errors import RobotModelError

if TYPE_CHECKING:  # importlib.abc.Traversable is deprecated from 3.12, .resources.abc is 3.11+
    from importlib.resources.abc import Traversable

    from flowguard.robot import RobotSpec

#: Robots whose data ships inside this package: name -> data package.
SHIPPED: dict[str, str] = {"g1": "flowguard.robots.g1"}

_FACTORIES: dict[str, Callable[[], "RobotSpec"]] = {}


def shipped_data(name: str) -> "Traversable":
    """The folder (a :class:`~importlib.resources.abc.Traversable`) of a shipped robot's data files.

    Raises:
        RobotModelError: ``name`` is not a shipped robot.
    """
    if name not in SHIPPED:
        raise RobotModelError(f"no robot data shipped for {name!r}; shipped: {sorted(SHIPPED)}")
    return files(SHIPPED[name])


def register_robot(name: str, factory: Callable[[], "RobotSpec"]) -> None:
    """Make ``get_robot(name)`` return ``factory()`` (called once, then cached)."""
    _FACTORIES[name] = factory
    _CACHE.pop(name, None)


_CACHE: dict[str, "RobotSpec"] = {}


def robot_names() -> tuple[str, ...]:
    """Names :func:`get_robot` knows: the shipped robots and the registered ones."""
    return tuple(sorted({"g1", *_FACTORIES}))


def get_robot(name: str) -> "RobotSpec":
    """The :class:`~flowguard.robot.RobotSpec` registered under ``name`` (loaded once).

    Raises:
        RobotModelError: unknown name, or its data is missing or malformed.
    """
    if name not in _CACHE:
        if name in _FACTORIES:
            _CACHE[name] = _FACTORIES[name]()
        elif name == "g1":
            from flowguard.robot import RobotSpec

            _CACHE[name] = RobotSpec.g1()
        else:
            raise RobotModelError(f"unknown robot {name!r}; known: {list(robot_names())} "
                                  "(add one with flowguard.robots.register_robot)")
    return _CACHE[name]
