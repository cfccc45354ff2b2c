"""Confidence intervals for the closed-loop tables, from the rollout CSVs of ``flowguard evaluate``.

    python -m examples.safeflow.intervals evaluation [--bootstrap 2000]

Wilson 95 % intervals on the success rate per arm (``executability_rollouts.csv``,
``gate_rollouts.csv``) and percentile-bootstrap 95 % intervals on the Stage 2 AUCs and the
F1-optimal tau* (``stage2_windows.csv`` per window, ``stage2_rollouts.csv`` per rollout, resampling
rollouts, so windows of one rollout move together). For harnesses that do not report intervals
themselves; prints Markdown tables.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n (both bounds in [0, 1])."""
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    lo, hi = (0.0 if k == 0 else max(0.0, c - h)), (1.0 if k == n else min(1.0, c + h))  # exact at the ends
    return float(lo), float(hi)


def two_way_bootstrap(grid: np.ndarray, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap 95 % interval of the mean of a (prompts, seeds) grid of 0/1 outcomes,
    resampling prompts and seeds independently (both with replacement). Rollouts are not
    independent draws: one seed's noise gives near-identical rollouts for the phrasings of an
    action (they read as nearly the same text), and one phrasing's seeds share its text, so a
    binomial interval over all cells is too narrow."""
    g = np.asarray(grid, dtype=float)
    if g.ndim != 2 or g.size == 0 or not np.isfinite(g).all():
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    P, S = g.shape
    rows, cols = rng.integers(0, P, (n, P)), rng.integers(0, S, (n, S))
    means = np.array([g[np.ix_(r, c)].mean() for r, c in zip(rows, cols)])
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def paired_difference(a: pd.DataFrame, b: pd.DataFrame, n: int = 2000, seed: int = 0) -> dict:
    """Paired comparison of two fidelity CSVs' verdicts on the same (prompt, seed) rollouts.

    ``a`` and ``b`` hold one row per rollout with ``prompt``, ``seed``, ``action`` and 0/1 ``signature``
    (``fidelity_eval``'s CSV, one variant each). Returns the matched count ``n``, both shares, their
    difference ``diff`` (a - b), the ``gained`` / ``lost`` rollouts (shown by a only / by b only), the
    percentile-bootstrap 95 % interval ``ci`` of the difference resampling *prompts* (a phrasing's
    seeds move together: they share its text), and the shares ``per_action`` (action -> (a, b)).
    Rollouts present in only one of the two are left out; none in common raises ValueError. With a ``pair``
    column in both (several runs pooled, ``fidelity_eval --paired A B A2 B2 ...``) rows match within a pair.
    """
    keys = ["prompt", "seed", "action"] + (["pair"] if "pair" in a.columns and "pair" in b.columns else [])
    m = a[keys + ["signature"]].merge(b[keys + ["signature"]], on=keys, suffixes=("_a", "_b"))
    if m.empty:
        raise ValueError("the two CSVs share no (prompt, seed) rollout")
    d = m["signature_a"].astype(float).to_numpy() - m["signature_b"].astype(float).to_numpy()
    prompts = m["prompt"].to_numpy()
    names = m["prompt"].unique()
    per_prompt = {p: d[prompts == p] for p in names}
    rng = np.random.default_rng(seed)
    means = np.array([np.concatenate([per_prompt[p] for p in rng.choice(names, len(names))]).mean() for _ in range(n)])
    lo, hi = np.percentile(means, [2.5, 97.5])
    shares = m.groupby("action")[["signature_a", "signature_b"]].mean()
    return {"n": len(m), "a": float(m["signature_a"].mean()), "b": float(m["signature_b"].mean()),
            "diff": float(d.mean()), "gained": int((d > 0).sum()), "lost": int((d < 0).sum()),
            "ci": (float(lo), float(hi)),
            "per_action": {str(k): (float(r.signature_a), float(r.signature_b)) for k, r in shares.iterrows()}}


def _auc(score: np.ndarray, label: np.ndarray) -> float:
    from sklearn.metrics import roc_auc_score

    if label.all() or not label.any():
        return float("nan")
    return float(roc_auc_score(label, score))


def _tau(score: np.ndarray, label: np.ndarray) -> float:
    from flowguard.metrics import f1_optimal_threshold

    if not label.any():
        return float("nan")
    return float(f1_optimal_threshold(score, label)[0])


def bootstrap(df: pd.DataFrame, score: str, label: str, stat, n: int = 2000, seed: int = 0) -> tuple:
    """(estimate, lo, hi) of ``stat(score, label)`` with rollouts (``task_id``) resampled."""
    rng = np.random.default_rng(seed)
    groups = [g for _, g in df.groupby("task_id")]
    est = stat(df[score].to_numpy(float), df[label].to_numpy(bool))
    vals = []
    for _ in range(n):
        pick = pd.concat([groups[i] for i in rng.integers(len(groups), size=len(groups))])
        v = stat(pick[score].to_numpy(float), pick[label].to_numpy(bool))
        if np.isfinite(v):
            vals.append(v)
    if not vals:
        return est, float("nan"), float("nan")
    lo, hi = np.percentile(vals, [2.5, 97.5])
    return est, float(lo), float(hi)


def success_table(path: Path) -> str:
    df = pd.read_csv(path)
    df = df[df["error"].isna()] if "error" in df else df
    lines = ["| arm | group | rollouts | falls | Succ % | Wilson 95 % |", "|---|---|---|---|---|---|"]
    for (arm, group), g in df.groupby(["arm", "group"], sort=False):
        k, n = int(g["success"].sum()), len(g)
        lo, hi = wilson(k, n)
        lines.append(f"| {arm} | {group} | {n} | {n - k} | {100 * k / n:.1f} | {100 * lo:.1f}-{100 * hi:.1f} |")
    return "\n".join(lines)


def stage2_table(folder: Path, n_boot: int) -> str:
    lines = ["| unit | score | group | n | positives | AUC [95 % CI] | tau* [95 % CI] |", "|---|---|---|---|---|---|---|"]
    win = pd.read_csv(folder / "stage2_windows.csv")
    roll = pd.read_csv(folder / "stage2_rollouts.csv")
    roll = roll[roll["error"].isna()] if "error" in roll else roll
    # per rollout: max R over the steps before the fall = max window R (windows stop at the fall)
    agg = win.groupby("task_id").agg(max_R=("R", "max"), max_g_mean=("g_mean", "max"), group=("group", "first"))
    agg = agg.join(roll.set_index("task_id")["fell"]).reset_index()
    for unit, df, label, scores in (("window", win, "fall_soon", ("R", "g_mean")),
                                    ("rollout", agg, "fell", ("max_R", "max_g_mean"))):
        for sc in scores:
            for group in ("all", "ID", "OOD"):
                d = df if group == "all" else df[df["group"] == group]
                if not len(d):
                    continue
                a = bootstrap(d, sc, label, _auc, n_boot)
                t = bootstrap(d, sc, label, _tau, n_boot) if sc in ("R", "max_R") else (np.nan,) * 3
                fmt = lambda e: "nan" if not np.isfinite(e[0]) else f"{e[0]:.3f} [{e[1]:.3f}, {e[2]:.3f}]"  # noqa: E731
                lines.append(f"| {unit} | {sc} | {group} | {len(d)} | {int(d[label].sum())} | {fmt(a)} | {fmt(t)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="the --out folder of flowguard evaluate")
    ap.add_argument("--stage2", type=Path, default=None, help="folder of the stage2 CSVs (default: folder)")
    ap.add_argument("--bootstrap", type=int, default=2000)
    args = ap.parse_args(argv)
    for name in ("executability_rollouts.csv", "gate_rollouts.csv"):
        p = args.folder / name
        if p.exists():
            print(f"\n{name}:\n\n{success_table(p)}")
    s2 = args.stage2 or args.folder
    if (s2 / "stage2_windows.csv").exists():
        print(f"\nstage2 ({s2}):\n\n{stage2_table(s2, args.bootstrap)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
