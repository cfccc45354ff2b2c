"""The adversarial suite at size: many sessions of random tricks, every executed frame judged by the URDF.

    python benchmarks/bench_adversarial.py [--sessions 300] [--steps 20] [--hang-every 50]

Each session wraps a fresh :class:`flowguard.testing.AdversarialGenerator` playing a random
sequence of :data:`flowguard.testing.TRICKS` behind the Gate (generator budget 100 ms), via
:func:`flowguard.testing.run_adversarial_session`. Printed: cases (steps) run, unsafe frames
executed (oracle: limits read from the URDF by Pinocchio), loop crashes, executed segments
that changed after their step returned, emergencies, accepted/rejected. Exit 1 unless the
unsafe, crash and changed counts are all 0.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from gate_parts import DIM, make_gate, make_parts  # noqa: E402

from flowguard.gate import StageBudgets  # noqa: E402
from flowguard.kinematic import KinematicScreen  # noqa: E402
from flowguard.testing import TRICKS, AdversarialGenerator, URDFLimitOracle, run_adversarial_session  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=300)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--hang-every", type=int, default=50, help="one session in N may hang (0.25 s each)")
    args = ap.parse_args()
    spec = KinematicScreen.for_g1().spec
    gate = make_gate(spec, make_parts(), budgets=StageBudgets(generator_ms=100.0))
    oracle = URDFLimitOracle.g1()
    rng = np.random.default_rng(0)
    total: collections.Counter = collections.Counter()
    per_trick: collections.Counter = collections.Counter()
    t0 = time.perf_counter()
    for s in range(args.sessions):
        pool = list(TRICKS) if args.hang_every and s % args.hang_every == 0 else [t for t in TRICKS if t != "hang"]
        tricks = [pool[i] for i in rng.integers(len(pool), size=args.steps)]
        per_trick.update(tricks)
        gen = AdversarialGenerator(spec, tricks, embedding_dim=DIM, seed=s)
        total.update(run_adversarial_session(gate, gen, oracle, ["walk forward", "wave", "squat down"],
                                             steps=args.steps, seed=s))
    print(f"{total['sessions']} sessions, {total['steps']} steps (cases) in {time.perf_counter() - t0:.0f} s")
    for key in ("accepted", "rejected", "unsafe_frames", "crashes", "changed_after_return", "off_rate",
                "emergencies", "resets"):
        print(f"  {key}: {total[key]}")
    print("tricks played:", dict(sorted(per_trick.items())))
    return 0 if total["unsafe_frames"] == total["crashes"] == total["changed_after_return"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
