"""Stage 3 latency: an 8-frame G1 segment, median of repeated runs.

    python benchmarks/bench_stage3.py

Rows: limits only (paper: 0.013 ms), + sphere self-collision, + convex (Coal).
The ratio column is against the limits-only row measured in the same run.
"""

from __future__ import annotations

import time

import numpy as np

from flowguard.kinematic import KinematicScreen


def median_ms(fn, repeats: int) -> float:
    for _ in range(min(20, repeats)):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def main() -> None:
    rng = np.random.default_rng(0)
    base = KinematicScreen.for_g1(checks=("position", "velocity", "acceleration"))
    spec = base.spec
    q = spec.nominal_q + np.cumsum(rng.normal(0, 0.002, (10, 29)), 0)
    prev, seg = q[:2], q[2:]
    rows = [("limits only", base, 2000, "<= 0.05"),
            ("+ spheres", KinematicScreen(spec), 1000, "<= 0.2"),
            ("+ convex (Coal)", KinematicScreen(spec, collision="convex"), 100, "<= 8")]
    assert all(s.check(seg, 0.02, prev=prev).ok for _, s, _, _ in rows)
    ref = None
    print("| check (8 frames, G1) | median ms | x limits | target ms |")
    print("|---|---|---|---|")
    for name, s, n, target in rows:
        ms = median_ms(lambda: s.check(seg, 0.02, prev=prev), n)
        ref = ref or ms
        print(f"| {name} | {ms:.4f} | {ms / ref:.1f} | {target} |")


if __name__ == "__main__":
    main()
