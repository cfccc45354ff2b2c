"""Condition pytrees for Stage 2: tile per probe, list leaves, detach, and cache the tiled copy.

A generator's condition ``cond`` is opaque to flowguard: None, an array with leading dim B, or
a tuple/list/dict/namedtuple of those. Leaves with leading dim B are repeated once per probe.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import InputValidationError
from .backends import _is_torch


def _tile(x: Any, k: int, batch: int) -> Any:
    """Repeat every array leaf of ``x`` whose leading dim is ``batch`` k times: (B, ...) -> (k*B, ...).

    Row ``j*B + b`` of the result is row ``b`` of ``x``, matching the (k, B) probe layout.
    """
    if k == 1 or x is None:
        return x
    if _is_torch(x) or isinstance(x, np.ndarray):
        if x.ndim == 0 or x.shape[0] != batch:
            return x
        reps = (k,) + (1,) * (x.ndim - 1)  # one copy, already in the (k, B) row order
        return x.repeat(*reps) if _is_torch(x) else np.tile(x, reps)
    if isinstance(x, dict):
        return type(x)((key, _tile(val, k, batch)) for key, val in x.items())
    if isinstance(x, tuple) and hasattr(x, "_fields"):  # namedtuple
        return type(x)(*(_tile(val, k, batch) for val in x))
    if isinstance(x, (list, tuple)):
        return type(x)(_tile(val, k, batch) for val in x)
    return x


def _leaves(x: Any, out: list) -> list:
    """The torch/numpy leaves of ``x`` in :func:`_tile`'s traversal order, appended to ``out``."""
    if _is_torch(x) or isinstance(x, np.ndarray):
        out.append(x)
    elif isinstance(x, dict):
        for val in x.values():
            _leaves(val, out)
    elif isinstance(x, (list, tuple)):
        for val in x:
            _leaves(val, out)
    return out


class _TiledCond:
    """The last tiled condition, reused while the caller passes the same, unchanged leaves.

    A generator hands the same condition to every solver step, and repeating it costs more
    than the rest of Stage 2's bookkeeping next to a small field. The copy is reused only if
    every leaf is the same object with the same data pointer and version counter, its contents
    (on the CPU, where writes through a numpy view bypass the counter) equal the ones tiled, and
    the tiled copy itself is unmodified, so a reused copy always equals a fresh one. Only torch
    leaves that track versions are cached (not numpy arrays, not inference tensors).
    """

    __slots__ = ("key", "marks", "tiled", "tiled_marks", "views")

    def __init__(self):
        self.key = None

    def get(self, cond: Any, k: int, batch: int) -> Any:
        if k == 1 or cond is None or isinstance(cond, (int, float, str)):
            return cond
        leaves = _leaves(cond, [])
        if self.key == (k, batch, len(leaves)) and self._valid(leaves):
            return self.tiled
        self.key = None
        tiled = _tile(cond, k, batch)
        if not leaves or not all(_is_torch(x) and not x.is_inference() and not x.requires_grad for x in leaves):
            return tiled
        out = _leaves(tiled, [])
        if any(x.is_inference() for x in out):  # tiled under inference_mode
            return tiled
        self.marks = [(x, x.data_ptr(), x._version) for x in leaves]
        self.tiled_marks = [(y, y._version) for x, y in zip(leaves, out) if y is not x]
        # (live numpy view of a CPU leaf, copy of what was tiled) for the content check
        self.views = [(x.numpy(), x.numpy().copy()) for x, y in zip(leaves, out) if y is not x and x.device.type == "cpu"]
        self.key, self.tiled = (k, batch, len(leaves)), tiled
        return tiled

    def _valid(self, leaves) -> bool:
        for new, (old, ptr, version) in zip(leaves, self.marks):
            if new is not old or new._version != version or new.data_ptr() != ptr:
                return False
        for y, version in self.tiled_marks:
            if y._version != version:
                return False
        for view, saved in self.views:
            if not (view == saved).all():
                return False
        return True


def _detach(x: Any) -> Any:
    """Detached views of the torch leaves of ``x``, so Stage 2 never joins the caller's graph."""
    if _is_torch(x):
        return x.detach()
    if isinstance(x, dict):
        return type(x)((key, _detach(val)) for key, val in x.items())
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(_detach(val) for val in x))
    if isinstance(x, (list, tuple)):
        return type(x)(_detach(val) for val in x)
    return x


def _check_u(u: Any, batch: int) -> None:
    if _is_torch(u) or isinstance(u, np.ndarray):
        if u.ndim == 0 or (u.ndim == 1 and u.shape[0] == batch):
            return
        raise InputValidationError(f"u must be a float or have shape ({batch},); got shape {tuple(u.shape)}")
    if not isinstance(u, (int, float, np.floating, np.integer)):
        raise InputValidationError(f"u must be a float or a ({batch},) array; got {type(u).__name__}")
