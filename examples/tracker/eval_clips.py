"""Track every real clip in ../shared/motions and write one CSV row per clip.

    python -m examples.tracker.eval_clips [--motions DIR] [--out clips.csv] [--procs 2] [--only SUBSET] [--option NAME=VALUE]

Prints a markdown summary (all clips, the quasi-static subset named in
:data:`QUASI_STATIC`, the dynamic rest, and the held-out dynamic clips of
``heldout_clips.txt`` separately from the tuning ones), success counts with Wilson 95 %
intervals. ``--only tuning`` never runs a held-out clip. At most 2 worker processes
(the project's CPU budget).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from functools import partial
from multiprocessing import get_context
from pathlib import Path

# Quasi-static clips, picked by name: squats, single-foot balance, steps, arm-heavy dances/poses.
QUASI_STATIC = (
    "asap_squat_level1", "asap_squat_level2", "asap_squat_level3", "gmt_squat",
    "asap_single_foot_balance_level1", "asap_single_foot_balance_level2",
    "asap_single_foot_balance_level3", "asap_single_foot_balance_level4",
    "asap_step_forward_back_level1", "asap_step_forward_back_level2",
    "asap_step_forward_back_level3", "asap_step_forward_back_level4",
    "asap_step_forward_forward_level1", "asap_step_forward_forward_level2",
    "asap_step_forward_forward_level3", "asap_step_forward_forward_level4",
    "asap_APT_level1", "asap_APT_level2", "asap_Bolt_level1", "asap_TigerWoods_level1", "gmt_dance",
)
FIELDS = ("clip", "quasi_static", "held_out", "success", "fall_frame", "frames", "e_mpjpe_mm", "e_gmpjpe_mm",
          "e_dof_deg", "torque_saturation_rate", "qp_failures", "flight_frames", "airborne_frames",
          "ref_airborne_frames", "both_airborne_frames", "ref_flights", "flights_followed", "wall_s", "sim_s")


def default_motions_dir() -> Path:
    env = os.environ.get("FLOWGUARD_MOTIONS")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "motions"


def _one(path: str, options: dict | None = None) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from .heldout import held_out
    from .reference import load_clip
    import numpy as np

    from .tracker import track

    name = Path(path).stem
    try:
        res = track(load_clip(path), **(options or {}))
        row = res.summary()
        followed, flights = res.flights_followed()
        both = int(np.sum(np.asarray(res.airborne, bool) & np.asarray(res.ref_airborne, bool)))
        row.update(flight_frames=res.flight_frames, airborne_frames=res.airborne_frames,
                   ref_airborne_frames=res.ref_airborne_frames, both_airborne_frames=both,
                   ref_flights=flights, flights_followed=followed, sim_s=round(len(res.saturation) * 0.02, 2))
    except Exception as e:  # noqa: BLE001 - one bad clip must not stop the table; it is reported
        row = {"success": False, "fall_frame": None, "frames": 0, "error": f"{type(e).__name__}: {e}"}
    row.update(clip=name, quasi_static=name in QUASI_STATIC, held_out=name in held_out())
    return row


def summarize(rows: list[dict]) -> str:
    """Markdown summary: success (Wilson 95 % interval) and mean errors per subset, then totals."""
    import numpy as np

    from flowguard.metrics import wilson_interval

    def flag(r, k):
        return str(r.get(k)).lower() == "true"

    out = ["| subset | clips | success | Wilson 95 % | mean E_mpjpe (mm) | mean E_gmpjpe (mm) | mean E_dof (deg) | mean sat. rate |",
           "|---|---|---|---|---|---|---|---|"]
    dyn = [r for r in rows if not flag(r, "quasi_static")]
    subsets = (("all", rows), ("quasi-static", [r for r in rows if flag(r, "quasi_static")]), ("dynamic", dyn),
               ("dynamic, tuning", [r for r in dyn if not flag(r, "held_out")]),
               ("dynamic, held-out", [r for r in dyn if flag(r, "held_out")]))
    for label, sel in subsets:
        if not sel:
            continue
        f = lambda k: np.nanmean([float(r.get(k)) if r.get(k) not in (None, "") else np.nan for r in sel])  # noqa: E731
        ok = sum(flag(r, "success") for r in sel)
        lo, hi = wilson_interval(ok, len(sel), 0.95)
        out.append(f"| {label} | {len(sel)} | {ok}/{len(sel)} ({100 * ok / len(sel):.0f}%) | {100 * lo:.0f}-{100 * hi:.0f} % | "
                   f"{f('e_mpjpe_mm'):.1f} | {f('e_gmpjpe_mm'):.1f} | {f('e_dof_deg'):.2f} | {f('torque_saturation_rate'):.4f} |")
    sat = sum(float(r.get("torque_saturation_rate") or 0) > 0 for r in rows)
    fails = sum(int(float(r.get("qp_failures") or 0)) for r in rows)
    wall = [float(r["wall_s"]) / float(r["sim_s"]) for r in rows if r.get("wall_s") not in (None, "") and float(r.get("sim_s") or 0) > 0]
    out.append(f"\nclips with torque saturation: {sat}; QP failures (all clips): {fails}; "
               f"wall time per simulated s: median {np.median(wall) if wall else float('nan'):.2f}")
    if any(r.get("ref_flights") not in (None, "") for r in rows):
        def total(k):
            return sum(int(float(r.get(k) or 0)) for r in rows)

        out.append(f"reference flights followed (robot airborne within 3 frames): {total('flights_followed')}/{total('ref_flights')}; "
                   f"airborne frames: robot {total('airborne_frames')}, reference {total('ref_airborne_frames')}, "
                   f"both {total('both_airborne_frames')}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, default=default_motions_dir())
    ap.add_argument("--out", type=Path, default=Path("tracker_clips.csv"))
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                    help="a Tracker option: NAME=0|1 for a boolean (ablations, e.g. flight_hold=0) or "
                         "NAME=WORD for a mode (e.g. flight=jump); repeatable")
    ap.add_argument("--only", choices=("all", "quasi", "tuning", "heldout"), default="all",
                    help="tuning: every clip except the held-out ones; heldout: only those")
    args = ap.parse_args(argv)
    options = {}
    for item in args.option:
        name, _, value = item.partition("=")
        if not name.isidentifier() or not (value in ("0", "1") or value.isidentifier()):
            print(f"--option must look like NAME=0, NAME=1 or NAME=WORD; got {item!r}", file=sys.stderr)
            return 2
        options[name] = (value == "1") if value in ("0", "1") else value
    from .tracker import FLIGHT_MODES

    if options.get("flight", "hold") not in FLIGHT_MODES:
        print(f"--option flight must be one of {', '.join(FLIGHT_MODES)}; got {options['flight']!r}", file=sys.stderr)
        return 2
    if not args.motions.is_dir():
        print(f"motions folder {args.motions} not found; set FLOWGUARD_MOTIONS", file=sys.stderr)
        return 2
    paths = sorted(str(p) for p in args.motions.glob("*.npz"))
    from .heldout import held_out

    if args.only == "quasi":
        paths = [p for p in paths if Path(p).stem in QUASI_STATIC]
    elif args.only == "tuning":
        paths = [p for p in paths if Path(p).stem not in held_out()]
    elif args.only == "heldout":
        paths = [p for p in paths if Path(p).stem in held_out()]
    # Longest first so the two workers finish together.
    paths.sort(key=lambda p: -os.path.getsize(p))
    rows = []
    with get_context("spawn").Pool(max(1, min(2, args.procs))) as pool:
        for row in pool.imap_unordered(partial(_one, options=options), paths):
            rows.append(row)
            print(json.dumps(row), flush=True)
    rows.sort(key=lambda r: r["clip"])
    with open(args.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[*FIELDS, "error"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    print(summarize(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
