"""Fall prediction by the Stage 3 checks: per-window AUC with bootstrap intervals (docs/stage3-dynamics.md).

    python benchmarks/dynamics_falls.py --rollouts /tmp/dyn_rollouts --out /tmp/dyn_falls

Real clips: screened at their own fps after ground alignment (as ``flowguard screen``), with
the v3 tracker's fall frames from ``examples/tracker/results/clips.csv`` (50 fps, matched by time). Rollouts: the npz files of
``benchmarks/dynamics_rollouts.py`` (reference as tracked, fall frame, R per step). Each
sequence is screened whole (limits + the five dynamic checks); 10-frame windows before the
fall; label: the fall comes within 50 frames (1 s) after the window. Scores: share of flagged
frames per check, JV (any limit flag), the largest torque ratio and the deepest ZMP deficit,
and on rollouts Stage 2's R (max over the generation steps of the window). Writes
``windows.csv`` and ``auc.csv``/``auc.md`` to ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHECKS = ("balance", "torque", "penetration", "float", "skate")
LIMITS = ("position", "velocity", "acceleration")
GRID_FPS = 50.0  # the tracker's control rate: fall frames and windows are counted at it


def real_sequences(motions: Path, results: Path) -> list:
    """Each clip at its own fps, ground-aligned as ``flowguard screen`` does; the tracker's fall
    frames (50 fps) are matched by time in :func:`screen_windows`."""
    from flowguard.commands.screen import load_clip
    from flowguard.dynamics.contacts import ground_offset
    from flowguard.robot import RobotSpec

    spec = RobotSpec.g1()
    falls = {}
    with open(results) as fh:
        for row in csv.DictReader(fh):
            falls[row["clip"]] = int(row["fall_frame"]) if row["fall_frame"] else None
    out = []
    for p in sorted(motions.glob("*.npz")):
        if p.stem not in falls:
            continue
        ref = load_clip(p)
        ref["root_pos"] = ref["root_pos"].copy()
        ref["root_pos"][:, 2] -= ground_offset(spec, ref["joint_pos"], ref["root_pos"], ref["root_quat_wxyz"])
        out.append(dict(name=p.stem, group="real", ref=ref, fall=falls[p.stem], step_R=None, step_frames=None))
    return out


def rollout_sequences(folder: Path) -> list:
    out = []
    for p in sorted(folder.glob("*.npz")):
        if p.name.endswith(".tmp.npz"):
            continue
        with np.load(p, allow_pickle=False) as d:
            ref = {k: np.asarray(d[k]) for k in ("joint_pos", "root_pos", "root_quat_wxyz")}
            ref["fps"] = float(d["fps"])
            ff = int(d["fall_frame"])
            out.append(dict(name=p.stem, group=f"rollout-{d['variant']}-{d['group']}", ref=ref, fall=None if ff < 0 else ff,
                            step_R=np.asarray(d["step_R"]), step_frames=np.asarray(d["step_frames"])))
    return out


def screen_windows(seqs: list, window: int, horizon: int) -> list:
    from flowguard.dynamics.fall_prediction import window_labels, window_scores
    from flowguard.eval.analysis import window_table
    from flowguard.kinematic import KinematicScreen

    screen = KinematicScreen.for_g1(checks=LIMITS + CHECKS)
    rows = []
    for s in seqs:
        ref = s["ref"]
        rep = screen.check(ref["joint_pos"], 1.0 / ref["fps"], root_pos=ref["root_pos"], root_quat_wxyz=ref["root_quat_wxyz"])
        if not rep.values:
            raise RuntimeError(f"{s['name']}: screen rejected the input: {rep.reason}")
        per = {c: rep.kind_flags[c] for c in CHECKS}
        per["JV"] = np.any([rep.kind_flags[c] for c in LIMITS], axis=0)
        per["any dynamic"] = np.any([rep.kind_flags[c] for c in CHECKS], axis=0)
        per["torque ratio (max)"] = rep.values["torque"]
        # ZMP deficit = -margin; airborne or pulling frames have no ZMP: +inf when flagged, -inf when not
        zmp = rep.values["balance"]
        per["ZMP deficit (max)"] = np.where(np.isnan(zmp), np.where(rep.kind_flags["balance"], np.inf, -np.inf), -zmp)
        # Windows live on the tracker's 50 fps grid (its fall frames); a clip screened at its own
        # fps (30 fps linearly resampled to 50 gives spiky finite-difference accelerations) is
        # read at the nearest native frame.
        T_native = ref["joint_pos"].shape[0]
        T = int(np.floor((T_native - 1) / ref["fps"] * GRID_FPS + 1e-9)) + 1
        near = np.minimum(np.round(np.arange(T) / GRID_FPS * ref["fps"]).astype(int), T_native - 1)
        per = {k: np.asarray(v)[near] for k, v in per.items()}
        starts, labels = window_labels(T, s["fall"], window, horizon)
        sc = window_scores(per, starts, window, reduce={"torque ratio (max)": "max", "ZMP deficit (max)": "max"})
        if s["step_R"] is not None:
            valid = T if s["fall"] is None else min(T, s["fall"])
            wt = window_table(s["step_R"], np.zeros(valid), s["fall"], step_frames=s["step_frames"], window=window, horizon=horizon)
            R = dict(zip(wt["start"], wt["R"]))
            sc["R"] = np.array([R.get(int(a), np.nan) for a in starts])
        for k, a in enumerate(starts):
            rows.append({"seq": s["name"], "group": s["group"], "start": int(a), "fall_soon": bool(labels[k]),
                         **{name: float(v[k]) for name, v in sc.items()}})
    return rows


def auc_table(rows: list, n_boot: int, tau_stab: float) -> list:
    import pandas as pd

    from flowguard.dynamics.fall_prediction import bootstrap_auc

    df = pd.DataFrame(rows)
    scores = [c for c in ("R", "JV", *CHECKS, "any dynamic", "torque ratio (max)", "ZMP deficit (max)") if c in df]
    out = []
    rollouts = df[df["group"] != "real"]
    subsets = [("real clips", df[df["group"] == "real"]), ("rollouts", rollouts)]
    if "R" in df:  # what Stage 2 lets through: does a dynamic check see the falls R misses?
        subsets.append((f"rollouts, R <= {tau_stab:g}", rollouts[rollouts["R"] <= tau_stab]))
    for label, sub in subsets:
        for c in scores:
            part = sub.dropna(subset=[c])
            if part.empty:
                continue
            r = bootstrap_auc(part[c].to_numpy(), part["fall_soon"].to_numpy(), part["seq"].to_numpy(), n_boot=n_boot)
            # operating point: a window is "flagged" when any frame is (R: above tau_stab)
            flagged = part[c] > (tau_stab if c == "R" else 0.0)
            y = part["fall_soon"].to_numpy()
            binary = c not in ("torque ratio (max)", "ZMP deficit (max)")
            out.append({"set": label, "score": c, "windows": r["n"], "positives": r["positives"],
                        "sequences": r["groups"], "falls": int(sub.groupby("seq")["fall_soon"].any().sum()),
                        "AUC": r["auc"], "lo": r["lo"], "hi": r["hi"],
                        "flagged_neg": float(flagged[~y].mean()) if binary else float("nan"),
                        "flagged_pos": float(flagged[y].mean()) if binary and y.any() else float("nan")})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, default=ROOT.parent / "shared" / "motions")
    ap.add_argument("--results", type=Path, default=ROOT / "examples" / "tracker" / "results" / "clips.csv")
    ap.add_argument("--rollouts", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--boot", type=int, default=1000)
    ap.add_argument("--tau-stab", type=float, default=0.104, help="Stage 2 threshold of examples/gate.toml")
    args = ap.parse_args(argv)
    import pandas as pd

    seqs = real_sequences(args.motions, args.results)
    if args.rollouts is not None:
        seqs += rollout_sequences(args.rollouts)
    rows = screen_windows(seqs, args.window, args.horizon)
    args.out.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(args.out / "windows.csv", index=False)
    table = pd.DataFrame(auc_table(rows, args.boot, args.tau_stab))
    table.to_csv(args.out / "auc.csv", index=False)
    md = ["| set | score | windows (fall-soon) | sequences (with a fall window) | AUC [95% CI] | flagged: no-fall / fall windows |",
          "|---|---|---|---|---|---|"]
    for _, r in table.iterrows():
        op = "-" if np.isnan(r["flagged_neg"]) else f"{100 * r['flagged_neg']:.0f} % / {100 * r['flagged_pos']:.0f} %"
        md.append(f"| {r['set']} | {r['score']} | {r['windows']} ({r['positives']}) | {r['sequences']} ({r['falls']}) | "
                  f"{r['AUC']:.2f} [{r['lo']:.2f}, {r['hi']:.2f}] | {op} |")
    (args.out / "auc.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
