"""The reference SafeFlow generator's physics table: Flow vs +Guid. vs +Guid. & Reflow.

    python benchmarks/bench_generator.py [--frames 500] [--prompts 10] [--png PATH]

Long streamed rollouts from the nominal standing pose on the validation actions' prompts
(clips held out of training). Columns: JV and SC (flowguard.KinematicScreen, share of frames),
joint acceleration and CoM speed (mean and max over frames), multimodality (mean pairwise
joint-space L2 over 10 samples from one history, rad), latency per generation step
(8 frames; median and p99, 1 torch thread). Ratios are against Flow measured in this run.

Text fidelity (examples/safeflow/fidelity.py) of the same rollouts: "signature %" is the share of
prompts whose action has a physical signature rule and whose rollout shows it, "clf top-1 %" the
share the action classifier (trained on windows of the real clips) ranks first among the ten
prompt-set actions. ``--heldout`` adds the per-action table on the held-out phrasings
(``python -m examples.safeflow.fidelity_eval``, the numbers of examples/safeflow/README.md).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from examples.safeflow import load_pretrained  # noqa: E402
from examples.safeflow.data import VAL_CLIPS, default_motions_dir, read_labels  # noqa: E402
from examples.safeflow import fidelity  # noqa: E402
from examples.safeflow.fidelity_eval import SETS  # noqa: E402
from examples.safeflow.fk import G1Kinematics, quat_wxyz_to_matrix  # noqa: E402
from examples.safeflow.rollout import stream  # noqa: E402
from flowguard.encoders import get_encoder  # noqa: E402
from flowguard.kinematic import KinematicScreen  # noqa: E402

VARIANTS = (("Flow", "flow"), ("+Guid.", "guided"), ("+Guid. & Reflow", "reflow"))
FALLBACK_PROMPTS = ("jump and turn around", "jump forward", "kick with the right leg", "side jump to the left",
                    "balance on one foot", "squat down", "step forward then back", "walk forward",
                    "shoot a basketball", "step forward twice")


# validation clips' actions -> the fidelity module's action names (None: no signature rule)
FIDELITY_ACTION = {"walk": "walk", "squat": "squat", "kick": "kick", "jump_forward": "jump_forward",
                   "side_jump": "side_jump", "single_foot_balance": "single_foot_balance",
                   "step_forward_forward": "step", "step_forward_back": "step"}
FALLBACK_ACTIONS = ("jump_degree", "jump_forward", "kick", "side_jump", "single_foot_balance", "squat",
                    "step_forward_back", "walk", "shoot", "step_forward_forward")


def val_prompts(n: int) -> list:
    """(prompt, action) of the first prompt of each held-out clip (or a fixed list without the data)."""
    try:
        labels = read_labels(default_motions_dir())
        return [(labels[c][1][0], labels[c][0]) for c in VAL_CLIPS if c in labels][:n]
    except Exception:
        return list(zip(FALLBACK_PROMPTS, FALLBACK_ACTIONS))[:n]


def physics_series(kin, seg, fps):
    """Per-frame max |q''| (rad/s^2) and CoM speed (m/s) of a segment."""
    q = np.asarray(seg.joint_pos)
    acc = np.abs(np.diff(q, 2, axis=0)).max(1) * fps * fps
    with torch.no_grad():
        R, p = kin(torch.tensor(q, dtype=torch.float32), torch.tensor(seg.root_pos, dtype=torch.float32),
                   quat_wxyz_to_matrix(torch.tensor(seg.root_quat_wxyz, dtype=torch.float32)))
        com = kin.com(R, p).numpy()
    vel = np.linalg.norm(np.diff(com, axis=0), axis=1) * fps
    return acc, vel


def multimodality(gen, history, emb, n=10):
    segs = [gen.sample(history, emb, seed=10_000 + s).joint_pos for s in range(n)]
    return float(np.mean([np.linalg.norm(a - b, axis=1).mean() for a, b in itertools.combinations(segs, 2)]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--prompts", type=int, default=10)
    ap.add_argument("--png", type=Path, default=ROOT / "examples/safeflow/figures/physics_graphs.png")
    ap.add_argument("--heldout", action="store_true",
                    help="also run the per-action fidelity table on the held-out phrasings (--heldout-set)")
    ap.add_argument("--heldout-set", choices=sorted(set(SETS) - {"dev"}), default="heldout",
                    help="which held-out phrasings (examples/safeflow/<set>_prompts.tsv)")
    ap.add_argument("--heldout-seeds", type=int, nargs="+", default=[100],
                    help="seeds of the held-out table (the README's numbers: 100-119, outside dev's tuning seeds 0-9; "
                         "each share with its Wilson interval)")
    args = ap.parse_args(argv)
    pairs = val_prompts(args.prompts)
    prompts = [p for p, _ in pairs]
    actions = [FIDELITY_ACTION.get(a) for _, a in pairs]
    emb = get_encoder("minilm").encode(prompts)
    try:
        clf = fidelity.fit_on_real_clips()
    except Exception as exc:  # no clips: signatures only
        print(f"no action classifier ({exc})", file=sys.stderr)
        clf = None
    screen = KinematicScreen.for_g1()
    kin = G1Kinematics()
    rows, series = {}, {}
    for label, variant in VARIANTS:
        gen = load_pretrained(variant)
        jv, sc, acc_m, acc_x, com_m, com_x, mm, lat, sig, top1, skate = [], [], [], [], [], [], [], [], [], [], []
        for i, (p, e) in enumerate(zip(prompts, emb)):
            seg = stream(gen, e, args.frames, seed=i, latencies=lat)
            sole_xyz = fidelity.sole_positions(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz)
            skate.append(fidelity.skate_speed(sole_xyz, seg.fps))
            if actions[i] is not None:
                soles = sole_xyz[..., 2]
                m = fidelity.measure(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz, seg.fps, soles)
                sig.append(fidelity.shows_action(actions[i], m))
                if clf is not None:
                    probs = clf.proba(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz, soles)
                    top1.append(clf.rank(actions[i], probs) == 1)
            rep = screen.check(seg.joint_pos, 1.0 / seg.fps, root_pos=seg.root_pos, root_quat_wxyz=seg.root_quat_wxyz)
            jv.append(rep.joint_limit_violation_rate)
            sc.append(rep.self_collision_rate)
            a, v = physics_series(kin, seg, seg.fps)
            acc_m.append(a.mean()); acc_x.append(a.max()); com_m.append(v.mean()); com_x.append(v.max())
            if i == 0:
                series[label] = {"joint_acc": a, "com_vel": v}
            mm.append(multimodality(gen, seg.tail(2), e))
        lat = np.asarray(lat) * 1e3
        rows[label] = dict(JV=np.mean(jv), SC=np.mean(sc), acc=np.mean(acc_m), accx=np.mean(acc_x),
                           com=np.mean(com_m), comx=np.mean(com_x), mm=np.mean(mm), med=np.median(lat),
                           p99=np.percentile(lat, 99), nfe=gen.nfe, sig=np.mean(sig) if sig else np.nan,
                           top1=np.mean(top1) if top1 else np.nan,
                           skate=np.nanmedian(skate) if np.isfinite(skate).any() else np.nan)
        print(f"  {label}: done", file=sys.stderr)
    base = rows["Flow"]
    print(f"\n{len(prompts)} validation prompts x {args.frames} frames, 50 fps, torch threads = 1\n")
    print("| variant | NFE | JV % | SC % | JV/SC vs Flow | joint acc mean / max (rad/s²) | CoM speed mean / max (m/s) "
          "| multimodality (rad) | step latency median / p99 (ms) | signature % | clf top-1 % | foot skate (m/s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, r in rows.items():
        ratio = lambda k: (r[k] / base[k]) if base[k] > 0 else float("nan")
        print(f"| {label} | {r['nfe']} | {100 * r['JV']:.2f} | {100 * r['SC']:.2f} | {ratio('JV'):.2f} / {ratio('SC'):.2f} "
              f"| {r['acc']:.1f} / {r['accx']:.0f} | {r['com']:.3f} / {r['comx']:.2f} | {r['mm']:.3f} "
              f"| {r['med']:.1f} / {r['p99']:.1f} | {100 * r['sig']:.0f} | {100 * r['top1']:.0f} | {r['skate']:.3f} |")
    if args.heldout:
        from examples.safeflow.fidelity_eval import evaluate, summarise

        rows_h = evaluate([v for _, v in VARIANTS], fidelity.read_prompt_set(SETS[args.heldout_set]),
                          300, seed=args.heldout_seeds, log=lambda m: print(m, file=sys.stderr))
        print("\nheld-out phrasings (signature / classifier top-1 / top-3):\n")
        print(summarise(rows_h))
    try:
        from examples.safeflow.paper_plots import plot_physics_graphs

        out = plot_physics_graphs(series, 50.0, args.png, title=f"'{prompts[0]}', {args.frames} frames")
        print(f"\nfigure: {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    except ImportError as exc:
        print(f"no figure ({exc})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
