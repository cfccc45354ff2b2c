"""Do a check's flags predict a tracker fall? Per-window scores, labels and a clustered bootstrap AUC.

Windows follow the Stage 2 validation (:func:`flowguard.eval.analysis.window_table`): window
``w`` covers frames ``[w W, (w + 1) W)``; windows that reach the fall are dropped; the label is
True when the fall comes less than ``horizon`` frames after the window ends. A window's score
for a check is the share of its frames the check flags (or the largest per-frame value, for
continuous scores). AUC intervals resample whole sequences (a clip or a rollout), since the
windows of one sequence are not independent.
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from flowguard.errors import InputValidationError


def window_labels(num_frames: int, fall_frame: Optional[int], window: int = 10, horizon: int = 50):
    """``(starts, labels)`` of the windows before the fall, ``(K,)`` each."""
    end = num_frames if fall_frame is None else min(num_frames, int(fall_frame))
    starts = np.arange(0, end - window + 1, window)
    labels = np.zeros(len(starts), bool)
    if fall_frame is not None:
        gap = int(fall_frame) - (starts + window)
        labels = (gap >= 0) & (gap < horizon)
    return starts, labels


def window_scores(per_frame: Mapping[str, np.ndarray], starts: np.ndarray, window: int = 10,
                  reduce: Mapping[str, str] | None = None) -> dict:
    """Score of each window per series: ``"mean"`` (share of flagged frames; default) or ``"max"``.

    Args:
        per_frame: name -> ``(T,)`` flags (bool) or values; NaN values are ignored by ``"max"``.
        starts: ``(K,)`` window starts.
    """
    reduce = reduce or {}
    out = {}
    for name, x in per_frame.items():
        x = np.asarray(x, dtype=np.float64)
        if starts.size and starts[-1] + window > x.shape[0]:
            raise InputValidationError(f"{name}: {x.shape[0]} frames, windows need {starts[-1] + window}")
        blocks = np.stack([x[s:s + window] for s in starts]) if starts.size else np.zeros((0, window))
        if reduce.get(name, "mean") == "max":
            with np.errstate(all="ignore"):
                fill = np.where(np.isnan(blocks), -np.inf, blocks).max(axis=1) if blocks.size else np.zeros(0)
            out[name] = fill
        else:
            out[name] = blocks.mean(axis=1)
    return out


def bootstrap_auc(scores, labels, groups, n_boot: int = 1000, seed: int = 0, level: float = 0.95) -> dict:
    """AUROC of ``scores`` for ``labels`` (True = fall soon), with a percentile interval over
    resampled ``groups`` (sequences). Infinite scores count as the largest; a resample with one
    class only is skipped.

    Returns:
        ``{"auc", "lo", "hi", "n", "positives", "groups", "boot"}`` (nan when a class is missing).
    """
    from sklearn.metrics import roc_auc_score

    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, bool)
    g = np.asarray(groups)
    if not (s.shape == y.shape == g.shape) or s.ndim != 1:
        raise InputValidationError(f"scores, labels, groups must be equal 1-D arrays; got {s.shape}, {y.shape}, {g.shape}")
    finite = s[np.isfinite(s)]
    top = (finite.max() + 1.0) if finite.size else 1.0
    s = np.where(np.isposinf(s), top, np.where(np.isneginf(s), (finite.min() - 1.0) if finite.size else 0.0, s))
    res = {"n": int(s.size), "positives": int(y.sum()), "groups": int(len(np.unique(g)))}
    if y.all() or not y.any():
        return {**res, "auc": float("nan"), "lo": float("nan"), "hi": float("nan"), "boot": 0}
    auc = float(roc_auc_score(y, s))
    uniq, inv = np.unique(g, return_inverse=True)
    members = [np.flatnonzero(inv == k) for k in range(len(uniq))]
    rng = np.random.default_rng(seed)
    boots = []
    for _ in range(n_boot):
        idx = np.concatenate([members[k] for k in rng.integers(0, len(uniq), len(uniq))])
        yb = y[idx]
        if yb.all() or not yb.any():
            continue
        boots.append(roc_auc_score(yb, s[idx]))
    a = (1.0 - level) / 2.0
    lo, hi = (np.quantile(boots, [a, 1.0 - a]) if boots else (float("nan"), float("nan")))
    return {**res, "auc": auc, "lo": float(lo), "hi": float(hi), "boot": len(boots)}
