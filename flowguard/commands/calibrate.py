"""flowguard calibrate: fit and calibrate Stage 1 on a prompt set, report, save.

Example::

    flowguard calibrate --prompts calibration/id_prompts.txt \\
        --val calibration/id_val_prompts.txt \\
        --ood calibration/ood_unseen_verbs.txt --ood calibration/ood_extreme_dynamics.txt \\
        --out calibration/stage1_minilm.npz --report reports/stage1
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

PROGRESS_MIN_PROMPTS = 200
_CHUNK = 64


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="fit and calibrate the Stage-1 semantic gate",
                       description=__doc__.splitlines()[0])
    p.add_argument("--prompts", required=True, type=Path, action="append",
                   help="in-distribution training prompts, one per line (repeatable: files are concatenated)")
    p.add_argument("--val", type=Path, help="held-out ID prompts (evaluated; used to calibrate with --method holdout)")
    p.add_argument("--ood", type=Path, action="append", default=[], help="an OOD prompt set (repeatable)")
    p.add_argument("--accept", type=float, default=0.95, help="ID acceptance the saved threshold targets (default 0.95)")
    p.add_argument("--encoder", default="minilm", choices=("minilm", "clip", "precomputed"))
    p.add_argument("--encoder-path", type=Path, help="CLIP checkpoint or precomputed .npz table")
    p.add_argument("--shrinkage", default="ledoit-wolf", help="'ledoit-wolf', 'oas' or a float in [0, 1]")
    p.add_argument("--method", choices=("crossfit", "holdout", "in-sample"), default="crossfit",
                   help="crossfit (default), holdout (needs --val) or in-sample (biased, paper's)")
    p.add_argument("--n-splits", type=int, default=5, help="folds for crossfit (default 5)")
    p.add_argument("--n-repeats", type=int, default=10, help="repeated K-fold rounds pooled for crossfit (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path, help="calibration file to write (.npz)")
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


def _calibrated(X_train, X_val, args, accept):
    from ..semantic import MahalanobisScorer

    scorer = MahalanobisScorer(_parse_shrinkage(args.shrinkage))
    scorer.fit(X_train)
    X_cal = X_val if args.method == "holdout" else None
    return scorer.calibrate(X_cal, accept=accept, method=args.method, n_splits=args.n_splits,
                            seed=args.seed, n_repeats=args.n_repeats)


def run(args) -> int:
    from ..encoders import read_prompt_file
    from ..errors import InputValidationError
    from .. import metrics

    if args.method == "holdout" and args.val is None:
        raise InputValidationError("--method holdout needs --val")
    if not 0.0 < args.accept < 1.0:
        raise InputValidationError(f"--accept: expected a share in (0, 1), received {args.accept}")
    prompts = {"train": [p for path in args.prompts for p in read_prompt_file(path)]}
    if args.val is not None:
        prompts["val"] = read_prompt_file(args.val)
    ood_names = []
    for path in args.ood:
        name = path.stem if path.stem not in prompts else f"{path.stem}_{len(prompts)}"
        prompts[name] = read_prompt_file(path)
        ood_names.append(name)

    encoder = build_encoder(args.encoder, args.encoder_path)
    emb = _encode_sets(encoder, prompts)

    scorer = _calibrated(emb["train"], emb.get("val"), args, args.accept)
    scorer.encoder_name = encoder.name
    taus = {f"tau_{round(100 * a)}": a for a in (args.accept, 0.95, 0.90)}
    thresholds = {k: scorer.threshold_for(a) for k, a in taus.items()}
    thresholds[f"tau_{round(100 * args.accept)}"] = scorer.threshold_

    scores = {"train (in-sample)": scorer.score(emb["train"])}
    if args.method == "crossfit":
        scores["train (cross-fit)"] = scorer.calibration_scores_
    for name in prompts:
        if name != "train":
            scores[name] = scorer.score(emb[name])
    id_ref = "val" if "val" in scores else ("train (cross-fit)" if "train (cross-fit)" in scores
                                             else "train (in-sample)")
    table = metrics.tau_tradeoff_table(scores, thresholds)
    table.loc[:, "n"] = [len(prompts["train"]) if n.startswith("train") else len(prompts[n]) for n in table.index]
    table.insert(1, "auroc", [metrics.auroc(scores[id_ref], scores[n]) if n in ood_names else np.nan
                              for n in table.index])
    _print_table(table, scorer, id_ref, encoder.name, thresholds)

    out = scorer.save(args.out)
    print(f"wrote {out}")
    if args.report is not None:
        _write_report(args.report, table, scores, prompts, thresholds, id_ref, ood_names)
    return 0


def _print_table(table, scorer, id_ref: str, encoder_name: str, thresholds: dict) -> None:
    print(f"Stage 1: encoder {encoder_name}, D={scorer.n_features_in_}, N={scorer.n_prompts_}, "
          f"shrinkage {scorer.shrinkage} ({scorer.shrinkage_:.3f}), method {scorer.calibration_method_}")
    cols = ["n", "auroc"] + [c for c in table.columns if c.startswith("tau_")]
    header = "| set | " + " | ".join(cols[:2]) + " | " + " | ".join(
        f"accept @ {c}" for c in cols[2:]) + " |"
    print(header)
    print("|" + "---|" * (len(cols) + 1))
    for name, row in table.iterrows():
        auc = "" if np.isnan(row["auroc"]) else f"{row['auroc']:.3f}"
        rates = " | ".join(f"{100 * row[c]:.1f}%" for c in cols[2:])
        print(f"| {name} | {int(row['n'])} | {auc} | {rates} |")
    taus = ", ".join(f"{c} = {v:.1f}" for c, v in thresholds.items())
    print(f"AUROC: OOD positive, against {id_ref!r}. Thresholds (d^2): {taus}")


def _write_report(report: Path, table, scores, prompts, thresholds, id_ref, ood_names) -> None:
    import pandas as pd

    from .. import metrics, plots

    report.mkdir(parents=True, exist_ok=True)
    table.assign(**{f"{k}_value": v for k, v in thresholds.items()}).to_csv(report / "stage1_table.csv",
                                                                             index_label="set")
    rows = []
    for name, s in scores.items():
        source = prompts["train"] if name.startswith("train") else prompts[name]
        # Cross-fit scores hold one block of N per K-fold repeat.
        for rep in range(len(s) // len(source)):
            block = s[rep * len(source):(rep + 1) * len(source)]
            rows += [{"set": name, "repeat": rep, "prompt": p, "score": float(v)}
                     for p, v in zip(source, block)]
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
