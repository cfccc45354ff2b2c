"""Soak: 10k Gate steps with faults mixed in; memory must stay flat, latency is reported.

    python benchmarks/bench_soak.py [--steps 10000] [--no-tracemalloc]

The toy generator (:class:`flowguard.testing.ToyFlowGenerator`) runs behind the
full Gate (Stage 1 on a table encoder, Stage 2 central differences, Stage 3 with
sphere self-collision); at each step a fault is drawn (raise, NaN joints, wrong
joint count, a limit violation, NaN velocity field, no probe, wrong frame count,
an adversarial trick of :data:`flowguard.testing.TRICKS`, or none) and a prompt
(in distribution, out of distribution, NaN embedding, a 20 kB prompt). Every
executed segment is judged by the URDF oracle.

Printed: unsafe frames and loop crashes (both must be 0), resident memory (RSS)
and Python heap (tracemalloc) at every 1000 steps after a 1000-step warm-up, with
their growth, and latency percentiles per stage and per step (ms).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from gate_parts import DIM, OOD_PROMPT, ID_PROMPTS, make_gate, make_parts  # noqa: E402

from flowguard.decision_log import DecisionLog, read_log, summarize  # noqa: E402
from flowguard.gate import StageBudgets  # noqa: E402
from flowguard.kinematic import KinematicScreen  # noqa: E402
from flowguard.testing import TRICKS, AdversarialGenerator, URDFLimitOracle  # noqa: E402

TOY_FAULTS = [None] * 6 + ["raise", "nan_joints", "wrong_joints", "limit", "velocity_nan", "no_probe", "wrong_frames"]
SAFE_TRICKS = [t for t in TRICKS if t != "hang"]  # a hang costs 0.25 s; covered by the adversarial suite


def rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * resource.getpagesize()
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def soak(steps: int, trace: bool, seed: int = 0) -> dict:
    spec = KinematicScreen.for_g1().spec
    gate = make_gate(spec, make_parts(), budgets=StageBudgets(generator_ms=1000.0))
    oracle = URDFLimitOracle.g1()
    rng = np.random.default_rng(seed)
    gen = AdversarialGenerator(spec, ["honest"], embedding_dim=DIM, seed=seed)
    guarded = gate.wrap(gen, seed=seed)
    prompts = ID_PROMPTS + [OOD_PROMPT, "nan prompt", "x" * 20_000]
    unsafe = crashes = 0
    memory = []
    # Decisions go to flowguard's own log file (flushed per line), not a list: the soak must
    # measure the Gate's memory, not a growing record of it.
    log_path = Path(tempfile.mkdtemp(prefix="flowguard-soak-")) / "decisions.jsonl"
    log = DecisionLog(log_path)
    guarded.log = log
    if trace:
        tracemalloc.start()
    for k in range(steps):
        gen.fault = TOY_FAULTS[rng.integers(len(TOY_FAULTS))]
        gen.tricks = [SAFE_TRICKS[rng.integers(len(SAFE_TRICKS))] if rng.random() < 0.2 else "honest"]
        gen.step_index = 0
        gen.buffers.clear()
        prev = guarded.state.history
        try:
            d = guarded.step(prompts[rng.integers(len(prompts))])
        except Exception:  # noqa: BLE001 - counted: must never happen
            crashes += 1
            continue
        unsafe += oracle.unsafe_frames(d.executed.joint_pos, 1.0 / d.executed.fps, prev.joint_pos)
        if (k + 1) % 1000 == 0:
            heap = tracemalloc.get_traced_memory()[0] if trace else 0
            memory.append((k + 1, rss_bytes(), heap))
    if trace:
        tracemalloc.stop()
    log.close()
    return {"unsafe": unsafe, "crashes": crashes, "records": read_log(log_path), "memory": memory}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--no-tracemalloc", action="store_true", help="RSS only (tracemalloc slows every step)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    # Latency from a run without tracemalloc (it slows every allocation); memory from one with it.
    plain = soak(args.steps, trace=False)
    traced = None if args.no_tracemalloc else soak(args.steps, trace=True)
    counts, latency = summarize(plain["records"])
    print(f"steps {args.steps}: unsafe frames {plain['unsafe'] + (traced['unsafe'] if traced else 0)}, "
          f"loop crashes {plain['crashes'] + (traced['crashes'] if traced else 0)}")
    print(counts.to_string())
    print("\nlatency per stage (ms), run without tracemalloc")
    print(latency.to_string())
    print("\n| after step | RSS MB (plain) | RSS MB (traced) | tracemalloc heap MB |")
    print("|---|---|---|---|")
    for i, (k, rss, _) in enumerate(plain["memory"]):
        t_rss, heap = (traced["memory"][i][1], traced["memory"][i][2]) if traced else (0, 0)
        print(f"| {k} | {rss / 1e6:.1f} | {t_rss / 1e6:.1f} | {heap / 1e6:.3f} |")
    mem = plain["memory"]
    if len(mem) >= 3:
        print(f"\nRSS growth from step {mem[0][0]} to {mem[-1][0]}: {(mem[-1][1] - mem[0][1]) / 1e6:+.2f} MB")
    if traced and len(traced["memory"]) >= 3:
        tm = traced["memory"]
        print(f"tracemalloc heap growth from step {tm[0][0]} to {tm[-1][0]}: {(tm[-1][2] - tm[0][2]) / 1e6:+.3f} MB")
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 1 if plain["unsafe"] or plain["crashes"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
