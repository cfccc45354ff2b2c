"""Track every real clip in ../shared/motions and write one CSV row per clip.

    python -m examples.tracker.eval_clips [--motions DIR] [--out clips.csv] [--procs 2] [--only quasi]

Prints a markdown summary (all clips, and the quasi-static subset named in
:data:`QUASI_STATIC`). At most 2 worker processes (the project's CPU budget).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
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
FIELDS = ("clip", "quasi_static", "success", "fall_frame", "frames", "e_mpjpe_mm", "e_gmpjpe_mm",
          "e_dof_deg", "torque_saturation_rate", "qp_failures", "wall_s")


def default_motions_dir() -> Path:
    env = os.environ.get("FLOWGUARD_MOTIONS")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "motions"


def _one(path: str) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from .reference import load_clip
    from .tracker import track

    name = Path(path).stem
    try:
        row = track(load_clip(path)).summary()
    except Exception as e:  # noqa: BLE001 - one bad clip must not stop the table; it is reported
        row = {"success": False, "fall_frame": None, "frames": 0, "error": f"{type(e).__name__}: {e}"}
    row.update(clip=name, quasi_static=name in QUASI_STATIC)
    return row


def summarize(rows: list[dict]) -> str:
    """Markdown summary table: success rate and mean errors for all and quasi-static clips."""
    import numpy as np

    out = ["| subset | clips | success | mean E_mpjpe (mm) | mean E_gmpjpe (mm) | mean E_dof (deg) | mean sat. rate |",
           "|---|---|---|---|---|---|---|"]
    for label, sel in (("all", rows), ("quasi-static", [r for r in rows if r["quasi_static"]]),
                       ("dynamic", [r for r in rows if not r["quasi_static"]])):
        if not sel:
            continue
        f = lambda k: np.nanmean([float(r.get(k) if r.get(k) is not None else np.nan) for r in sel])  # noqa: E731
        ok = sum(bool(r["success"]) for r in sel)
        out.append(f"| {label} | {len(sel)} | {ok}/{len(sel)} ({100 * ok / len(sel):.0f}%) | {f('e_mpjpe_mm'):.1f} | "
                   f"{f('e_gmpjpe_mm'):.1f} | {f('e_dof_deg'):.2f} | {f('torque_saturation_rate'):.4f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, default=default_motions_dir())
    ap.add_argument("--out", type=Path, default=Path("tracker_clips.csv"))
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--only", choices=("all", "quasi"), default="all")
    args = ap.parse_args(argv)
    if not args.motions.is_dir():
        print(f"motions folder {args.motions} not found; set FLOWGUARD_MOTIONS", file=sys.stderr)
        return 2
    paths = sorted(str(p) for p in args.motions.glob("*.npz"))
    if args.only == "quasi":
        paths = [p for p in paths if Path(p).stem in QUASI_STATIC]
    # Longest first so the two workers finish together.
    paths.sort(key=lambda p: -os.path.getsize(p))
    rows = []
    with get_context("spawn").Pool(max(1, min(2, args.procs))) as pool:
        for row in pool.imap_unordered(_one, paths):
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
