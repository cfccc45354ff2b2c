"""Calibration metrics for the gates, on sklearn.metrics.

Sign convention, as everywhere in flowguard: a **higher score is riskier**, a
prompt/segment is accepted when ``score <= tau``, and in every ROC-type metric
the **OOD (or unsafe) set is the positive class**. A perfect detector therefore
has AUROC 1.0; a flipped sign shows up as AUROC near 0, not 0.5.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from .errors import InputValidationError


def _scores(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise InputValidationError(f"{name}: expected a non-empty 1-D array (N,), received shape {x.shape}")
    if np.isnan(x).any():
        raise InputValidationError(f"{name}: holds NaN ({int(np.isnan(x).sum())} of {x.size})")
    return x


def _pooled(scores_id, scores_ood) -> tuple[np.ndarray, np.ndarray]:
    a, b = _scores(scores_id, "scores_id"), _scores(scores_ood, "scores_ood")
    return np.r_[a, b], np.r_[np.zeros(a.size, int), np.ones(b.size, int)]


def auroc(scores_id, scores_ood) -> float:
    """Area under the ROC curve, OOD = positive class, higher score = more OOD.

    Args:
        scores_id: (N,) scores of in-distribution items.
        scores_ood: (M,) scores of OOD items.

    Returns:
        AUROC in [0, 1]: 1.0 when every OOD score exceeds every ID score.
    """
    from sklearn.metrics import roc_auc_score

    s, y = _pooled(scores_id, scores_ood)
    return float(roc_auc_score(y, s))


def roc_curve(scores_id, scores_ood) -> tuple[np.ndarray, np.ndarray]:
    """(FPR, TPR) arrays with OOD positive: TPR = share of OOD rejected."""
    from sklearn.metrics import roc_curve as _roc

    s, y = _pooled(scores_id, scores_ood)
    fpr, tpr, _ = _roc(y, s)
    return fpr, tpr


def threshold_at_accept(scores_id, accept: float = 0.95) -> float:
    """Smallest tau accepting at least a share ``accept`` of ``scores_id`` (``score <= tau``)."""
    s = np.sort(_scores(scores_id, "scores_id"))
    if not 0.0 < accept <= 1.0:
        raise InputValidationError(f"accept: expected a float in (0, 1], received {accept!r}")
    k = int(np.ceil(accept * s.size))
    return float(s[max(k, 1) - 1])


def accept_rate(scores, tau: float) -> float:
    """Share of ``scores`` with ``score <= tau``; NaN/inf scores count as rejected."""
    s = np.asarray(scores, dtype=np.float64)
    return float(np.mean(np.isfinite(s) & (s <= tau))) if s.size else float("nan")


def fpr_at_accept(scores_id, scores_ood, accept: float = 0.95) -> float:
    """Share of OOD items accepted at the tau that accepts ``accept`` of the ID items.

    This is "FPR at 95% TPR" with ID acceptance as the TPR: the OOD items that
    slip through when the gate keeps ``accept`` of the good ones.
    """
    tau = threshold_at_accept(scores_id, accept)
    return accept_rate(_scores(scores_ood, "scores_ood"), tau)


def f1_optimal_threshold(scores, labels) -> tuple[float, float]:
    """Threshold maximising F1 of "reject" (label 1 = OOD/unsafe, positive).

    Args:
        scores: (N,) scores, higher = riskier.
        labels: (N,) 0/1 or bool, 1 = positive (should be rejected).

    Returns:
        ``(tau, f1)``: reject when ``score >= tau``. sklearn's
        ``precision_recall_curve`` returns one more precision/recall point than
        thresholds (the final P=1, R=0 point has no threshold), so that point is
        dropped before the argmax; F1 is 0 where P + R = 0.
    """
    from sklearn.metrics import precision_recall_curve

    s = _scores(scores, "scores")
    y = np.asarray(labels)
    if y.shape != s.shape:
        raise InputValidationError(f"labels: expected shape {s.shape} like scores, received {y.shape}")
    y = y.astype(int)
    if not np.isin(y, (0, 1)).all() or y.min() == y.max():
        raise InputValidationError("labels: expected both classes 0 and 1 present")
    precision, recall, thresholds = precision_recall_curve(y, s)
    p, r = precision[:-1], recall[:-1]
    denom = p + r
    f1 = np.divide(2 * p * r, denom, out=np.zeros_like(denom), where=denom > 0)
    i = int(np.argmax(f1))
    return float(thresholds[i]), float(f1[i])


def tau_tradeoff_table(sets: Mapping[str, np.ndarray], thresholds: Mapping[str, float]) -> pd.DataFrame:
    """Accept rate of every prompt set at every threshold.

    Args:
        sets: name -> (N_i,) scores.
        thresholds: name (e.g. ``"tau_95"``) -> tau.

    Returns:
        DataFrame indexed by set name with a column ``n`` and one accept-rate
        column (share in [0, 1]) per threshold.
    """
    rows = {}
    for name, s in sets.items():
        s = np.asarray(s, dtype=np.float64)
        rows[name] = {"n": int(s.size), **{t: accept_rate(s, tau) for t, tau in thresholds.items()}}
    return pd.DataFrame.from_dict(rows, orient="index")


def shared_quintiles(values_by_group: Mapping[str, np.ndarray],
                     target_by_group: Mapping[str, np.ndarray], q: int = 5) -> pd.DataFrame:
    """Mean target per group in quantile bins whose edges are shared by all groups.

    Used for the paper's Fig. 5 (tracking error against instability R): edges
    are the absolute quantiles of ``values`` pooled over every group, so bin k
    means the same R range for every method.

    Args:
        values_by_group: group -> (N_g,) binning variable.
        target_by_group: group -> (N_g,) quantity averaged in each bin.
        q: number of bins.

    Returns:
        Long DataFrame with columns ``group, bin, lo, hi, mean, count`` (empty
        bins have ``mean`` NaN and ``count`` 0).
    """
    if set(values_by_group) != set(target_by_group):
        raise InputValidationError("target_by_group: expected the same groups as values_by_group")
    vals = {}
    for g in values_by_group:
        v = _scores(values_by_group[g], f"values_by_group[{g!r}]")
        t = np.asarray(target_by_group[g], dtype=np.float64)
        if t.shape != v.shape:
            raise InputValidationError(
                f"target_by_group[{g!r}]: expected shape {v.shape}, received {t.shape}")
        vals[g] = (v, t)
    edges = np.quantile(np.concatenate([v for v, _ in vals.values()]), np.linspace(0, 1, q + 1))
    rows = []
    for g, (v, t) in vals.items():
        # Interior edges only, so the min and max land in the first and last bins.
        b = np.searchsorted(edges[1:-1], v, side="right")
        for k in range(q):
            m = b == k
            rows.append({"group": g, "bin": k, "lo": edges[k], "hi": edges[k + 1],
                         "mean": float(t[m].mean()) if m.any() else float("nan"),
                         "count": int(m.sum())})
    return pd.DataFrame(rows)


# --- uncertainty of the closed-loop numbers --------------------------------------------------------
def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / n``.

    Unlike the normal (Wald) interval it stays inside [0, 1] and is not empty at 0 or n
    successes, which is where small closed-loop evaluations live (e.g. 0 falls in 24
    rollouts: [0, 0.14], not [0, 0]).

    Args:
        successes: count in [0, n].
        n: trials, >= 1.
        confidence: two-sided level in (0, 1).

    Returns:
        ``(lo, hi)`` proportions in [0, 1]; ``(nan, nan)`` when ``n == 0``.
    """
    from scipy.stats import norm

    k, n = int(successes), int(n)
    if n == 0:
        return float("nan"), float("nan")
    if not 0 <= k <= n or not 0.0 < confidence < 1.0:
        raise InputValidationError(f"wilson_interval: need 0 <= successes <= n and confidence in (0, 1); "
                                   f"got successes={k}, n={n}, confidence={confidence}")
    z = float(norm.ppf(0.5 + confidence / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def bootstrap_interval(statistic, *samples, confidence: float = 0.95, n_resamples: int = 1000,
                       seed: int = 0, groups=None) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic(*samples)``.

    Rows (index ``i`` of every array in ``samples``) are resampled together with
    replacement; with ``groups`` (an (N,) label per row, e.g. the rollout a window
    belongs to) whole groups are resampled instead, so that correlated rows (the
    windows of one rollout) do not count as independent evidence. Resamples where
    the statistic is NaN (e.g. one class missing for an AUC) are dropped.

    Args:
        statistic: ``f(*arrays) -> float``.
        samples: equal-length (N,) arrays.
        confidence: two-sided level in (0, 1).
        n_resamples: bootstrap draws.
        seed: seed of the draws (the interval is reproducible).
        groups: optional (N,) cluster labels.

    Returns:
        ``(lo, hi)``; ``(nan, nan)`` when fewer than 10 % of the resamples give a number.
    """
    arrays = [np.asarray(s) for s in samples]
    if not arrays or any(a.shape[:1] != arrays[0].shape[:1] for a in arrays) or arrays[0].size == 0:
        raise InputValidationError(f"bootstrap_interval: samples must be non-empty and of equal length; "
                                   f"got lengths {[a.shape[:1] for a in arrays]}")
    if not 0.0 < confidence < 1.0:
        raise InputValidationError(f"bootstrap_interval: confidence must be in (0, 1); got {confidence}")
    n = arrays[0].shape[0]
    rng = np.random.default_rng(seed)
    if groups is None:
        members = [np.array([i]) for i in range(n)]
    else:
        g = np.asarray(groups)
        if g.shape != (n,):
            raise InputValidationError(f"bootstrap_interval: groups must have shape ({n},); got {g.shape}")
        _, inverse = np.unique(g, return_inverse=True)
        members = [np.flatnonzero(inverse == k) for k in range(inverse.max() + 1)]
    values = []
    for _ in range(int(n_resamples)):
        pick = rng.integers(0, len(members), len(members))
        idx = np.concatenate([members[k] for k in pick])
        v = float(statistic(*(a[idx] for a in arrays)))
        if np.isfinite(v):
            values.append(v)
    if len(values) < 0.1 * n_resamples:
        return float("nan"), float("nan")
    alpha = (1.0 - confidence) / 2
    lo, hi = np.quantile(values, [alpha, 1.0 - alpha])
    return float(lo), float(hi)
