"""flowguard calibrate: fit and calibrate Stage 1 on a prompt set, report, save.

Prompt files are plain text (one prompt a line) or TSV/CSV tables with a
``prompt`` column and optionally an ``action`` column (e.g. ``labels.tsv``); with
actions the threshold is estimated action-aware (a left-out phrasing is scored
against the other phrasings of its action, see ``flowguard.semantic``).

Example::

    flowguard calibrate --prompts calibration/id_train.tsv \\
        --ood calibration/ood_unseen_verbs.txt --ood calibration/ood_extreme_dynamics.txt \\
        --out calibration/stage1_minilm.npz --force
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

PROGRESS_MIN_PROMPTS = 200
_CHUNK = 64
_DEFAULT_OUT = "stage1_{encoder}.npz"


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="fit and calibrate the Stage-1 semantic gate",
                       description=__doc__.splitlines()[0])
    p.add_argument("--prompts", required=True, type=Path, action="append",
                   help="in-distribution training prompts: plain text, one per line, or a TSV/CSV with a "
                        "'prompt' and optionally an 'action' column (repeatable: files are concatenated)")
    p.add_argument("--ignore-actions", action="store_true",
                   help="treat table prompts as plain prompts (drop the action column)")
    p.add_argument("--val", type=Path, help="held-out ID prompts (evaluated; used to calibrate with --method holdout)")
    p.add_argument("--ood", type=Path, action="append", default=[], help="an OOD prompt set (repeatable)")
    p.add_argument("--accept", type=float, default=0.95, help="ID acceptance the threshold targets (default 0.95)")
    p.add_argument("--threshold", choices=("accept", "f1"), default="accept",
                   help="save tau at --accept (default) or the F1-optimal tau against the --ood sets")
    p.add_argument("--score", choices=("auto", "pooled", "class-conditional"), default="auto",
                   help="pooled: one mean (the paper's); class-conditional: one mean per action, min over "
                        "actions (needs actions); auto (default): class-conditional with actions, else pooled")
    p.add_argument("--encoder", default="minilm", choices=("minilm", "clip", "precomputed"))
    p.add_argument("--encoder-path", type=Path, help="CLIP checkpoint or precomputed .npz table")
    p.add_argument("--shrinkage", default="ledoit-wolf", help="'ledoit-wolf', 'oas' or a float in [0, 1]")
    p.add_argument("--method", choices=("auto", "loo", "crossfit", "holdout", "in-sample"), default="auto",
                   help="auto (default): loo with actions, crossfit without (the measured choice, docs/stage1.md); "
                        "loo: leave-one-out, action-aware with actions; crossfit: repeated K-fold; "
                        "holdout (needs --val); in-sample (biased, the paper's)")
    p.add_argument("--n-splits", type=int, default=5, help="folds for crossfit (default 5)")
    p.add_argument("--n-repeats", type=int, default=10, help="repeated K-fold rounds pooled for crossfit (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path,
                   help=f"calibration file to write (default {_DEFAULT_OUT.format(encoder='<encoder>')} "
                        "in the working directory)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--report", type=Path, help="directory for CSVs and PNGs")
    p.set_defaults(func=run)


def build_encoder(name: str, path: Path | None):
    from ..encoders import get_encoder
    from ..errors import InputValidationError

    if name == "minilm":
        return get_encoder("minilm")
    if path is None:
        raise InputValidationError(f"--encoder {name} needs --encoder-path")
    if name == "clip":
        return get_encoder("clip", checkpoint_path=path)
    return get_encoder("precomputed", table=path, name=path.stem)


def encode_with_progress(encoder, prompts: list[str], label: str = "prompts") -> np.ndarray:
    """Encode in chunks, with a tqdm bar on stderr above PROGRESS_MIN_PROMPTS prompts."""
    chunks = [prompts[i:i + _CHUNK] for i in range(0, len(prompts), _CHUNK)]
    if len(prompts) > PROGRESS_MIN_PROMPTS:
        try:
            from tqdm import tqdm

            chunks = tqdm(chunks, desc=f"encoding {len(prompts)} {label}", unit="batch", file=sys.stderr)
        except ImportError:  # tqdm is optional
            pass
    return np.concatenate([encoder.encode(c) for c in chunks])


def _encode_sets(encoder, prompts: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """Encode every set in one pass (one progress bar), then split back by set."""
    flat = [p for ps in prompts.values() for p in ps]
    all_emb = encode_with_progress(encoder, flat)
    out, start = {}, 0
    for name, ps in prompts.items():
        out[name] = all_emb[start:start + len(ps)]
        start += len(ps)
    return out


def _parse_shrinkage(text: str):
    return text if text in ("ledoit-wolf", "oas") else _float(text)


def _float(text: str) -> float:
    from ..errors import InputValidationError

    try:
        return float(text)
    except ValueError:
        raise InputValidationError(
            f"--shrinkage: expected 'ledoit-wolf', 'oas' or a float in [0, 1], received {text!r}") from None


def _read_sets(args):
    """Training PromptSet (unique prompts) and the evaluation sets, by name."""
    from ..prompt_files import PromptSet, read_prompts

    train = PromptSet.concat([read_prompts(p) for p in args.prompts]).unique()
    if args.ignore_actions:
        train = train.without_actions()
    sets = {"train": list(train.prompts)}
    if args.val is not None:
        sets["val"] = list(read_prompts(args.val).prompts)
    ood_names = []
    for path in args.ood:
        name = path.stem if path.stem not in sets else f"{path.stem}_{len(sets)}"
        sets[name] = list(read_prompts(path).prompts)
        ood_names.append(name)
    return train, sets, ood_names


def _check_args(args) -> Path:
    from ..errors import InputValidationError

    if args.method == "holdout" and args.val is None:
        raise InputValidationError("--method holdout needs --val")
    if not 0.0 < args.accept < 1.0:
        raise InputValidationError(f"--accept: expected a share in (0, 1), received {args.accept}")
    if args.threshold == "f1" and not args.ood:
        raise InputValidationError("--threshold f1 needs at least one --ood prompt set")
    out = args.out if args.out is not None else Path(_DEFAULT_OUT.format(encoder=args.encoder))
    if out.exists() and not args.force:
        raise InputValidationError(f"--out {out} exists; pass --force to overwrite it")
    if out.exists() and not out.is_file():
        raise InputValidationError(f"--out {out} is not a file")
    return out


def _warnings(train, scorer) -> list[str]:
    from ..stage1_report import MIN_PROMPTS_FOR_PROMISE

    notes = []
    if len(train) < MIN_PROMPTS_FOR_PROMISE:
        notes.append(f"only {len(train)} training prompts (< {MIN_PROMPTS_FOR_PROMISE}): the {scorer.accept_:.0%} "
                     "promise rests on the top few scores and can be off by 5 points or more; "
                     "add phrasings (see docs/stage1.md)")
    if train.has_actions:
        acts = [a for a in train.actions]
        counts = {a: acts.count(a) for a in set(acts) if a is not None}
        single = sorted(a for a, c in counts.items() if c == 1)
        unlabelled = acts.count(None)
        if single or unlabelled:
            notes.append(f"{len(single) + unlabelled} prompt(s) are the only phrasing of their action "
                         f"({', '.join(single[:5]) or 'no action given'}{', ...' if len(single) > 5 else ''}): "
                         "fitted, but left out of the threshold; give each action >= 2 phrasings")
    elif scorer.calibration_method_ in ("loo", "crossfit"):
        notes.append("no actions given: a left-out prompt loses its sibling phrasings, so with few phrasings "
                     "per action tau sits above the promise (docs/stage1.md); a TSV with an 'action' column "
                     "calibrates tighter")
    return notes


def run(args) -> int:
    from .. import metrics
    from ..semantic import LOO_MAX_PROMPTS, MahalanobisScorer
    from ..stage1_report import auroc_interval, f1_threshold

    out = _check_args(args)
    train, prompts, ood_names = _read_sets(args)
    class_conditional = args.score == "class-conditional" or (args.score == "auto" and train.has_actions)
    if class_conditional and not train.has_actions:
        from ..errors import InputValidationError

        raise InputValidationError("--score class-conditional needs prompts with an 'action' column")
    method = args.method
    if method == "auto":
        method = "loo" if train.has_actions else "crossfit"
    if method == "loo" and len(train) > LOO_MAX_PROMPTS:
        method = "crossfit"
        print(f"note: {len(train)} prompts > {LOO_MAX_PROMPTS}: using --method crossfit", file=sys.stderr)

    encoder = build_encoder(args.encoder, args.encoder_path)
    emb = _encode_sets(encoder, prompts)

    scorer = MahalanobisScorer(_parse_shrinkage(args.shrinkage), encoder.name, class_conditional=class_conditional)
    scorer.fit(emb["train"], train.actions)
    scorer.calibrate(emb.get("val") if method == "holdout" else None, accept=args.accept, method=method,
                     n_splits=args.n_splits, seed=args.seed, n_repeats=args.n_repeats)
    thresholds = {f"tau_{round(100 * a)}": scorer.threshold_for(a) for a in (args.accept, 0.95, 0.90)}
    thresholds[f"tau_{round(100 * args.accept)}"] = scorer.threshold_

    scores = {"train (in-sample)": scorer.score(emb["train"])}
    if method in ("loo", "crossfit"):
        scores[f"train ({method})"] = scorer.calibration_scores_
    for name in prompts:
        if name != "train":
            scores[name] = scorer.score(emb[name])
    id_ref = "val" if "val" in scores else next(k for k in scores if k != "train (in-sample)")
    f1 = None
    if ood_names:
        tau_f1, f1 = f1_threshold(scores[id_ref], np.concatenate([scores[n] for n in ood_names]))
        thresholds["tau_f1"] = tau_f1
        if args.threshold == "f1":
            scorer = scorer.with_threshold(tau_f1, rule="f1")
    table = metrics.tau_tradeoff_table(scores, thresholds)
    table.loc[:, "n"] = [len(train) if n.startswith("train") else len(prompts[n]) for n in table.index]
    intervals = {n: auroc_interval(scores[id_ref], scores[n]) for n in ood_names}
    table.insert(1, "auroc", [intervals[n][0] if n in intervals else np.nan for n in table.index])
    _print_table(table, scorer, id_ref, encoder.name, thresholds, intervals, f1)
    for note in _warnings(train, scorer):
        print(f"warning: {note}", file=sys.stderr)

    written = scorer.save(out)
    print(f"wrote {written} (threshold {scorer.threshold_rule_}: tau = {scorer.threshold_:.1f})")
    if args.report is not None:
        rows = getattr(scorer, "_calibration_rows", None)
        _write_report(args.report, table, scores, prompts, thresholds, id_ref, ood_names,
                      {} if rows is None else {f"train ({method})": rows})
    return 0


def _print_table(table, scorer, id_ref: str, encoder_name: str, thresholds: dict, intervals: dict,
                 f1: float | None) -> None:
    kind = "class-conditional" if scorer.class_conditional else "pooled"
    print(f"Stage 1: encoder {encoder_name}, D={scorer.n_features_in_}, N={scorer.n_prompts_}, {kind} score, "
          f"shrinkage {scorer.shrinkage} ({scorer.shrinkage_:.3f}), method {scorer.calibration_method_}")
    taus = [c for c in table.columns if c.startswith("tau_")]
    print("| set | n | AUROC (95% CI) | " + " | ".join(f"accept @ {c}" for c in taus) + " |")
    print("|" + "---|" * (len(taus) + 3))
    for name, row in table.iterrows():
        auc = "" if name not in intervals else "{:.3f} ({:.3f}-{:.3f})".format(*intervals[name])
        rates = " | ".join(f"{100 * row[c]:.1f}%" for c in taus)
        print(f"| {name} | {int(row['n'])} | {auc} | {rates} |")
    values = ", ".join(f"{c} = {v:.1f}" for c, v in thresholds.items())
    print(f"AUROC: OOD positive, against {id_ref!r}. Thresholds (d^2): {values}"
          + (f"; F1 at tau_f1 = {f1:.3f}" if f1 is not None else ""))


def _write_report(report: Path, table, scores, prompts, thresholds, id_ref, ood_names,
                  calibration_rows: dict) -> None:
    import pandas as pd

    from .. import metrics, plots

    report.mkdir(parents=True, exist_ok=True)
    table.assign(**{f"{k}_value": v for k, v in thresholds.items()}).to_csv(report / "stage1_table.csv",
                                                                             index_label="set")
    rows = []
    for name, s in scores.items():
        if name in calibration_rows:
            # Left-out scores: one per scored training prompt (cross-fit: one block per repeat).
            idx = calibration_rows[name]
            reps = np.arange(len(idx)) // max(1, len(set(idx.tolist())))
            rows += [{"set": name, "repeat": int(r), "prompt": prompts["train"][i], "score": float(v)}
                     for r, i, v in zip(reps, idx, s)]
            continue
        rows += [{"set": name, "repeat": 0, "prompt": p, "score": float(v)} for p, v in zip(prompts[name if not name.startswith("train") else "train"], s)]
    pd.DataFrame(rows).to_csv(report / "stage1_scores.csv", index=False)
    shown = {k: v for k, v in scores.items() if k != "train (in-sample)"}
    plots.plot_score_distributions(shown, thresholds, report / "stage1_scores.png")
    curves = {}
    for n in ood_names:
        fpr, tpr = metrics.roc_curve(scores[id_ref], scores[n])
        curves[n] = (fpr, tpr, metrics.auroc(scores[id_ref], scores[n]))
    if curves:
        plots.plot_roc_curves(curves, report / "stage1_roc.png", title=f"Stage 1 ROC vs {id_ref} (OOD = positive)")
    print(f"wrote report to {report}")
