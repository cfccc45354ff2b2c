"""Text fidelity of the SafeFlow variants on a prompt set, as a CSV (one row per rollout).

    python -m examples.safeflow.fidelity_eval --set heldout --out examples/safeflow/results/fidelity_after.csv
    python -m examples.safeflow.fidelity_eval --set dev --variants reflow --checkpoint /tmp/run/safeflow.pt
    python -m examples.safeflow.fidelity_eval --rescore examples/safeflow/results/fidelity_after.csv --out X.csv
    python -m examples.safeflow.fidelity_eval --set heldout_b --variants flow reflow --seeds $(seq 100 119) --out Y.csv
    python -m examples.safeflow.fidelity_eval --paired A.csv B.csv [A2.csv B2.csv ...] [--paired-variants reflow reflow]

``--rescore CSV [CSV ...]`` generates nothing: it recomputes the signature columns of stored rows (they
carry every measurement) under the current rules, e.g. earlier v1 results under v2, and summarises the
CSVs together (e.g. a five-seed flow / reflow run and a one-seed guided run).

``--paired A.csv B.csv`` generates nothing either: it compares two runs on the rollouts they share (same prompt and
seed; ``--paired-variants`` picks each file's variant, default reflow for both) and prints A - B with the rollouts
gained and lost and a prompt-bootstrap 95 % interval (:func:`examples.safeflow.intervals.paired_difference`), the
paired numbers of examples/safeflow/README.md. Several pairs (A B A2 B2 ...: e.g. one per training seed) are pooled, each
pair's rollouts kept apart, and the bootstrap resamples the prompts with all their pairs' rollouts.

``--seeds`` rolls every prompt out once per seed (rows carry ``seed``): one seed moves a prompt's
verdict as much as its phrasing does, so the summary gives each share with its Wilson 95 % interval
over the rollouts (n = prompts x seeds). Dev readings (the tuning set) use :data:`TUNING_SEEDS` (0-9), held-out
readings :data:`HELDOUT_SEEDS` (100-119): a held-out set read at a tuning seed gets a warning, since one seed's noise is
the same for every prompt and candidates chosen on it read high there.

Every rollout is streamed from the generator's own ``initial_history()`` (as
``python -m examples.safeflow.rollout``) for ``--frames`` frames. Columns: the physical
measurements and signature verdict (:mod:`examples.safeflow.fidelity`), the action classifier's
rank of the prompt's action (1 = top-1), and JV (position, velocity, acceleration) and SC share
of frames from ``flowguard.KinematicScreen.for_g1()``, and ``skate_speed`` (``fidelity.skate_speed``: the
median horizontal speed of a sole on the floor, m/s). Stand prompts also get a 10 s (500-frame)
rollout whose largest horizontal root distance from the start is ``stand_drift_10s``.
``signature`` is the verdict of the ``--rules`` set (default v3: v2, re-derived on real 6 s windows, with the pelvis
above the floor); ``signature_v1`` / ``_v2`` / ``_v3`` are every rule set's verdicts, for comparison with earlier CSVs.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .fidelity import (ACCEPTED, DEFAULT_RULES, HERE, RULE_SETS, fit_on_real_clips, measure, read_prompt_set,
                       shows_action, skate_speed, sole_positions)

SETS = {"heldout": HERE / "heldout_prompts.tsv", "dev": HERE / "dev_prompts.tsv",
        "heldout_b": HERE / "heldout_b_prompts.tsv"}
# Noise seeds. Candidates are chosen on the dev set at TUNING_SEEDS; a held-out reading on those
# seeds re-uses the very noise draws the choice was made on (one seed's noise is the same for every
# prompt), so held-out sets are read at HELDOUT_SEEDS. The twenty-second round measured what the
# overlap cost: the eighth checkpoint read 79.6 % on heldout at seeds 0-4 and 66.9 % at 100-119.
TUNING_SEEDS = tuple(range(10))
HELDOUT_SEEDS = tuple(range(100, 120))


def tuning_seeds_in(set_name: str, seeds: Sequence[int]) -> list[int]:
    """The seeds of a reading of ``set_name`` that are tuning seeds (always none for "dev")."""
    return [] if set_name == "dev" else sorted(set(seeds) & set(TUNING_SEEDS))


def reading_seeds(set_name: str, seed: Optional[int], seeds: Optional[Sequence[int]]) -> list[int]:
    """The noise seeds of a reading: ``seeds``, else ``[seed]``, else the set's first protocol seed
    (0 on dev, 100 on a held-out set)."""
    if seeds:
        return list(seeds)
    if seed is not None:
        return [seed]
    return [TUNING_SEEDS[0] if set_name == "dev" else HELDOUT_SEEDS[0]]


def evaluate(variants, rows, frames: int, checkpoint=None, seed: int | Sequence[int] = 0, log=print,
             gen_kwargs: Optional[dict] = None, rules: str = DEFAULT_RULES) -> list[dict]:
    """One dict per (variant, prompt) rollout; see the module docstring for the fields.
    ``gen_kwargs`` go to :func:`load_pretrained` (e.g. ``guidance=GuidanceConfig(...)``)."""
    from flowguard.encoders import get_encoder
    from flowguard.kinematic import KinematicScreen

    from . import load_pretrained
    from .rollout import stream

    clf = fit_on_real_clips()
    screen = KinematicScreen.for_g1()
    emb = get_encoder("minilm").encode([p for _, p in rows])
    out = []
    seeds = [seed] if isinstance(seed, int) else list(seed)
    gens = {v: load_pretrained(v, checkpoint=checkpoint, **(gen_kwargs or {})) for v in variants}
    for variant, seed in ((v, s) for v in variants for s in seeds):
        gen = gens[variant]
        t0 = time.time()
        for (action, prompt), e in zip(rows, emb):
            lat: list = []
            seg = stream(gen, e, frames, seed=seed, latencies=lat)
            sole_xyz = sole_positions(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz)
            soles = sole_xyz[..., 2]
            m = measure(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz, seg.fps, soles)
            probs = clf.proba(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz, soles)
            rep = screen.check(seg.joint_pos, 1.0 / seg.fps, root_pos=seg.root_pos, root_quat_wxyz=seg.root_quat_wxyz)
            row = dict(variant=variant, seed=seed, action=action, prompt=prompt, signature=int(shows_action(action, m, rules)),
                       **{f"signature_{k}": int(shows_action(action, m, k)) for k in RULE_SETS},
                       clf_rank=clf.rank(action, probs), clf_top=max(probs, key=probs.get),
                       clf_top_action=min(ACCEPTED, key=lambda a: clf.rank(a, probs)),
                       JV=rep.joint_limit_violation_rate, SC=rep.self_collision_rate,
                       **{f"JV_{k}": float(np.mean(v)) for k, v in rep.kind_flags.items() if k != "self_collision"},
                       step_ms=1e3 * float(np.median(lat)), skate_speed=skate_speed(sole_xyz, seg.fps), **m.as_dict(),
                       **{f"p_{k}": float(v) for k, v in probs.items()})
            if action == "stand":
                s10 = stream(gen, e, 500, seed=seed)
                row["stand_drift_10s"] = float(np.linalg.norm(s10.root_pos[:, :2] - s10.root_pos[0, :2], axis=1).max())
            out.append(row)
        log(f"{variant}, seed {seed}: {len(rows)} prompts in {time.time() - t0:.0f} s")
    return out


def rescore(rows: list[dict], rules: str = DEFAULT_RULES) -> list[dict]:
    """Recompute the signature verdict (and the pooled classifier rank, when the CSV has the
    ``p_*`` probabilities) of CSV rows with the current rules; returns new dicts."""
    from .fidelity import ActionClassifier, Measures

    fields = Measures.__dataclass_fields__
    out = []
    for r in rows:
        r = dict(r)
        m = Measures(**{k: (int(float(r[k])) if k == "flight_frames" else float(r[k])) for k in fields})
        r["signature"] = int(shows_action(r["action"], m, rules))
        r.update({f"signature_{k}": int(shows_action(r["action"], m, k)) for k in RULE_SETS})
        probs = {k[2:]: float(v) for k, v in r.items() if k.startswith("p_") and v not in ("", None)}
        if probs:
            r["clf_rank"] = ActionClassifier.rank(r["action"], probs)
        for k in ("clf_rank", "JV", "SC", "step_ms", "stand_drift_10s", "JV_position", "JV_velocity", "JV_acceleration",
                  "skate_speed"):
            if k in r and r[k] not in ("", None):
                r[k] = float(r[k])
        if r.get("stand_drift_10s") in ("", None):
            r.pop("stand_drift_10s", None)
        out.append(r)
    return out


def _median_or_nan(values: list) -> float:
    """Median of the finite values (NaN when none: rows of CSVs written before a column existed)."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.median(finite)) if finite else float("nan")


def signature_grid(rows: list[dict]) -> np.ndarray:
    """(prompts, seeds) array of the signature outcomes of one variant's rows (NaN where a
    (prompt, seed) rollout is missing; the first row of a repeated pair counts)."""
    prompts = list(dict.fromkeys(r["prompt"] for r in rows))
    seeds = list(dict.fromkeys(str(r.get("seed", "")) for r in rows))
    g = np.full((len(prompts), len(seeds)), np.nan)
    pi, si = {p: i for i, p in enumerate(prompts)}, {s: j for j, s in enumerate(seeds)}
    for r in rows:
        i, j = pi[r["prompt"]], si[str(r.get("seed", ""))]
        if np.isnan(g[i, j]):
            g[i, j] = float(r["signature"])
    return g


def summarise(rows: list[dict]) -> str:
    """Markdown table: per action and variant, signature share, classifier top-1 / top-3, JV, SC;
    the signature share of all rollouts with its Wilson 95 % interval and n."""
    from .intervals import two_way_bootstrap, wilson

    variants = list(dict.fromkeys(r["variant"] for r in rows))
    actions = list(dict.fromkeys(r["action"] for r in rows))
    lines = ["| action | " + " | ".join(f"{v} sig / top1 / top3" for v in variants) + " |",
             "|---|" + "---|" * len(variants)]
    for a in actions + ["all"]:
        cells = []
        for v in variants:
            rs = [r for r in rows if r["variant"] == v and (a == "all" or r["action"] == a)]
            sig = np.mean([r["signature"] for r in rs])
            t1 = np.mean([r["clf_rank"] == 1 for r in rs])
            t3 = np.mean([r["clf_rank"] <= 3 for r in rs])
            cells.append(f"{100 * sig:.0f} % / {100 * t1:.0f} % / {100 * t3:.0f} %")
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| variant | rollouts (prompts, seeds) | signature shown | Wilson 95 % | prompt x seed bootstrap 95 % |")
    lines.append("|---|---|---|---|---|")
    for v in variants:
        rs = [r for r in rows if r["variant"] == v]
        k = int(sum(int(r["signature"]) for r in rs))
        lo, hi = wilson(k, len(rs))
        blo, bhi = two_way_bootstrap(signature_grid(rs))
        boot = f"[{100 * blo:.0f}, {100 * bhi:.0f}] %" if np.isfinite(blo) else "- (incomplete grid)"
        n_prompts, n_seeds = len({r["prompt"] for r in rs}), len({str(r.get("seed", "")) for r in rs})
        lines.append(f"| {v} | {len(rs)} ({n_prompts}, {n_seeds}) | {k} ({100 * k / len(rs):.0f} %) "
                     f"| [{100 * lo:.0f}, {100 * hi:.0f}] % | {boot} |")
    lines.append("")
    lines.append("| variant | JV % | JV pos / vel / acc % | SC % | stand drift 10 s (m, max over stand prompts) | step ms "
                 "| foot skate m/s (median of rollouts) |")
    lines.append("|---|---|---|---|---|---|---|")
    for v in variants:
        rs = [r for r in rows if r["variant"] == v]
        jk = " / ".join(f"{100 * np.mean([r.get(f'JV_{k}', np.nan) for r in rs]):.2f}"
                        for k in ("position", "velocity", "acceleration"))
        drift = [r["stand_drift_10s"] for r in rs if "stand_drift_10s" in r]
        lines.append(f"| {v} | {100 * np.mean([r['JV'] for r in rs]):.2f} | {jk} | {100 * np.mean([r['SC'] for r in rs]):.2f} "
                     f"| {max(drift) if drift else float('nan'):.3f} | {np.median([r['step_ms'] for r in rs]):.1f} "
                     f"| {_median_or_nan([float(r.get('skate_speed', np.nan)) for r in rs]):.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", choices=sorted(SETS), default="heldout")
    ap.add_argument("--variants", nargs="+", default=["flow", "guided", "reflow"],
                    choices=["flow", "guided", "reflow"])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=None,
                    help="one noise seed (default: 0 on dev, the first of HELDOUT_SEEDS, 100, on a held-out set)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None,
                    help="several seeds (overrides --seed); held-out readings: 100-119, outside dev's tuning seeds 0-9")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None, help="CSV path (a .md summary is written next to it)")
    ap.add_argument("--rescore", type=Path, nargs="+", default=None, metavar="CSV",
                    help="re-score the rows of earlier CSVs under --rules instead of generating (summarised together)")
    ap.add_argument("--paired", type=Path, nargs="+", default=None, metavar="A B",
                    help="compare two earlier CSVs on their shared rollouts (A - B, prompt bootstrap) instead of "
                         "generating; several pairs A B A2 B2 ... are pooled")
    ap.add_argument("--paired-variants", nargs=2, default=("reflow", "reflow"), metavar=("VA", "VB"),
                    choices=["flow", "guided", "reflow"], help="the variant read from A and from B (--paired)")
    ap.add_argument("--guidance", nargs="*", default=(), metavar="FIELD=VALUE",
                    help="override GuidanceConfig fields of the checkpoint's teacher (e.g. lam_stab=0.1)")
    ap.add_argument("--clock-start", type=float, default=None, metavar="FRAMES",
                    help="a clocked checkpoint's prompt clock at each prompt's first sample (default 0)")
    ap.add_argument("--rules", choices=sorted(RULE_SETS), default=DEFAULT_RULES,
                    help="signature rule set of the 'signature' column (v1: hand-set, earlier results; v2: "
                         "re-derived on real 6 s windows, rule_calibration.py; v3: v2 with the pelvis above the floor)")
    args = ap.parse_args(argv)
    if args.paired is None and args.out is None:
        print("error: --out is required (except with --paired)", file=sys.stderr)
        return 2
    if args.paired is not None:
        if len(args.paired) % 2:
            print(f"error: --paired takes pairs of CSVs (A B [A2 B2 ...]); got {len(args.paired)}", file=sys.stderr)
            return 2
        return _print_paired(args.paired, args.paired_variants)
    if args.rescore is not None:
        rows = []
        for path in args.rescore:
            if not path.is_file():
                print(f"error: no CSV {path}", file=sys.stderr)
                return 2
            with open(path, newline="") as fh:
                rows += rescore(list(csv.DictReader(fh)), args.rules)
        table = summarise(rows)
        write_rows(args.out, rows, table)
        print(table)
        return 0
    gen_kwargs = {}
    if args.guidance:
        from . import checkpoint_guidance

        gen_kwargs["guidance"] = checkpoint_guidance(args.checkpoint, dict(kv.split("=", 1) for kv in args.guidance))
    if args.clock_start is not None:  # checked here, before the classifier is fitted and the models load
        from flowguard.errors import InputValidationError

        from .generator import checked_clock_start

        try:
            gen_kwargs["clock_start"] = checked_clock_start(args.clock_start)
        except InputValidationError as e:
            print(f"error: --clock-start: {e}", file=sys.stderr)
            return 2
    seeds = reading_seeds(args.set, args.seed, args.seeds)
    reused = tuning_seeds_in(args.set, seeds)
    if reused:
        print(f"warning: {args.set} read at tuning seeds {reused}: these noise draws are the ones candidates were "
              f"chosen on at dev, so the reading is not independent of the choice (held-out seeds: "
              f"{HELDOUT_SEEDS[0]}-{HELDOUT_SEEDS[-1]})", file=sys.stderr)
    rows = evaluate(args.variants, read_prompt_set(SETS[args.set]), args.frames, args.checkpoint, seeds,
                    log=lambda m: print(m, file=sys.stderr, flush=True), gen_kwargs=gen_kwargs, rules=args.rules)
    table = summarise(rows)
    write_rows(args.out, rows, table)
    print(table)
    return 0


def _print_paired(paths: Sequence[Path], variants: Sequence[str]) -> int:
    import pandas as pd

    from .intervals import paired_difference

    frames: list = [[], []]
    for i, path in enumerate(paths):
        variant = variants[i % 2]
        if not path.is_file():
            print(f"error: no CSV {path}", file=sys.stderr)
            return 2
        try:
            df = pd.read_csv(path)
        except (ValueError, pd.errors.ParserError) as e:  # EmptyDataError is a ValueError
            print(f"error: {path} is not a readable CSV: {e}", file=sys.stderr)
            return 2
        missing = {"variant", "prompt", "seed", "action", "signature"} - set(df.columns)
        if missing:
            print(f"error: {path} lacks the columns {sorted(missing)}: not a fidelity_eval CSV", file=sys.stderr)
            return 2
        frames[i % 2].append(df[df["variant"] == variant].assign(pair=i // 2))
    try:
        r = paired_difference(pd.concat(frames[0]), pd.concat(frames[1]))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    lo, hi = r["ci"]
    print(f"{r['n']} shared rollouts: A {100 * r['a']:.1f} %, B {100 * r['b']:.1f} %, A - B {100 * r['diff']:+.1f} points "
          f"[{100 * lo:+.1f}, {100 * hi:+.1f}] (prompt bootstrap 95 %), {r['gained']} gained, {r['lost']} lost")
    print("| action | A % | B % |\n|---|---|---|")
    for action, (x, y) in sorted(r["per_action"].items()):
        print(f"| {action} | {100 * x:.0f} | {100 * y:.0f} |")
    return 0


def write_rows(out: Path, rows: list[dict], table: str) -> None:
    """Per-rollout rows to ``out`` (CSV, the union of their keys) and ``table`` to the .md beside it."""
    out.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        w.writerows(rows)
    out.with_suffix(".md").write_text(table + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
