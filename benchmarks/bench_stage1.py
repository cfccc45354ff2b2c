"""Stage-1 timing: scoring after encoding, batched throughput, MiniLM encoding.

Run: ``python benchmarks/bench_stage1.py [--repeats 200]``. Prints markdown
tables; every number is the median of repeated runs on this machine, single
thread. The baseline for scoring is the textbook ``solve(Sigma, x - mu)`` per
call, measured in the same run, so the ratio shows what the precomputed
whitening factor buys. Paper (SafeFlow, Sec. IV): 0.006 ms per prompt scoring.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

# One BLAS thread, set before numpy loads: the gate shares the CPU with a controller.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_scoring(repeats: int, batch: int) -> list[tuple]:
    from flowguard.semantic import MahalanobisScorer

    rng = np.random.default_rng(0)
    rows = []
    for D in (384, 512):
        X = rng.normal(size=(94, D))
        s = MahalanobisScorer().fit(X).calibrate()
        x1 = rng.normal(size=(1, D))
        xb = rng.normal(size=(batch, D))
        cov, mu = s.covariance_, s.mean_

        def baseline():
            d = x1[0] - mu
            return d @ np.linalg.solve(cov, d)

        t_base = _median_s(baseline, repeats)
        t_score = _median_s(lambda: s.score(x1), repeats)
        t_core = _median_s(lambda: s._d2(x1), repeats)
        t_decide = _median_s(lambda: s.decide(x1), repeats)
        t_batch = _median_s(lambda: s.score(xb), max(5, repeats // 20))
        rows.append((D, t_base, t_score, t_core, t_decide, t_batch))
    return rows


def bench_encoder(repeats: int, batch: int):
    import torch

    from flowguard.encoders import MiniLMEncoder, read_prompt_file

    torch.set_num_threads(1)
    prompts = read_prompt_file(REPO / "calibration" / "id_prompts.txt")
    prompts = (prompts * (batch // len(prompts) + 1))[:batch]
    enc = MiniLMEncoder(num_threads=1)
    t_load0 = time.perf_counter()
    enc.encode(["warm up"])
    t_load = time.perf_counter() - t_load0
    i = iter(range(10**9))
    t1 = _median_s(lambda: enc.encode([prompts[next(i) % len(prompts)]]), repeats)
    tb = _median_s(lambda: enc.encode(prompts), max(3, repeats // 40))
    return t_load, t1, tb / len(prompts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--batch", type=int, default=4096, help="rows per batched scoring call")
    ap.add_argument("--encode-batch", type=int, default=256)
    ap.add_argument("--skip-encoder", action="store_true")
    args = ap.parse_args()

    ms = 1e3
    print(f"## Stage 1 scoring after encoding (median of {args.repeats}, 1 thread)\n")
    print("| D | baseline solve() per prompt (ms) | score() per prompt (ms) | core d^2 only (ms) "
          "| decide() per prompt (ms) | speed-up vs baseline | batched score (prompts/s) "
          "| batched per prompt (ms) |")
    print("|---|---|---|---|---|---|---|---|")
    for D, tb, ts, tc, td, tbatch in bench_scoring(args.repeats, args.batch):
        print(f"| {D} | {tb * ms:.4f} | {ts * ms:.4f} | {tc * ms:.4f} | {td * ms:.4f} | {tb / ts:.1f}x "
              f"| {args.batch / tbatch:,.0f} | {tbatch / args.batch * ms:.5f} |")
    print("\nPaper (SafeFlow Sec. IV): 0.006 ms per prompt for the Mahalanobis check.")

    if args.skip_encoder:
        return
    t_load, t1, tper = bench_encoder(max(20, args.repeats // 4), args.encode_batch)
    print("\n## MiniLM encoder (all-MiniLM-L6-v2, CPU, 1 thread)\n")
    print("| model load (s, once per process) | batch 1 (ms/prompt) "
          f"| batch {args.encode_batch} (ms/prompt) | batching speed-up |")
    print("|---|---|---|---|")
    print(f"| {t_load:.2f} | {t1 * ms:.2f} | {tper * ms:.2f} | {t1 / tper:.1f}x |")


if __name__ == "__main__":
    main()
