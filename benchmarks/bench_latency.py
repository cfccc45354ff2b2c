"""Experiment 4: per-step latency of the generator and the Gate's stages (paper Table III layout).

    python benchmarks/bench_latency.py [--runs 100] [--csv evaluation/latency.csv]

Rows: the generator (+Guid., NFE 10; +Guid.&Reflow, NFE 1), then + Stage 1, + Stage 2,
+ Stage 3 added to the NFE-1 generator run by run (cumulative median ± std, p99, Hz =
1000 / median), and apart from the loop: the MiniLM text encoder on a new prompt each
run and the tracker's 50 Hz frame step (10 physics steps, QP at 250 Hz). Same rows as
``flowguard evaluate latency`` (which runs it on the arms of ``examples/arms.toml``). One torch
thread, on whatever else shares this CPU (say so when quoting the numbers).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from flowguard.eval.context import RunContext
    from flowguard.eval.latency import run_latency
    from flowguard.eval.plan import load_plan

    plan = load_plan(ROOT / "examples" / "arms.toml")  # the reference application's arms, Gate and tracker
    df = run_latency(plan.arms_of("latency"), RunContext.from_plan(plan, app_dir=str(ROOT)), runs=args.runs)
    print(f"\n{args.runs} runs per component, 1 torch thread, shared 2-core CPU\n")
    print("| Pipeline component | Added (ms) | Latency (ms) | p99 (ms) | Freq. (Hz) |")
    print("|---|---|---|---|---|")
    for r in df.itertuples(index=False):
        added = "-" if r.added_median_ms != r.added_median_ms else f"{r.added_median_ms:.3f} ± {r.added_std_ms:.3f}"
        print(f"| {r.component} | {added} | {r.median_ms:.2f} ± {r.std_ms:.2f} | {r.p99_ms:.2f} | {r.hz:.1f} |")
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        df.to_csv(args.csv, index=False, float_format="%.4g")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
