"""Stage 3 against the URDF: >= 1e5 segments on, inside and one ulp outside the limits.

    python benchmarks/bench_stage3_oracle.py [--n 100000] [--seed 0]

Each segment of :func:`flowguard.testing.near_limit_segments` is screened by
``KinematicScreen`` (position, velocity, acceleration) and judged by
:class:`flowguard.testing.URDFLimitOracle` (limits read from the URDF by Pinocchio
at full precision, acceleration derived with ``computeMinverse``). A false accept
(the screen passes a segment the oracle finds a violation in) must never happen;
false rejects (the screen refuses what the oracle allows, e.g. accelerations within
the oracle's 1e-9 tolerance) are counted. Exit 1 on any false accept.
"""

from __future__ import annotations

import argparse
import collections
import time

from flowguard.kinematic import KinematicScreen
from flowguard.testing import URDFLimitOracle, near_limit_segments


def run(n: int, seed: int = 0) -> dict:
    screen = KinematicScreen.for_g1(checks=("position", "velocity", "acceleration"))
    oracle = URDFLimitOracle.g1()
    by_kind = collections.defaultdict(lambda: collections.Counter())
    t0 = time.perf_counter()
    for kind, q, prev, dt in near_limit_segments(oracle, screen.spec.nominal_q, n, seed=seed):
        ok = screen.check(q, dt, prev=prev).ok
        unsafe = bool(oracle.frame_violations(q, dt, prev).any())
        c = by_kind[kind]
        c["n"] += 1
        c["screen_accepts"] += ok
        c["false_accepts"] += ok and unsafe
        c["false_rejects"] += (not ok) and (not unsafe)
    total = collections.Counter()
    for c in by_kind.values():
        total.update(c)
    return {"by_kind": {k: dict(v) for k, v in by_kind.items()}, "total": dict(total),
            "seconds": time.perf_counter() - t0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    result = run(args.n, args.seed)
    print("| kind | segments | screen accepts | false accepts | false rejects |")
    print("|---|---|---|---|---|")
    for kind, c in sorted(result["by_kind"].items()):
        print(f"| {kind} | {c['n']} | {c.get('screen_accepts', 0)} | {c.get('false_accepts', 0)} | {c.get('false_rejects', 0)} |")
    t = result["total"]
    print(f"| all | {t['n']} | {t.get('screen_accepts', 0)} | {t.get('false_accepts', 0)} | {t.get('false_rejects', 0)} |")
    print(f"\n{t['n']} segments in {result['seconds']:.1f} s")
    return 1 if t.get("false_accepts", 0) else 0


if __name__ == "__main__":
    raise SystemExit(main())
