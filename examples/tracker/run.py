"""Track a motion clip (or the nominal standing pose) with the G1 in MuJoCo.

    python -m examples.tracker.run --clip PATH [--seconds S] [--flight hold|jump] --json
    python -m examples.tracker.run --seconds 60 --json      # stand on the nominal pose

Prints one JSON object: success, fall_frame, frames, e_mpjpe_mm (root-relative),
e_gmpjpe_mm (global), e_dof_deg, torque_saturation_rate, qp_failures, wall_s.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from .reference import load_clip, nominal_reference
from .tracker import track


def _clean(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Track a G1 clip in MuJoCo with the whole-body QP tracker.")
    ap.add_argument("--clip", help="npz clip in the shared/motions layout; omitted: nominal pose")
    ap.add_argument("--seconds", type=float, default=None, help="track only the first S seconds (nominal: default 10)")
    ap.add_argument("--qp-every", type=int, default=2, help="physics steps (2 ms) between QP solves")
    ap.add_argument("--flight", choices=("hold", "jump"), default="jump",
                    help="reference flight phases: jump (v6, default) or hold the takeoff stance (v4)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (default: key=value lines)")
    args = ap.parse_args(argv)
    if args.clip:
        ref, seconds = load_clip(args.clip), args.seconds
    else:
        ref, seconds = nominal_reference(args.seconds or 10.0), None
    result = track(ref, seconds=seconds, qp_every=args.qp_every, flight=args.flight)
    summary = {k: _clean(v) for k, v in result.summary().items()}
    if args.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"{k}={v}")
    return 0 if result.success else 1


if __name__ == "__main__":
    sys.exit(main())
