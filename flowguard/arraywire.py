"""Messages of arrays between processes without pickle: a JSON header and the raw array bytes.

:func:`encode` turns a header (a JSON-able dict) and a tree of arrays (nested dicts with str
keys, lists and tuples whose leaves are numpy arrays, CPU torch tensors, numbers, strings, bools
or None) into one ``bytes``; :func:`decode` reverses it. Nothing is ever unpickled, so a message
can only ever become arrays and plain values, whoever wrote it. Torch tensors come back as torch
tensors (CPU, contiguous copies) when torch is importable, dtypes and shapes exactly as sent.

Layout: 4 bytes little-endian header length, the UTF-8 JSON ``{"header": ..., "tree": ...,
"arrays": [[dtype, shape, offset, nbytes], ...]}``, then the array bytes.
"""

from __future__ import annotations

import json
import struct
import sys
from typing import Any, List, Tuple

import numpy as np

from .errors import InputValidationError

_LEN = struct.Struct("<I")
MAX_HEADER = 1 << 24
"""Largest JSON part accepted by :func:`decode`, bytes (a message is arrays, not text)."""


def _is_tensor(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _spec(x: Any, arrays: List[np.ndarray]) -> Any:
    if x is None or isinstance(x, (bool, str)):
        return {"v": x}
    if isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, np.ndarray):
        value = x.item() if isinstance(x, (np.integer, np.floating)) else x
        if isinstance(value, float) and not np.isfinite(value):
            return {"f": repr(value)}  # JSON has no NaN/inf
        return {"v": value}
    if _is_tensor(x):
        arr = x.detach().cpu().contiguous().numpy()
        arrays.append(np.ascontiguousarray(arr))
        return {"a": len(arrays) - 1, "torch": True}
    if isinstance(x, np.ndarray):
        if x.dtype.kind not in "biuf":
            raise InputValidationError(f"arraywire sends numeric and bool arrays only; got dtype {x.dtype}")
        arrays.append(np.ascontiguousarray(x))
        return {"a": len(arrays) - 1}
    if isinstance(x, dict):
        if not all(isinstance(k, str) for k in x):
            raise InputValidationError("arraywire sends dicts with str keys only")
        return {"d": {k: _spec(v, arrays) for k, v in x.items()}}
    if isinstance(x, (list, tuple)):
        return {"l" if isinstance(x, list) else "t": [_spec(v, arrays) for v in x]}
    raise InputValidationError(f"arraywire cannot send a {type(x).__name__}")


def _layout(x: Any, arrays: List[np.ndarray], sig: list) -> None:
    """Collect the arrays of ``x`` in :func:`_spec`'s order and one hashable token per node: the
    tree's structure, its arrays' dtypes and shapes and its scalars, all that its spec depends on."""
    if _is_tensor(x):
        arr = np.ascontiguousarray(x.detach().cpu().contiguous().numpy())
        arrays.append(arr)
        sig.append((1, arr.dtype.str, arr.shape))
    elif isinstance(x, np.ndarray):
        if x.dtype.kind not in "biuf":
            raise InputValidationError(f"arraywire sends numeric and bool arrays only; got dtype {x.dtype}")
        arr = np.ascontiguousarray(x)
        arrays.append(arr)
        sig.append((2, arr.dtype.str, arr.shape))
    elif isinstance(x, dict):
        sig.append((3, tuple(x)))
        for v in x.values():
            _layout(v, arrays, sig)
    elif isinstance(x, (list, tuple)):
        sig.append((4 if isinstance(x, list) else 5, len(x)))
        for v in x:
            _layout(v, arrays, sig)
    elif x is None or isinstance(x, (bool, str, int, float, np.integer, np.floating)):
        sig.append((0, type(x), repr(x)))  # its value is in the spec
    else:
        raise InputValidationError(f"arraywire cannot send a {type(x).__name__}")


_TAILS: dict = {}
"""Layout tokens -> the JSON after the header (tree spec and array table) of a message of that
layout: a stream of messages of one layout (a Stage 2 job per step) pays for it once."""
_MAX_TAILS = 64


def encode(header: dict, tree: Any = None) -> bytes:
    """One message: ``header`` (JSON-able) and ``tree`` (see the module docstring)."""
    arrays: List[np.ndarray] = []
    sig: list = []
    _layout(tree, arrays, sig)
    key = tuple(sig)
    tail = _TAILS.get(key)
    if tail is None:
        spec = _spec(tree, [])  # raises for what cannot be sent: such a layout is never cached
        table, offset = [], 0
        for a in arrays:
            table.append([a.dtype.str, list(a.shape), offset, a.nbytes])
            offset += a.nbytes
        tail = (',"tree":' + json.dumps(spec, separators=(",", ":")) + ',"arrays":'
                + json.dumps(table, separators=(",", ":")) + "}").encode()
        if len(_TAILS) >= _MAX_TAILS:
            _TAILS.clear()
        _TAILS[key] = tail
    meta = b'{"header":' + json.dumps(header, separators=(",", ":")).encode() + tail
    return b"".join([_LEN.pack(len(meta)), meta] + [a.tobytes() for a in arrays])


def _build(spec: Any, arrays: List[np.ndarray]) -> Any:
    if not isinstance(spec, dict) or len(spec) not in (1, 2):
        raise InputValidationError("arraywire: malformed tree")
    if "v" in spec:
        return spec["v"]
    if "f" in spec:
        return float(spec["f"])
    if "a" in spec:
        arr = arrays[int(spec["a"])]
        if spec.get("torch"):
            import torch

            return torch.from_numpy(arr)
        return arr
    if "d" in spec:
        return {k: _build(v, arrays) for k, v in spec["d"].items()}
    if "l" in spec:
        return [_build(v, arrays) for v in spec["l"]]
    if "t" in spec:
        return tuple(_build(v, arrays) for v in spec["t"])
    raise InputValidationError("arraywire: malformed tree")


def decode(buf: bytes) -> Tuple[dict, Any]:
    """``(header, tree)`` of a message from :func:`encode`; writable private arrays.

    Raises:
        InputValidationError: a truncated or malformed message.
    """
    if len(buf) < _LEN.size:
        raise InputValidationError("arraywire: truncated message")
    (n,) = _LEN.unpack_from(buf)
    if n > MAX_HEADER or _LEN.size + n > len(buf):
        raise InputValidationError("arraywire: truncated message")
    try:
        meta = json.loads(bytes(buf[_LEN.size:_LEN.size + n]))
    except ValueError as exc:
        raise InputValidationError(f"arraywire: unreadable header ({exc})") from None
    base = _LEN.size + n
    arrays = []
    for dtype, shape, offset, nbytes in meta["arrays"]:
        dt = np.dtype(dtype)
        if dt.kind not in "biuf" or base + offset + nbytes > len(buf):
            raise InputValidationError("arraywire: malformed array table")
        arr = np.frombuffer(buf, dtype=dt, count=nbytes // max(dt.itemsize, 1), offset=base + offset)
        arrays.append(arr.reshape(shape).copy())  # private and writable: the buffer is the message's
    return meta["header"], _build(meta["tree"], arrays)
