"""Which weights a velocity field computes with: a checksum, and a cheap test that they changed.

A Stage 2 worker process builds its own copy of the generator's velocity field; its readings
count only while that copy computes with the same numbers as the field the generator calls.
:func:`field_fingerprint` hashes what a field reads: for a bound method ``obj.velocity``, every
torch module (its ``state_dict``: parameters and buffers), tensor and numpy array among
``obj``'s attributes, and ``obj`` itself when it is a module; ``obj``'s public float and str
attributes (its settings); and the field's qualified name.
:class:`FieldWatch` remembers a field's arrays and says, for a few microseconds per step,
whether any was modified or replaced since (torch's version counters; numpy contents), so the
full checksum is recomputed only then.
"""

from __future__ import annotations

import hashlib
import operator
import sys
from typing import Any, Callable, List, Tuple

import numpy as np


def _torch_module_type():
    torch = sys.modules.get("torch")
    return None if torch is None else torch.nn.Module


def _is_tensor(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def field_arrays(fn: Callable) -> List[Tuple[str, Any]]:
    """``(name, array)`` of the weights ``fn`` reads, in a fixed order (see the module docstring)."""
    owner = getattr(fn, "__self__", None)
    obj = owner if owner is not None else fn
    module_type = _torch_module_type()
    out: List[Tuple[str, Any]] = []
    if module_type is not None and isinstance(obj, module_type):
        out.extend(sorted(obj.state_dict(keep_vars=True).items()))
        return out
    for name, value in sorted(getattr(obj, "__dict__", {}).items()):
        if module_type is not None and isinstance(value, module_type):
            out.extend((f"{name}.{k}", t) for k, t in sorted(value.state_dict(keep_vars=True).items()))
        elif _is_tensor(value) or (isinstance(value, np.ndarray) and value.dtype.kind in "biuf"):
            out.append((name, value))
    return out


def field_settings(fn: Callable) -> List[Tuple[str, Any]]:
    """``(name, value)`` of the public float and str attributes of the field's owner (its settings;
    ints and private attributes are left out: counters and state change between calls)."""
    owner = getattr(fn, "__self__", None)
    items = getattr(owner, "__dict__", {}) if owner is not None else {}
    return [(k, v) for k, v in sorted(items.items())
            if not k.startswith("_") and isinstance(v, (float, str)) and not isinstance(v, bool)]


_VERSION = operator.attrgetter("_version")


def _tensor_state(tensors: list) -> list:
    """[data pointers..., version counters...] of ``tensors`` (an in-place write bumps the version;
    a replaced storage moves the pointer)."""
    if not tensors:
        return []
    return list(map(sys.modules["torch"].Tensor.data_ptr, tensors)) + list(map(_VERSION, tensors))


def _numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if _is_tensor(x) else np.asarray(x)


def field_fingerprint(fn: Callable) -> str:
    """Hex blake2b of the field's qualified name and of every weight it reads (names, dtypes, shapes, bytes)."""
    h = hashlib.blake2b(digest_size=16)
    owner = getattr(fn, "__self__", None)
    kind = type(owner) if owner is not None else fn
    h.update(f"{getattr(kind, '__module__', '')}.{getattr(kind, '__qualname__', type(kind).__qualname__)}."
             f"{getattr(fn, '__name__', '')}".encode())
    for name, value in field_settings(fn):
        h.update(f"|{name}={value!r}|".encode())
    for name, value in field_arrays(fn):
        arr = np.ascontiguousarray(_numpy(value))
        h.update(f"|{name}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


class FieldWatch:
    """Whether a field's weights may have changed since :meth:`mark` (cheap, checked every step).

    Each step: the field is the same object, its owner's attributes are the same objects, its
    public float/str settings are unchanged, and every tensor :meth:`mark` found keeps its data
    pointer and version counter (an in-place write, an optimiser step or ``load_state_dict`` bumps
    it); numpy arrays keep their contents (numpy keeps no version). A parameter *object* replaced
    inside a sub-module is found by the full walk every ``full_every`` calls.
    """

    def __init__(self, full_every: int = 100) -> None:
        self.full_every = int(full_every)
        self._fn_key: Any = None
        self._attrs: list = []
        self._marks: list = []
        self._settings: list = []
        self._calls = 0
        self._tensors: list = []  # the marked tensors, and their (data pointer, version) when marked
        self._tensor_state: list = []
        self._arrays: list = []  # the marked numpy arrays, and copies of their contents

    @staticmethod
    def _key(fn: Callable) -> tuple:
        return id(getattr(fn, "__self__", None)), id(getattr(fn, "__func__", fn))

    @staticmethod
    def _attr_ids(fn: Callable) -> list:
        owner = getattr(fn, "__self__", None)
        return [(k, id(v)) for k, v in sorted(getattr(owner, "__dict__", {}).items())] if owner is not None else []

    def mark(self, fn: Callable) -> None:
        self._fn_key, self._attrs, self._settings, self._calls = self._key(fn), self._attr_ids(fn), field_settings(fn), 0
        marks = []
        for _, value in field_arrays(fn):
            if _is_tensor(value):
                marks.append((value, value.data_ptr(), value._version, None))
            else:
                marks.append((value, None, None, np.array(value, copy=True)))
        self._marks = marks
        # Once per tensor object: a sub-module the owner also holds directly (the reference
        # generator's field inside its model) lists the same tensors twice.
        self._tensors = list({id(m[0]): m[0] for m in marks if m[3] is None}.values())
        self._tensor_state = _tensor_state(self._tensors)
        self._arrays = [(m[0], m[3]) for m in marks if m[3] is not None]

    def changed(self, fn: Callable) -> bool:
        """True when ``fn`` is another field than the one marked, or any of its weights changed."""
        self._calls += 1
        if self._key(fn) != self._fn_key or self._attr_ids(fn) != self._attrs or field_settings(fn) != self._settings:
            return True
        # One pass in C over the tensors (a per-tensor Python loop costs ~0.2 ms per step on a
        # cache-cold core, most of a Stage 2 hand-off).
        if self._tensors and _tensor_state(self._tensors) != self._tensor_state:
            return True
        for value, saved in self._arrays:
            if not np.array_equal(value, saved):
                return True
        if self._calls % self.full_every == 0:
            arrays = field_arrays(fn)
            if len(arrays) != len(self._marks) or any(a is not m[0] for (_, a), m in zip(arrays, self._marks)):
                return True
        return False
