"""Objects named by an import string plus keyword arguments (generators, trackers, encoders).

A component is ``"package.module:callable"`` with a JSON-able ``kwargs`` mapping; it is
plain data until :meth:`Component.build` imports and calls it, so it can travel to a
Ray or pool worker and be rebuilt there.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Mapping

from ..config import resolve_import
from ..errors import ConfigError


@dataclass(frozen=True)
class Component:
    """``target(**kwargs)`` as data.

    Attributes:
        target: ``"package.module:callable"`` (a class or a factory function).
        kwargs_json: the keyword arguments as canonical JSON (sorted keys), so the
            component is hashable and its identity is its content.
    """

    target: str
    kwargs_json: str = "{}"

    def __post_init__(self):
        if not isinstance(self.target, str) or ":" not in self.target:
            raise ConfigError(f"expected an import string 'package.module:callable'; got {self.target!r}")

    @classmethod
    def of(cls, target: str, kwargs: Mapping[str, Any] | None = None) -> "Component":
        """A component from a target and a kwargs mapping (JSON-able values only)."""
        try:
            blob = json.dumps(dict(kwargs or {}), sort_keys=True)
        except TypeError as exc:
            raise ConfigError(f"kwargs of {target!r} must be JSON-able (numbers, strings, lists, tables): {exc}") from exc
        return cls(target, blob)

    @classmethod
    def parse(cls, value: Any, where: str) -> "Component":
        """From a TOML value: ``"module:callable"`` or ``{factory = "...", kwargs = {...}}``."""
        if isinstance(value, str):
            return cls.of(value)
        if isinstance(value, Mapping):
            unknown = set(value) - {"factory", "kwargs"}
            if unknown or "factory" not in value:
                raise ConfigError(f"{where}: expected 'module:callable' or {{factory = ..., kwargs = {{...}}}}; "
                                  f"got keys {sorted(value)}")
            if not isinstance(value.get("kwargs", {}), Mapping):
                raise ConfigError(f"{where}: kwargs must be a table")
            return cls.of(value["factory"], value.get("kwargs"))
        raise ConfigError(f"{where}: expected 'module:callable' or a table; got {type(value).__name__}")

    @property
    def kwargs(self) -> dict:
        return json.loads(self.kwargs_json)

    @property
    def module(self) -> str:
        return self.target.partition(":")[0]

    def describe(self) -> str:
        """``target`` or ``target(key=value, ...)`` for tables and logs."""
        kw = self.kwargs
        return self.target if not kw else f"{self.target}({', '.join(f'{k}={v!r}' for k, v in kw.items())})"

    def build(self, app_dir: str | None = None) -> Any:
        """Import the target and call it with the kwargs (a fresh object each call).

        Raises:
            ConfigError: the module or attribute cannot be found, or the call rejects the kwargs.
        """
        make = resolve_import(self.target, app_dir)
        try:
            return make(**self.kwargs)
        except TypeError as exc:
            raise ConfigError(f"{self.describe()}: {exc}") from exc


@lru_cache(maxsize=16)
def build_cached(component: Component, app_dir: str | None) -> Any:
    """:meth:`Component.build`, once per process (a worker reuses its models across tasks)."""
    return component.build(app_dir)
