"""``OUT/sim.json``, the decision log with the robot's state per step, and the frame record.

* ``sim.json``: success, min pelvis height, deadline misses, the controller's margin
  against its period, how far ahead of need the segments arrived (slack), latency
  percentiles per Gate stage, decision counts.
* ``decisions.jsonl``: one Gate decision per line (the :mod:`flowguard.decision_log`
  layout, so ``flowguard replay`` reads it) plus ``"sim"``: when it was generated,
  when it became available and when it played, and the robot's state then.
* ``sim_frames.npz``: per tick the robot's qpos, the reference sent, the source
  (0 Gate, 1 hold) and the segment index; what the video is rendered from.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import numpy as np

from ..decision_log import LOG_SCHEMA
from .loop import SimResult

PERCENTILES = (50, 90, 99)


def percentiles(xs) -> dict:
    """``{"n", "p50", "p90", "p99", "max"}`` of ``xs`` (ms), or ``{"n": 0}``."""
    xs = np.asarray(list(xs), dtype=float)
    if xs.size == 0:
        return {"n": 0}
    out = {"n": int(xs.size)}
    for p in PERCENTILES:
        out[f"p{p}"] = round(float(np.percentile(xs, p)), 3)
    out["max"] = round(float(xs.max()), 3)
    return out


def summary(result: SimResult, *, info: Optional[dict] = None) -> dict:
    """The ``sim.json`` object."""
    period_ms = result.period_s * 1e3
    margin = period_ms - result.tick_ms
    stage_ms: dict = {}
    for item in result.played:
        for name, stage in item.decision.stages.items():
            if stage.status not in ("disabled", "skipped"):
                stage_ms.setdefault(name, []).append(stage.latency_ms)
        stage_ms.setdefault("gate_step_total", []).append(item.decision.total_ms)
    decisions = [p.decision for p in result.played]
    rejected: dict = {}
    for d in decisions:
        if not d.accepted:
            rejected[d.stage] = rejected.get(d.stage, 0) + 1
    # Segments made before the controller started (the prefill) are ready at 0 by definition.
    slack = np.asarray([s for s, p in zip(result.slack_s, result.played) if not (p.started_s == 0.0 == p.ready_s)]) * 1e3
    out = {
        "success": bool(result.success),
        "min_pelvis_height": _f(result.min_pelvis_height),
        "fell": bool(result.fell),
        "fall_time_s": None if result.fall_tick is None else _f(result.times[result.fall_tick]),
        "deadline_misses": result.deadline_misses,
        "miss_episodes": [{"start_s": _f(result.times[k]), "ticks": int(n)} for k, n in result.miss_episodes],
        "stale_segments_discarded": len(result.discarded),
        "producer_error": result.producer_error,
        "clock": result.clock,
        "rate_hz": round(1.0 / result.period_s, 3),
        "ticks": int(result.times.size),
        "simulated_s": _f(result.times.size * result.period_s),
        "wall_s": _f(result.wall_s),
        "control_tick_ms": percentiles(result.tick_ms),
        "margin_ms": {
            "budget": round(period_ms, 3),
            "p50": _f(np.median(margin)) if margin.size else None,
            "p1": _f(np.percentile(margin, 1)) if margin.size else None,
            "min": _f(margin.min()) if margin.size else None,
            "ticks_over_budget": int(np.sum(margin < 0)),
        },
        "late_ticks": int(np.sum(result.late_ms > 0.5)) if result.clock == "realtime" else None,
        # how far behind the wall clock each tick started (real time only): a loop whose ticks overrun
        # the period falls behind, which the margin shows per tick and this shows accumulated
        "tick_late_ms": percentiles(result.late_ms) if result.clock == "realtime" and result.late_ms.size else None,
        "buffer_slack_ms": {
            "min": _f(slack.min()) if slack.size else None,
            "p50": _f(np.median(slack)) if slack.size else None,
        },
        "latency_ms": {name: percentiles(xs) for name, xs in stage_ms.items()},
        "decisions": {
            "played": len(decisions),
            "accepted": int(sum(d.accepted for d in decisions)),
            "rejected_by_stage": rejected,
            "fallback": int(sum(d.fallback for d in decisions)),
            "held": int(sum(d.held for d in decisions)),
        },
    }
    out.update(info or {})
    return out


def write(result: SimResult, out_dir, *, info: Optional[dict] = None) -> dict:
    """Write ``sim.json``, ``decisions.jsonl`` and ``sim_frames.npz`` to ``out_dir``; returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = summary(result, info=info)
    (out / "sim.json").write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    with open(out / "decisions.jsonl", "w", encoding="utf-8") as fh:
        for record in decision_records(result):
            fh.write(json.dumps(record, allow_nan=False) + "\n")
    np.savez_compressed(
        out / "sim_frames.npz", times=result.times, robot_q=result.robot_q, reference=result.reference,
        source=result.source, item=result.item, tick_ms=result.tick_ms,
    )
    return data


def decision_records(result: SimResult):
    """Decision-log records of the played and the discarded segments, in generation order."""
    rows = []
    for i, (item, k) in enumerate(zip(result.played, result.start_tick)):
        frames = np.flatnonzero(result.item == i)
        q = result.robot_q[k]
        sim: dict = {
            "played": True, "epoch": item.epoch, "started_s": _f(item.started_s), "ready_s": _f(item.ready_s),
            "played_s": _f(result.times[k]), "slack_ms": _f((result.times[k] - item.ready_s) * 1e3),
            "robot": {
                "pelvis_height": _f(q[2]),
                "min_pelvis_height": _f(result.robot_q[frames, 2].min()) if frames.size else None,
                "root_pos": [_f(x) for x in q[:3]], "root_quat_wxyz": [_f(x) for x in q[3:7]],
                "joint_pos": [round(float(x), 5) for x in q[7:]],
            },
        }
        rows.append((item.started_s, {"schema": LOG_SCHEMA, **item.decision.to_record(), "sim": sim}))
    for item in result.discarded:
        stale = {"played": False, "epoch": item.epoch, "started_s": _f(item.started_s), "ready_s": _f(item.ready_s),
                 "reason": "generated before a deadline-miss resync; discarded"}
        rows.append((item.started_s, {"schema": LOG_SCHEMA, **item.decision.to_record(), "sim": stale}))
    rows.sort(key=lambda r: r[0])
    return [r for _, r in rows]


def _f(x) -> Optional[float]:
    x = float(x)
    return round(x, 6) if math.isfinite(x) else None
