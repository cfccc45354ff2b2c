"""Stage-1 calibration study: the measurements behind docs/stage1.md.

Run from the repository root (MiniLM, one CPU thread; embeddings are cached in
``--cache``)::

    python calibration/stage1_study.py compare   # dev sets: methods x scores (tuning)
    python calibration/stage1_study.py nstudy    # accept share vs N and phrasings per action
    python calibration/stage1_study.py heldout   # the final report, held-out sets only

``compare`` and ``nstudy`` read only ``calibration/dev/`` and the training files;
``heldout`` reads ``calibration/heldout/`` and is run once the choices are made.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flowguard.encoders import MiniLMEncoder, normalize_prompt  # noqa: E402
from flowguard.prompt_files import PromptSet, read_prompts  # noqa: E402
from flowguard.semantic import MahalanobisScorer  # noqa: E402
from flowguard.stage1_report import auroc_interval  # noqa: E402

CAL = REPO / "calibration"
LABELS = Path("../shared/motions/labels.tsv")


class CachedEncoder:
    """MiniLM with an on-disk table of embeddings already computed."""

    def __init__(self, cache: Path):
        self.inner, self.cache = MiniLMEncoder(), cache
        self.table = {}
        if cache.is_file():
            with np.load(cache) as d:
                self.table = dict(zip(d["prompts"].tolist(), d["embeddings"]))

    def encode(self, prompts) -> np.ndarray:
        keys = [normalize_prompt(p) for p in prompts]
        todo = sorted({k for k in keys if k not in self.table})
        if todo:
            self.table.update(zip(todo, self.inner.encode(todo)))
            self.cache.parent.mkdir(parents=True, exist_ok=True)
            np.savez(self.cache, prompts=np.array(list(self.table)), embeddings=np.stack(list(self.table.values())))
        return np.stack([self.table[k] for k in keys]).astype(np.float64)


def training_sets() -> dict[str, PromptSet]:
    labels_stand = PromptSet.concat([read_prompts(LABELS), read_prompts(CAL / "stand_prompts.tsv")]).unique()
    return {"shipped (id_train.tsv)": read_prompts(CAL / "id_train.tsv").unique(),
            "labels.tsv + stand": labels_stand,
            "labels.tsv + stand, plain": labels_stand.without_actions()}


def eval_sets(split: str) -> dict[str, PromptSet]:
    d = CAL / split
    return {"new phrasings": read_prompts(d / "id_new_phrasings.tsv"),
            "unseen verbs": read_prompts(d / "ood_unseen_verbs.txt"),
            "extreme dynamics": read_prompts(d / "ood_extreme_dynamics.txt")}


def _fit(X, ps: PromptSet, score: str, method: str) -> MahalanobisScorer:
    cc = score == "class-conditional"
    return MahalanobisScorer(class_conditional=cc).fit(X, ps.actions).calibrate(method=method)


def _row(scorer, E: dict[str, np.ndarray]) -> dict:
    t95, t90 = scorer.threshold_, scorer.threshold_for(0.90)
    sc = {k: scorer.score(v) for k, v in E.items()}
    out = {"tau_95": t95, "tau_90": t90}
    for k, s in sc.items():
        out[f"{k} @95"] = 100 * np.mean(s <= t95)
        out[f"{k} @90"] = 100 * np.mean(s <= t90)
    for k in ("unseen verbs", "extreme dynamics"):
        out[f"AUROC {k}"] = auroc_interval(sc["new phrasings"], sc[k])
    out["_scores"] = sc
    return out


def _auc_txt(t) -> str:
    return f"{t[0]:.3f} ({t[1]:.3f}-{t[2]:.3f})"


def compare(enc, split: str = "dev") -> None:
    E = {k: enc.encode(list(v.prompts)) for k, v in eval_sets(split).items()}
    print(f"## Methods x scores on the {split} sets (tau from the training prompts only)\n")
    print("| training set | score | method | tau_95 | ID @95 | unseen @95 | extreme @95 | ID @90 | extreme @90 "
          "| AUROC unseen | AUROC extreme |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    paired = []
    for tname, ps in training_sets().items():
        X = enc.encode(list(ps.prompts))
        by_score = {}
        for score in ("pooled", "class-conditional"):
            if score == "class-conditional" and not ps.has_actions:
                continue
            for method in ("loo", "crossfit", "in-sample"):
                r = _row(_fit(X, ps, score, method), E)
                by_score[score] = r["_scores"]
                print(f"| {tname} | {score} | {method} | {r['tau_95']:.0f} | {r['new phrasings @95']:.1f} | "
                      f"{r['unseen verbs @95']:.1f} | {r['extreme dynamics @95']:.1f} | {r['new phrasings @90']:.1f} | "
                      f"{r['extreme dynamics @90']:.1f} | {_auc_txt(r['AUROC unseen verbs'])} | "
                      f"{_auc_txt(r['AUROC extreme dynamics'])} |", flush=True)
        if len(by_score) == 2:
            paired.append((tname, by_score))
    print("\n## Paired bootstrap: AUROC(class-conditional) - AUROC(pooled), 2000 resamples\n")
    print("| training set | OOD set | difference (95% CI) | share of resamples > 0 |")
    print("|---|---|---|---|")
    rng = np.random.default_rng(0)
    from flowguard.stage1_report import _auc
    for tname, s in paired:
        for k in ("unseen verbs", "extreme dynamics"):
            a_id, a_ood = s["class-conditional"]["new phrasings"], s["class-conditional"][k]
            b_id, b_ood = s["pooled"]["new phrasings"], s["pooled"][k]
            diffs = []
            for _ in range(2000):
                i = rng.integers(0, len(a_id), len(a_id))
                j = rng.integers(0, len(a_ood), len(a_ood))
                diffs.append(_auc(a_id[i], a_ood[j]) - _auc(b_id[i], b_ood[j]))
            diffs = np.array(diffs)
            point = _auc(a_id, a_ood) - _auc(b_id, b_ood)
            lo, hi = np.quantile(diffs, [0.025, 0.975])
            print(f"| {tname} | {k} | {point:+.4f} ({lo:+.4f} to {hi:+.4f}) | {np.mean(diffs > 0):.2f} |")


def nstudy(enc, seeds: int = 5) -> None:
    """Sample m phrasings of each of A actions from id_train.tsv; judge on the rest + dev phrasings."""
    pool = read_prompts(CAL / "id_train.tsv").unique()
    dev = read_prompts(CAL / "dev" / "id_new_phrasings.tsv")
    extreme = enc.encode(list(read_prompts(CAL / "dev" / "ood_extreme_dynamics.txt").prompts))
    acts = np.array(pool.actions)
    P = enc.encode(list(pool.prompts))
    D = enc.encode(list(dev.prompts))
    dev_acts = np.array(dev.actions)
    names = sorted(set(acts))
    variants = {"plain, loo": ("pooled", "loo", False), "plain, crossfit 5x10": ("pooled", "crossfit", False),
                "actions, pooled, loo": ("pooled", "loo", True),
                "actions, class-conditional, loo": ("class-conditional", "loo", True)}
    print("## Accept share on new phrasings at tau_95 vs phrasings per action (m) and actions (A)\n")
    print(f"Training: m phrasings of each of A actions drawn from id_train.tsv ({seeds} draws); new phrasings: "
          "the rest of the pool for those actions plus the dev phrasings of those actions. Mean (min-max).\n")
    print("| A | m | N | " + " | ".join(f"{v}: ID / extreme" for v in variants) + " |")
    print("|---|---|---|" + "---|" * len(variants))
    for A in (len(names), 13):
        for m in (2, 3, 4, 5):
            res = {v: [] for v in variants}
            for seed in range(seeds):
                rng = np.random.default_rng(seed)
                chosen = rng.choice(names, A, replace=False) if A < len(names) else names
                train_idx, new_idx = [], []
                for a in chosen:
                    rows = rng.permutation(np.flatnonzero(acts == a))
                    train_idx += rows[:m].tolist()
                    new_idx += rows[m:].tolist()
                Xt = P[train_idx]
                X_new = np.concatenate([P[new_idx], D[np.isin(dev_acts, chosen)]])
                t_acts = acts[train_idx].tolist()
                for v, (score, method, with_actions) in variants.items():
                    s = MahalanobisScorer(class_conditional=score == "class-conditional")
                    s.fit(Xt, t_acts if with_actions else None)
                    s.calibrate(method=method, n_splits=min(5, len(train_idx) // 2))
                    res[v].append((100 * np.mean(s.score(X_new) <= s.threshold_),
                                   100 * np.mean(s.score(extreme) <= s.threshold_)))
            cells = []
            for v in variants:
                r = np.array(res[v])
                cells.append(f"{r[:, 0].mean():.1f} ({r[:, 0].min():.0f}-{r[:, 0].max():.0f}) / "
                             f"{r[:, 1].mean():.1f} ({r[:, 1].min():.0f}-{r[:, 1].max():.0f})")
            print(f"| {A} | {m} | {A * m} | " + " | ".join(cells) + " |", flush=True)


def heldout(enc) -> None:
    """Final report on calibration/heldout (never used to choose anything)."""
    ev = eval_sets("heldout")
    E = {k: enc.encode(list(v.prompts)) for k, v in ev.items()}
    shipped = MahalanobisScorer.load(CAL / "stage1_minilm.npz", encoder_name=MiniLMEncoder.name, dim=384)
    ts = training_sets()
    configs = {"shipped calibration/stage1_minilm.npz": shipped}
    for name in ("labels.tsv + stand", "labels.tsv + stand, plain"):
        ps = ts[name]
        # The CLI's defaults (--score auto, --method auto).
        score, method = ("class-conditional", "loo") if ps.has_actions else ("pooled", "crossfit")
        configs[f"{name} ({method})"] = _fit(enc.encode(list(ps.prompts)), ps, score, method)
    plain = ts["labels.tsv + stand, plain"]
    configs["labels.tsv + stand, plain (loo)"] = _fit(enc.encode(list(plain.prompts)), plain, "pooled", "loo")
    id_only = ts["labels.tsv + stand"]  # labels.tsv alone: its 25 actions, no stand
    X = enc.encode([p for p, a in zip(id_only.prompts, id_only.actions) if a != "stand"])
    acts = [a for a in id_only.actions if a != "stand"]
    configs["labels.tsv alone (no stand)"] = MahalanobisScorer(class_conditional=True).fit(X, acts).calibrate()
    print("## Held-out sets (calibration/heldout), written before any held-out score was read\n")
    print("| calibration | score | tau_95 | tau_90 | ID @95 | unseen @95 | extreme @95 | ID @90 | unseen @90 | "
          "extreme @90 | AUROC unseen (95% CI) | AUROC extreme (95% CI) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, s in configs.items():
        r = _row(s, E)
        if name.startswith("labels.tsv alone"):
            keep = np.array([a != "stand" for a in ev["new phrasings"].actions])
            sc = r["_scores"]["new phrasings"][keep]
            r["new phrasings @95"] = 100 * np.mean(sc <= r["tau_95"])
            r["new phrasings @90"] = 100 * np.mean(sc <= r["tau_90"])
        kind = "class-conditional" if s.class_conditional else "pooled"
        print(f"| {name} | {kind} | {r['tau_95']:.0f} | {r['tau_90']:.0f} | {r['new phrasings @95']:.1f} | "
              f"{r['unseen verbs @95']:.1f} | {r['extreme dynamics @95']:.1f} | {r['new phrasings @90']:.1f} | "
              f"{r['unseen verbs @90']:.1f} | {r['extreme dynamics @90']:.1f} | "
              f"{_auc_txt(r['AUROC unseen verbs'])} | {_auc_txt(r['AUROC extreme dynamics'])} |", flush=True)
    print("\n(labels.tsv alone: ID share over the 25 labelled actions only, stand phrasings left out.)")
    print("\n## Shipped regression sets (calibration/*.txt) with the shipped calibration\n")
    print("| set | n | accept @ tau_95 | accept @ tau_90 |")
    print("|---|---|---|---|")
    for f in ("id_val_prompts.txt", "ood_unseen_verbs.txt", "ood_extreme_dynamics.txt"):
        sc = shipped.score(enc.encode(list(read_prompts(CAL / f).prompts)))
        print(f"| {f} | {len(sc)} | {100 * np.mean(sc <= shipped.threshold_):.1f}% | "
              f"{100 * np.mean(sc <= shipped.threshold_for(0.9)):.1f}% |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("compare", "nstudy", "heldout"))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/flowguard_stage1_embeddings.npz"))
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    enc = CachedEncoder(args.cache)
    if args.what == "compare":
        compare(enc)
    elif args.what == "nstudy":
        nstudy(enc, args.seeds)
    else:
        heldout(enc)


if __name__ == "__main__":
    main()
