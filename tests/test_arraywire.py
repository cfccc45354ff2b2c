"""flowguard.arraywire: array messages between processes, exact round trips, no pickle."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch

from flowguard import arraywire
from flowguard.errors import InputValidationError


def test_round_trip_is_exact_in_dtype_shape_type_and_value():
    rng = np.random.default_rng(0)
    tree = {"z": torch.randn(2, 3, dtype=torch.float64), "u": 0.25, "n": 7, "ok": True, "none": None,
            "nan": float("nan"), "inf": float("-inf"), "s": "walk",
            "cond": {"hist": torch.randn(1, 2, 56), "cfg": (np.float32(1.5), [np.arange(3, dtype=np.int16)])},
            "probes": [rng.standard_normal((8, 64)), np.zeros((0, 4), np.float32)], "mask": np.array([True, False])}
    header, back = arraywire.decode(arraywire.encode({"kind": "probe", "step": 3}, tree))
    assert header == {"kind": "probe", "step": 3}
    assert isinstance(back["z"], torch.Tensor) and back["z"].dtype == torch.float64
    assert torch.equal(back["z"], tree["z"]) and torch.equal(back["cond"]["hist"], tree["cond"]["hist"])
    assert back["u"] == 0.25 and back["n"] == 7 and back["ok"] is True and back["none"] is None and back["s"] == "walk"
    assert np.isnan(back["nan"]) and back["inf"] == float("-inf")
    assert isinstance(back["cond"]["cfg"], tuple) and back["cond"]["cfg"][0] == 1.5
    np.testing.assert_array_equal(back["cond"]["cfg"][1][0], tree["cond"]["cfg"][1][0])
    assert back["cond"]["cfg"][1][0].dtype == np.int16
    np.testing.assert_array_equal(back["probes"][0], tree["probes"][0])
    assert back["probes"][1].shape == (0, 4) and back["mask"].dtype == bool
    back["probes"][0][0, 0] = 1.0  # private, writable arrays


def test_what_cannot_cross_is_refused():
    with pytest.raises(InputValidationError, match="cannot send"):
        arraywire.encode({}, {"x": object()})
    with pytest.raises(InputValidationError, match="numeric"):
        arraywire.encode({}, np.array(["a"], dtype=object))
    with pytest.raises(InputValidationError, match="str keys"):
        arraywire.encode({}, {1: 2})


def test_a_truncated_or_forged_message_is_a_typed_error_never_an_object():
    buf = arraywire.encode({"kind": "item"}, {"a": np.arange(10.0)})
    for bad in (buf[:2], buf[:10], buf[:-8]):
        with pytest.raises(InputValidationError):
            arraywire.decode(bad)
    meta = json.dumps({"header": {}, "tree": {"a": 0}, "arrays": [["|O", [1], 0, 8]]}).encode()
    with pytest.raises(InputValidationError, match="array table"):  # an object dtype would need pickle
        arraywire.decode(struct.pack("<I", len(meta)) + meta + b"\0" * 8)


def _reference_encode(header, tree):
    """The message format written out in full, without the layout cache (the oracle)."""
    arrays = []
    spec = arraywire._spec(tree, arrays)
    table, offset = [], 0
    for a in arrays:
        table.append([a.dtype.str, list(a.shape), offset, a.nbytes])
        offset += a.nbytes
    meta = json.dumps({"header": header, "tree": spec, "arrays": table}, separators=(",", ":")).encode()
    return b"".join([struct.pack("<I", len(meta)), meta] + [a.tobytes() for a in arrays])


def test_cached_layouts_give_the_bytes_of_the_full_encoding():
    from collections import OrderedDict, namedtuple

    Cond = namedtuple("Cond", "hist text")
    rng = np.random.default_rng(1)
    for step in range(8):  # layouts that come back (cache hits) while scalars and values change
        tree = {"z": torch.randn(1, 64 if step < 6 else 65), "u": [0.0, 0.5, float("nan")][step % 3],
                "cond": OrderedDict(hist=torch.randn(1, 2, 56), cfg=Cond(np.float32(step % 2), rng.random(3)),
                                    flags=[True, None, "walk", step % 2]),
                "probes": [rng.standard_normal((16 - step % 2, 64)).astype(np.float32)]}
        header = {"kind": "probe", "step": step}
        assert arraywire.encode(header, tree) == _reference_encode(header, tree)
        assert arraywire.encode(header, tree) == _reference_encode(header, tree)
    same_layout_other_scalar = {"a": np.zeros(2), "s": 1}
    assert arraywire.decode(arraywire.encode({}, {"a": np.zeros(2), "s": True}))[1]["s"] is True
    assert arraywire.decode(arraywire.encode({}, same_layout_other_scalar))[1]["s"] == 1
    with pytest.raises(InputValidationError, match="cannot send"):
        arraywire.encode({}, {"a": np.zeros(2), "s": object()})
