"""Per-step latency of each arm's generator and of the Gate's stages (the paper's Table III layout)."""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from .context import RunContext
from .rollout import gate_of, generator_of, initial_history, tracker_of

HISTORY_RESET_EVERY = 25  # runs: restart from the initial history so a long run does not drift


def _stats(ms: Sequence[float]) -> dict:
    a = np.asarray(ms, dtype=np.float64)
    med = float(np.median(a))
    return {"median_ms": med, "std_ms": float(np.std(a)), "p99_ms": float(np.percentile(a, 99)),
            "hz": 1e3 / med if med > 0 else float("inf"), "runs": int(a.size)}


def run_latency(arms: Sequence, ctx: RunContext, runs: int = 100, prompt: str = "walk forward"):
    """Latency of one generation step of each arm's generator, then of the stages added to the last.

    Generator rows time ``sample`` without a probe. "+ Stage k" rows add, run by run, to the
    last arm's generator: the Stage 1 decision on a cached embedding, the Stage 2 probe (the
    monitor's own latency during a probed sample) and the Stage 3 screen of the segment, and
    report the cumulative sums. The text encoder (a new prompt each run, uncached) and the
    tracker's step (one reference frame, the robot standing) are reported apart.

    Args:
        arms: :class:`~flowguard.eval.plan.Arm` whose generators are timed (labels: ``arm.label``
            or ``arm.name``).
        ctx: needs ``gate`` (its stages are timed) and ``tracker``.
        runs: timed runs per row.

    Returns:
        DataFrame with columns ``component, added_median_ms, added_std_ms, median_ms, std_ms, p99_ms, hz, runs``.
    """
    import pandas as pd

    from ..instability import InstabilityMonitor

    gate = gate_of(ctx.gate, ctx.app_dir)
    enc = gate.encoder
    emb = np.asarray(enc.encode([prompt]), dtype=np.float32)[0]
    rows = []
    timed = []
    for arm in arms:
        gen = generator_of(arm.generator, ctx.app_dir)
        hist = initial_history(gen, ctx.robot)
        gen.sample(hist, emb, seed=0)  # warm-up (lazy kernels)
        ms, segs = [], []
        for k in range(runs):
            if k % HISTORY_RESET_EVERY == 0:
                hist = initial_history(gen, ctx.robot)
            t0 = time.perf_counter()
            seg = gen.sample(hist, emb, seed=k)
            ms.append(1e3 * (time.perf_counter() - t0))
            segs.append((hist, seg))
            hist = seg.tail(int(gen.history_frames))
        rows.append({"component": f"Generator ({arm.label or arm.name})", **_stats(ms)})
        timed.append((gen, np.asarray(ms), segs))
    gen, gen_ms, segs = timed[-1]
    s1 = []
    for _ in range(runs):
        t0 = time.perf_counter()
        if gate.semantic is not None:
            gate.semantic.decide(emb[None, :])
        s1.append(1e3 * (time.perf_counter() - t0))
    s2, s3 = [], []
    if gate.instability is not None:
        mon = InstabilityMonitor(tau_stab=gate.instability.tau_stab, num_probes=gate.instability.num_probes,
                                 method="auto", seed=0)
        mon.begin_step()  # one probed sample first: "auto" calibrates its method once
        gen.sample(segs[0][0], emb, probe=mon, seed=0)
        mon.end_step()
    for k, (hist, seg) in enumerate(segs):
        if gate.instability is not None:
            mon.begin_step()
            gen.sample(hist, emb, probe=mon, seed=k)
            s2.append(float(mon.end_step().latency_ms))
        else:
            s2.append(0.0)
        t0 = time.perf_counter()
        gate.kinematic.check(seg.joint_pos, 1.0 / float(seg.fps), prev=hist.joint_pos[-2:], root_pos=seg.root_pos,
                             root_quat_wxyz=seg.root_quat_wxyz)
        s3.append(1e3 * (time.perf_counter() - t0))
    cum = gen_ms.copy()
    for label, added in (("+ Stage 1 (semantic OOD)", s1), ("+ Stage 2 (generation instability)", s2),
                         ("+ Stage 3 (kinematic screen)", s3)):
        cum = cum + np.asarray(added)
        a = _stats(added)
        rows.append({"component": label, "added_median_ms": a["median_ms"], "added_std_ms": a["std_ms"], **_stats(cum)})
    enc_ms = []
    for k in range(runs):
        t0 = time.perf_counter()
        enc.encode([f"{prompt} number {k}"])
        enc_ms.append(1e3 * (time.perf_counter() - t0))
    rows.append({"component": "Text encoder (separate, uncached)", **_stats(enc_ms)})
    rows.append({"component": "Tracker step (separate, per reference frame, standing)", **_tracker_step_ms(ctx, gen, runs)})
    cols = ["component", "added_median_ms", "added_std_ms", "median_ms", "std_ms", "p99_ms", "hz", "runs"]
    return pd.DataFrame(rows).reindex(columns=cols)


def _tracker_step_ms(ctx: RunContext, gen, runs: int) -> dict:
    """Median etc. of ``Tracker.step`` on a standing reference (the initial history's last frame held)."""
    from ..protocols import Segment

    h = initial_history(gen, ctx.robot)
    stand = Segment.hold(h.joint_pos[-1], h.root_pos[-1], h.root_quat_wxyz[-1], runs + 2, float(gen.fps))
    tracker = tracker_of(ctx)
    tracker.reset({"joint_pos": np.array(stand.joint_pos), "root_pos": np.array(stand.root_pos),
                   "root_quat_wxyz": np.array(stand.root_quat_wxyz), "fps": float(gen.fps)})
    tracker.step()
    ms = []
    for _ in range(runs):
        t0 = time.perf_counter()
        tracker.step()
        ms.append(1e3 * (time.perf_counter() - t0))
    return _stats(ms)
