"""Array backends of Stage 2: torch (loaded lazily) and numpy, dtypes and machine epsilon."""

from __future__ import annotations

import contextlib
import sys
from typing import Any

import numpy as np

from ..errors import ConfigError

_TORCH = None
NUMPY_FLOATS: tuple = ()  # the torch dtypes numpy shares memory with, filled when torch is loaded


def _is_torch(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _torch():
    global _TORCH, NUMPY_FLOATS
    if _TORCH is None:
        from ..errors import require

        torch = require("torch", "torch")
        NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)
        _TORCH = torch
    return _TORCH


def _machine_eps(dtype: Any) -> float:
    eps = _EPS.get(dtype)
    if eps is None:
        eps = _EPS[dtype] = float(_torch().finfo(dtype).eps if _is_torch_dtype(dtype) else np.finfo(dtype).eps)
    return eps


_EPS: dict = {}


def _is_torch_dtype(dtype: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(dtype, torch.dtype)


def _resolve_dtype(dtype: Any) -> Any:
    """A torch or numpy floating dtype from ``dtype`` (a dtype or its name)."""
    if dtype is None or _is_torch_dtype(dtype):
        if dtype is not None and not dtype.is_floating_point:
            raise ConfigError(f"dtype must be a floating dtype; got {dtype}")
        return dtype
    if isinstance(dtype, str) and "torch" in sys.modules:
        t = getattr(_torch(), dtype.replace("torch.", ""), None)
        if _is_torch_dtype(t):
            return _resolve_dtype(t)
    try:
        np_dtype = np.dtype(dtype)
    except TypeError as exc:
        raise ConfigError(f"dtype must be a floating dtype such as 'float32'; got {dtype!r}") from exc
    if not np.issubdtype(np_dtype, np.floating):
        raise ConfigError(f"dtype must be a floating dtype; got {dtype!r}")
    return np_dtype


def _no_grad(backend: str):
    """torch.no_grad() for a torch field (difference methods need no graph), else a no-op."""
    if backend == "torch":
        return _torch().no_grad()
    return _NULL_CTX


_NULL_CTX = contextlib.nullcontext()  # reusable: it holds no state
