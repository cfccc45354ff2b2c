"""Stage-1 trade-off helpers: F1-optimal threshold, AUROC with a bootstrap interval.

Scores follow flowguard's convention (higher = riskier, OOD = positive) and a
prompt passes when ``score <= tau``.
"""

from __future__ import annotations

import numpy as np

from . import metrics

# Fewest prompts for which a 95 % promise is more than the top few scores; the
# N-study in docs/stage1.md shows the accept share on new phrasings wandering
# by +-5 points and more below it.
MIN_PROMPTS_FOR_PROMISE = 60


def f1_threshold(scores_id, scores_ood) -> tuple[float, float]:
    """The pass threshold (``score <= tau``) that maximises F1 of rejecting OOD.

    Args:
        scores_id: (N,) ID scores (new phrasings, or left-out training scores).
        scores_ood: (M,) OOD scores.

    Returns:
        ``(tau, f1)``; tau is the largest float below the F1-optimal reject
        cut, so the same prompts pass under flowguard's ``<=`` rule.
    """
    s, y = metrics._pooled(scores_id, scores_ood)
    cut, f1 = metrics.f1_optimal_threshold(s, y)
    return float(np.nextafter(cut, -np.inf)), f1


def auroc_interval(scores_id, scores_ood, n_boot: int = 2000, level: float = 0.95,
                   seed: int = 0) -> tuple[float, float, float]:
    """AUROC with a stratified percentile-bootstrap interval.

    ID and OOD scores are resampled separately (each with replacement, at its
    own size), so every replicate holds both classes.

    Returns:
        ``(auroc, low, high)``.
    """
    a = metrics._scores(scores_id, "scores_id")
    b = metrics._scores(scores_ood, "scores_ood")
    rng = np.random.default_rng(seed)
    point = _auc(a, b)
    boots = np.array([_auc(rng.choice(a, a.size), rng.choice(b, b.size)) for _ in range(n_boot)])
    lo, hi = np.quantile(boots, [(1 - level) / 2, (1 + level) / 2])
    return point, float(lo), float(hi)


def _auc(a: np.ndarray, b: np.ndarray) -> float:
    """Mann-Whitney AUROC, ties counted half (same value as sklearn's)."""
    from scipy.stats import rankdata

    r = rankdata(np.r_[a, b])
    return float((r[a.size:].sum() - b.size * (b.size + 1) / 2) / (a.size * b.size))
