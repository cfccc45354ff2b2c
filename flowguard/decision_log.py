"""The JSON-lines decision log (one record per step) and its summary."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Iterable, List

from .errors import InputValidationError

LOG_SCHEMA = 1


class DecisionLog:
    """Append one JSON object per :class:`~flowguard.decision.Decision` to a file.

    Each line is flushed as it is written so a crash loses at most the step in
    flight. Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path, mode: str = "w"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, mode, encoding="utf-8")
        self.count = 0

    def write(self, decision) -> None:
        record = {"schema": LOG_SCHEMA, **decision.to_record()}
        self._fh.write(json.dumps(record, allow_nan=False) + "\n")
        self._fh.flush()
        self.count += 1

    def close(self) -> None:
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


REQUIRED_FIELDS = {"step": int, "accepted": bool, "stage": (str, type(None)), "fallback": bool, "held": bool,
                   "awaiting": bool, "total_ms": (int, float), "stages": dict}
"""Fields every decision record must have (and their JSON types) for :func:`summarize`."""


def read_log(path) -> List[dict]:
    """Records of a decision log.

    A last line without its newline that does not parse is what a crash in the
    middle of a write leaves: it is skipped with a warning. Any other malformed
    line, or a record without the fields :func:`summarize` needs, raises
    :class:`InputValidationError` with its line number.
    """
    records = []
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputValidationError(f"{path}: not a UTF-8 decision log ({exc.reason} at byte {exc.start})") from exc
    lines = text.split("\n")
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            if lineno == len(lines):  # no newline after it: cut off by a crash
                warnings.warn(f"{path}:{lineno}: skipped a truncated last line (the writer stopped mid-record)",
                              RuntimeWarning, stacklevel=2)
                continue
            raise InputValidationError(f"{path}:{lineno}: not a JSON object ({exc.msg})") from exc
        if not isinstance(record, dict):
            raise InputValidationError(f"{path}:{lineno}: not a flowguard decision record")
        for key, kind in REQUIRED_FIELDS.items():
            if key not in record:
                raise InputValidationError(f"{path}:{lineno}: decision record lacks {key!r}")
            if not isinstance(record[key], kind) or (kind is int and isinstance(record[key], bool)):
                raise InputValidationError(f"{path}:{lineno}: {key!r} has the wrong type ({type(record[key]).__name__})")
        for name, stage in record["stages"].items():
            if not isinstance(stage, dict) or "status" not in stage or not isinstance(stage.get("latency_ms"), (int, float)):
                raise InputValidationError(f"{path}:{lineno}: stage {name!r} lacks status or latency_ms")
        records.append(record)
    return records


def summarize(records: Iterable[dict]):
    """Two tables: outcome counts, and latency percentiles per stage (ms).

    Returns:
        (counts, latency): pandas DataFrames. ``counts`` has one row per
        outcome (steps, accepted, rejected by each stage, fallback episodes,
        holds, steps awaiting a new command); ``latency`` one row per stage with
        n, p50, p90, p99 and max.
    """
    import pandas as pd

    records = list(records)
    rows = [("steps", len(records)), ("accepted", sum(r["accepted"] for r in records))]
    stages = sorted({r["stage"] for r in records if r["stage"]})
    for stage in stages:
        rows.append((f"rejected by {stage}", sum(r["stage"] == stage for r in records)))
    episodes = sum(1 for prev, r in zip([None] + records[:-1], records)
                   if not r["accepted"] and (prev is None or prev["accepted"]))
    rows += [
        ("fallback episodes", episodes),
        ("fallback segments", sum(bool(r["fallback"]) for r in records)),
        ("holds (fallback failed)", sum(bool(r["held"]) for r in records)),
        ("steps awaiting a new command", sum(bool(r["awaiting"]) for r in records)),
    ]
    counts = pd.DataFrame(rows, columns=["outcome", "steps"]).set_index("outcome")

    lat = []
    for r in records:
        for stage, s in r["stages"].items():
            if s["status"] not in ("disabled", "skipped"):
                lat.append((stage, float(s["latency_ms"])))
        lat.append(("total", float(r["total_ms"])))
    frame = pd.DataFrame(lat, columns=["stage", "ms"])
    if frame.empty:
        return counts, pd.DataFrame(columns=["n", "p50", "p90", "p99", "max"])
    grouped = frame.groupby("stage", sort=False)["ms"]
    latency = pd.DataFrame({
        "n": grouped.size(),
        "p50": grouped.quantile(0.5),
        "p90": grouped.quantile(0.9),
        "p99": grouped.quantile(0.99),
        "max": grouped.max(),
    })
    return counts, latency.round(3)
