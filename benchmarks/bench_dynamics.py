"""Stage 3 dynamic checks: cost per 8-frame segment, and what they flag on synthetic references.

    python benchmarks/bench_dynamics.py [--segments 100] [--repeats 5] [--motions ../shared/motions]

Cost: 8-frame segments cut from real clips (ground-aligned, 50 fps as the tracker gets them)
or, without the clips, from the nominal stand with noise; median ms per segment of each check
alone, the cheap default set (balance, penetration, float, skate) and all five, through
``DynamicScreen.check`` and through ``KinematicScreen.check`` next to the limit and sphere
checks. Synthetic: share of frames each check flags on references with a known verdict.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def median_ms(fn, items, repeats: int) -> tuple:
    """Median (CPU ms, wall ms) per call. CPU time (``process_time``) is the cost: on a shared
    machine a ``nice``'d process is preempted for tens of ms, which wall time counts."""
    for it in items[:5]:
        fn(it)
    cpu, wall = [], []
    for _ in range(repeats):
        for it in items:
            c, t = time.process_time(), time.perf_counter()
            fn(it)
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - t)
    return float(np.median(cpu) * 1e3), float(np.median(wall) * 1e3)


def real_segments(motions: Path, n: int, spec) -> list:
    from flowguard.dynamics.contacts import ground_offset
    from flowguard.commands.screen import load_clip

    segs = []
    paths = sorted(motions.glob("*.npz"))
    rng = np.random.default_rng(0)
    for p in paths:
        c = load_clip(p)
        rp = c["root_pos"].copy()
        rp[:, 2] -= ground_offset(spec, c["joint_pos"], rp, c["root_quat_wxyz"])
        for s in rng.choice(len(rp) - 8, size=max(1, n // len(paths) + 1), replace=False):
            segs.append((c["joint_pos"][s:s + 8], rp[s:s + 8], c["root_quat_wxyz"][s:s + 8], 1.0 / c["fps"]))
    return segs[:n]


def cost_table(segs, repeats: int) -> list:
    from flowguard.dynamics import DEFAULT_DYNAMIC_CHECKS, DYNAMIC_CHECKS
    from flowguard.dynamics.screen import DynamicScreen
    from flowguard.kinematic import ALL_CHECKS, KinematicScreen

    rows = []
    sets = [(c,) for c in DYNAMIC_CHECKS] + [DEFAULT_DYNAMIC_CHECKS, DYNAMIC_CHECKS]
    for checks in sets:
        s = DynamicScreen.for_g1(checks=checks)
        ms = median_ms(lambda a: s.check(a[0], a[1], a[2], a[3]), segs, repeats)
        if len(checks) == 1:
            label = checks[0]
        else:
            label = "default (" + ",".join(checks) + ")" if checks == DEFAULT_DYNAMIC_CHECKS else "all five"
        rows.append(("DynamicScreen " + label, ms))
    for label, checks in (("KinematicScreen default (limits + spheres)", ALL_CHECKS),
                          ("KinematicScreen default + dynamic default", ALL_CHECKS + DEFAULT_DYNAMIC_CHECKS),
                          ("KinematicScreen default + all dynamic", ALL_CHECKS + DYNAMIC_CHECKS)):
        k = KinematicScreen.for_g1(checks=checks)
        ms = median_ms(lambda a: k.check(a[0], a[3], root_pos=a[1], root_quat_wxyz=a[2]), segs, repeats)
        rows.append((label, ms))
    return rows


def synthetic_table(motions: Path | None) -> list:
    from flowguard.commands.screen import load_clip
    from flowguard.dynamics import DYNAMIC_CHECKS, synthetic
    from flowguard.dynamics.contacts import ground_offset
    from flowguard.dynamics.screen import DynamicScreen
    from flowguard.protocols import Segment

    screen = DynamicScreen.for_g1()
    spec = screen.spec
    cases = [("stand (feasible)", synthetic.stand(spec, 100)),
             ("lean 12 deg past the toes", synthetic.lean_past_toes(spec, 12.0, 100)),
             ("lean 20 deg past the toes", synthetic.lean_past_toes(spec, 20.0, 100)),
             ("levitation 0.3 m", synthetic.levitation(spec, 0.3, 100)),
             ("free fall 0.5 m (feasible)", synthetic.free_fall(spec, 0.5, 15))]
    if motions is not None and (motions / "gmt_dance.npz").exists():
        c = load_clip(motions / "gmt_dance.npz")
        rp = c["root_pos"].copy()
        rp[:, 2] -= ground_offset(spec, c["joint_pos"], rp, c["root_quat_wxyz"])
        dance = Segment(c["joint_pos"], rp, c["root_quat_wxyz"], c["fps"])
        cases += [("gmt_dance as recorded", dance)] + [
            (f"gmt_dance time-compressed x{f:g}", synthetic.time_compressed(dance, f)) for f in (2.0, 3.0)]
    rows = []
    for label, seg in cases:
        rep = screen.check(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz, 1.0 / seg.fps)
        rows.append((label, seg.num_frames, {c: rep.results[c].share for c in DYNAMIC_CHECKS}, float(rep.frame_flags.mean())))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--motions", type=Path, default=ROOT.parent / "shared" / "motions")
    args = ap.parse_args(argv)
    from flowguard.dynamics import DYNAMIC_CHECKS
    from flowguard.robot import RobotSpec

    spec = RobotSpec.g1()
    motions = args.motions if args.motions.is_dir() else None
    if motions is not None:
        segs = real_segments(motions, args.segments, spec)
        what = f"{len(segs)} 8-frame segments of the real clips"
    else:
        rng = np.random.default_rng(0)
        segs = [(spec.nominal_q + np.cumsum(rng.normal(0, 0.002, (8, 29)), 0), np.tile(spec.nominal_root_pos, (8, 1)),
                 np.tile(spec.nominal_root_quat_wxyz, (8, 1)), 0.02) for _ in range(args.segments)]
        what = f"{len(segs)} noisy 8-frame stands (no clips found)"
    print(f"Cost per 8-frame segment ({what}; median of {args.repeats} passes)\n")
    print("| checks | median CPU ms | median wall ms |\n|---|---|---|")
    for label, (cpu, wall) in cost_table(segs, args.repeats):
        print(f"| {label} | {cpu:.3f} | {wall:.3f} |")
    print("\nShare of frames flagged (%)\n")
    print("| reference | frames | " + " | ".join(DYNAMIC_CHECKS) + " | any |\n|---|---|" + "---|" * (len(DYNAMIC_CHECKS) + 1))
    for label, n, shares, anyf in synthetic_table(motions):
        print(f"| {label} | {n} | " + " | ".join(f"{100 * shares[c]:.0f}" for c in DYNAMIC_CHECKS) + f" | {100 * anyf:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
