"""Tables of the experiments (pure functions on rollout rows), each with its uncertainty.

Success and fall rates carry Wilson intervals; AUCs and tau* carry percentile
bootstrap intervals, resampling whole rollouts (the windows of one rollout are
not independent evidence). Intervals are 95 %, written ``[lo, hi]``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ..errors import InputValidationError
from ..metrics import bootstrap_interval, wilson_interval
from .rollout import REJECT_STAGES

WINDOW = 10  # frames per Stage 2 validation window (the paper's Sec. IV-C)
FALL_HORIZON = 50  # frames: a window is "fall-preceding" when the fall comes within 1 s (50 fps) after it
CONFIDENCE = 0.95
N_RESAMPLES = 1000


def interval_text(lo: float, hi: float, scale: float = 1.0, digits: int = 3) -> str:
    """``"[lo, hi]"`` (scaled), or ``"n/a"`` when the interval is undefined."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "n/a"
    return f"[{lo * scale:.{digits}g}, {hi * scale:.{digits}g}]"


# --- windows --------------------------------------------------------------------------------------
def window_table(step_R: Sequence[float], frame_err: Sequence[float], fall_frame: Optional[int], *,
                 step_frames, step_g: Optional[Sequence[float]] = None, window: int = WINDOW,
                 horizon: int = FALL_HORIZON):
    """Per-window R, g-bar, tracking MPJPE and fall label of one rollout.

    Window ``w`` covers frames ``[w*window, (w+1)*window)``; only windows whose frames all
    lie before the fall (``frame_err`` holds exactly the valid frames) are kept, as in the
    paper. Its R is the largest R of the generation steps overlapping it (step ``s`` made
    the ``step_frames[s]`` frames after step ``s - 1``'s), likewise g-bar; ``fall_soon`` is
    True when the fall frame comes less than ``horizon`` frames after the window ends.

    Args:
        step_R: (S,) R per generation step. frame_err: (T_valid,) per-frame MPJPE, mm.
        fall_frame: first fallen frame, or None.
        step_frames: frames per step, an int or (S,) counts (a Gate's fallback steps are longer).
        step_g: (S,) g-bar per step, optional.

    Returns:
        DataFrame with columns ``window, start, R, g_mean, mpjpe_mm, fall_soon``.
    """
    import pandas as pd

    R = np.asarray(step_R, dtype=np.float64)
    G = np.full_like(R, np.nan) if step_g is None else np.asarray(step_g, dtype=np.float64)
    err = np.asarray(frame_err, dtype=np.float64)
    if G.shape != R.shape or R.ndim != 1 or err.ndim != 1:
        raise InputValidationError(f"step_R and step_g must be equal (S,) arrays and frame_err (T,); "
                                   f"got {R.shape}, {G.shape}, {err.shape}")
    counts = np.full(R.size, int(step_frames)) if np.ndim(step_frames) == 0 else np.asarray(step_frames, dtype=int)
    if counts.shape != R.shape:
        raise InputValidationError(f"step_frames must be an int or (S,) frame counts like step_R; got {counts.shape}")
    ends = np.cumsum(counts)
    starts = ends - counts
    rows = []
    for w in range(err.size // window):
        a, b = w * window, (w + 1) * window
        if b > (ends[-1] if ends.size else 0):
            break
        s0, s1 = int(np.searchsorted(ends, a, side="right")), int(np.searchsorted(starts, b, side="left"))
        rows.append({"window": w, "start": a, "R": float(np.max(R[s0:s1])),
                     "g_mean": float(np.max(G[s0:s1])) if np.isfinite(G[s0:s1]).any() else float("nan"),
                     "mpjpe_mm": float(err[a:b].mean()),
                     "fall_soon": bool(fall_frame is not None and 0 <= fall_frame - b < horizon)})
    return pd.DataFrame(rows, columns=["window", "start", "R", "g_mean", "mpjpe_mm", "fall_soon"])


def rollout_windows(df, **kw):
    """:func:`window_table` of every row of a rollout DataFrame, with task columns attached."""
    import pandas as pd

    parts = []
    for _, r in df.iterrows():
        ff = None if int(r["fall_frame"]) < 0 else int(r["fall_frame"])
        w = window_table(list(r["step_R"]), list(r["frame_mpjpe_mm"]), ff, step_g=list(r["step_g_mean"]),
                         step_frames=list(r["step_frames"]), **kw)
        for col in ("task_id", "arm", "group", "seed"):
            w[col] = r[col]
        parts.append(w)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def steps_before(step_frames: Sequence[int], fall_frame: int) -> int:
    """Generation steps that made at least one frame before ``fall_frame`` (all when it is < 0)."""
    counts = np.asarray(step_frames, dtype=int)
    if fall_frame < 0:
        return int(counts.size)
    starts = np.cumsum(counts) - counts
    return max(1, int(np.sum(starts < fall_frame)))


# --- scores ---------------------------------------------------------------------------------------
def _finite(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    big = np.nanmax(x[np.isfinite(x)]) * 10 + 1 if np.isfinite(x).any() else 1.0
    return np.where(np.isposinf(x), big, x)  # R = inf (non-finite field) is the riskiest, not missing


def fall_auc(scores, labels) -> float:
    """AUROC of ``scores`` as a predictor of ``labels`` (1 = fall, positive); NaN if a class is missing.

    Computed as the Mann-Whitney U of the fallers over the non-fallers, ``U / (n1 n0)`` (ties
    count one half), which equals :func:`flowguard.metrics.auroc` and is a few times faster, so
    that the bootstrap over rollouts stays cheap.
    """
    from scipy.stats import mannwhitneyu

    s, y = _finite(scores), np.asarray(labels, bool)
    keep = ~np.isnan(s)
    s, y = s[keep], y[keep]
    if y.all() or not y.any():
        return float("nan")
    u = mannwhitneyu(s[y], s[~y], method="asymptotic", use_continuity=False).statistic
    return float(u / (y.sum() * (~y).sum()))


def f1_tau(scores, labels) -> tuple:
    """F1-optimal threshold ``(tau, f1)`` of ``scores`` for ``labels``; NaNs if a class is missing."""
    from ..metrics import f1_optimal_threshold

    s, y = _finite(scores), np.asarray(labels, bool)
    keep = ~np.isnan(s)
    if y[keep].all() or not y[keep].any():
        return float("nan"), float("nan")
    return f1_optimal_threshold(s[keep], y[keep].astype(int))


# --- executability / gate tables ------------------------------------------------------------------
def summarize_arms(df, by: str = "arm"):
    """Executability / Gate table: per arm, Succ and falls with Wilson intervals and the metric means
    (errors over valid frames)."""
    import pandas as pd

    ok = df[df["error"] == ""] if len(df) else df
    out = []
    for arm, g in (ok.groupby(by, sort=False) if len(ok) else ()):
        n, succ, falls = len(g), int(g["success"].sum()), int(g["fell"].sum())
        out.append({
            by: arm, "rollouts": n, "Succ %": 100.0 * succ / n,
            "Succ 95% CI": interval_text(*wilson_interval(succ, n, CONFIDENCE), scale=100.0),
            "falls": falls, "Fall 95% CI (%)": interval_text(*wilson_interval(falls, n, CONFIDENCE), scale=100.0),
            "E_mpjpe (mm)": g["e_mpjpe_mm"].mean(), "E_dof (deg)": g["e_dof_deg"].mean(),
            "JV %": 100.0 * g["jv"].mean(), "SC %": 100.0 * g["sc"].mean(), "torque sat. %": 100.0 * g["torque_sat"].mean(),
            **{f"rej. {s}": int(g[f"rej_{s}"].sum()) for s in REJECT_STAGES},
            "fallback episodes": int(g["fallback_episodes"].sum()), "steps": int(g["n_steps"].sum()),
        })
    return pd.DataFrame(out)


# --- Stage 2 ----------------------------------------------------------------------------------------
def stage2_analysis(df, horizon: int = FALL_HORIZON, n_resamples: int = N_RESAMPLES) -> dict:
    """Stage 2 tables: shared R quintiles (Fig. 5), fall-prediction AUCs and F1-optimal tau_stab.

    Per window: ``fall_soon`` (a fall within ``horizon`` frames after the window). Per
    rollout: max R over the steps before the fall against ``fell``. AUC and tau* intervals
    are bootstraps over rollouts.

    Returns:
        ``{"windows", "quintiles", "auc", "tau", "rollouts"}`` DataFrames.
    """
    import pandas as pd

    from ..metrics import shared_quintiles

    ok = df[df["error"] == ""] if len(df) else df
    win = rollout_windows(ok, horizon=horizon)
    win = win[np.isfinite(win["R"])] if len(win) else win
    groups = [g for g in ("ID", "OOD") if len(win) and (win["group"] == g).any()]
    quint = pd.DataFrame()
    if groups:
        quint = shared_quintiles({g: win.loc[win["group"] == g, "R"].to_numpy() for g in groups},
                                 {g: win.loc[win["group"] == g, "mpjpe_mm"].to_numpy() for g in groups})
        quint["mean 95% CI"] = _quintile_intervals(win, quint, groups, n_resamples)
    per_roll = []
    for _, r in ok.iterrows():
        R = np.asarray(list(r["step_R"]), dtype=np.float64)
        G = np.asarray(list(r["step_g_mean"]), dtype=np.float64)
        n = steps_before(list(r["step_frames"]), int(r["fall_frame"]))
        per_roll.append({"task_id": r["task_id"], "group": r["group"], "seed": r["seed"], "fell": bool(r["fell"]),
                         "max_R": float(np.nanmax(_finite(R[:n]))) if np.isfinite(R[:n]).any() or np.isinf(R[:n]).any() else float("nan"),
                         "max_g_mean": float(np.nanmax(G[:n])) if np.isfinite(G[:n]).any() else float("nan")})
    roll = pd.DataFrame(per_roll)
    units = [("window", win, "fall_soon", "task_id"), ("rollout", roll, "fell", None)]
    auc = []
    for unit, data, label, cluster in units:
        if not len(data):
            continue
        for score in (("R", "g_mean") if unit == "window" else ("max_R", "max_g_mean")):
            for g in ("all", *groups):
                d = data if g == "all" else data[data["group"] == g]
                value = fall_auc(d[score], d[label])
                ci = (bootstrap_interval(fall_auc, d[score].to_numpy(), d[label].to_numpy(), n_resamples=n_resamples,
                                         groups=None if cluster is None else d[cluster].to_numpy())
                      if np.isfinite(value) else (float("nan"), float("nan")))
                auc.append({"unit": unit, "score": score, "group": g, "n": len(d), "positives": int(d[label].sum()),
                            "AUC": value, "AUC 95% CI": interval_text(*ci)})
    taus = []
    for unit, data, label, cluster in units:
        if not len(data):
            continue
        score = "R" if unit == "window" else "max_R"
        per_seed = []
        for seed, d in data.groupby("seed"):
            tau, f1 = f1_tau(d[score], d[label])
            per_seed.append(tau)
            taus.append({"unit": unit, "seed": str(int(seed)), "n": len(d), "positives": int(d[label].sum()),
                         "tau_star": tau, "tau* 95% CI": _tau_interval(d, score, label, cluster, n_resamples, tau),
                         "F1": f1})
        tau, f1 = f1_tau(data[score], data[label])
        taus.append({"unit": unit, "seed": "pooled", "n": len(data), "positives": int(data[label].sum()), "tau_star": tau,
                     "tau* 95% CI": _tau_interval(data, score, label, cluster, n_resamples, tau), "F1": f1})
        finite = np.asarray(per_seed, dtype=float)
        finite = finite[np.isfinite(finite)]
        taus.append({"unit": unit, "seed": "spread (std over seeds)", "n": int(finite.size), "positives": -1,
                     "tau_star": float(np.std(finite)) if finite.size else float("nan"), "tau* 95% CI": "",
                     "F1": float("nan")})
    return {"windows": win, "quintiles": quint, "auc": pd.DataFrame(auc), "tau": pd.DataFrame(taus), "rollouts": roll}


def _tau_interval(d, score: str, label: str, cluster: Optional[str], n_resamples: int, tau: float) -> str:
    if not np.isfinite(tau):
        return "n/a"
    ci = bootstrap_interval(lambda s, y: f1_tau(s, y)[0], d[score].to_numpy(), d[label].to_numpy(),
                            n_resamples=n_resamples, groups=None if cluster is None else d[cluster].to_numpy())
    return interval_text(*ci)


def _quintile_intervals(win, quint, groups, n_resamples: int) -> list:
    """Bootstrap interval (over rollouts) of each bin's mean window MPJPE, in ``quint``'s row order.

    Bins are assigned exactly as :func:`flowguard.metrics.shared_quintiles` does (interior edges,
    ``side="right"``), so each interval covers the rows that bin's mean was taken over.
    """
    his = quint[quint["group"] == groups[0]].sort_values("bin")["hi"].to_numpy()
    out = []
    for _, q in quint.iterrows():
        d = win[win["group"] == q["group"]]
        d = d[np.searchsorted(his[:-1], d["R"].to_numpy(), side="right") == int(q["bin"])]
        if len(d) < 2:
            out.append("n/a")
            continue
        out.append(interval_text(*bootstrap_interval(np.mean, d["mpjpe_mm"].to_numpy(), n_resamples=n_resamples,
                                                     groups=d["task_id"].to_numpy())))
    return out
