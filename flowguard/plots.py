"""Every figure flowguard draws (matplotlib), so the rest never imports matplotlib.

Each function takes plain arrays or DataFrames, writes one PNG and returns its path.
matplotlib is imported inside the functions (extra ``plot``) with the Agg backend.
"""

from __future__ import annotations

from pathlib import Path


def _pyplot():
    from .errors import require

    mpl = require("matplotlib", "plot")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path, dpi: int) -> Path:
    """Lay out ``fig``, write it as a PNG at ``path`` (parents created), close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


# Public names of the two helpers above, for figures made outside the library (examples/).
pyplot = _pyplot
save_figure = _save


# --- Stage 1 (semantic gate) -------------------------------------------------
def plot_score_distributions(scores_by_set, thresholds, path, title="Stage 1 scores") -> Path:
    """Histogram of d^2 per prompt set with vertical lines at each threshold.

    Args:
        scores_by_set: name -> (N,) scores (higher = riskier).
        thresholds: name (e.g. ``"tau_95"``) -> tau.
        path: PNG to write.
    """
    import numpy as np

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    finite = np.concatenate([np.asarray(s)[np.isfinite(s)] for s in scores_by_set.values()])
    bins = np.linspace(finite.min(), finite.max(), 40)
    for name, s in scores_by_set.items():
        ax.hist(np.asarray(s)[np.isfinite(s)], bins=bins, alpha=0.5, density=True, label=name)
    for (name, tau), style in zip(thresholds.items(), ("--", ":", "-.", "-")):
        ax.axvline(tau, color="k", linestyle=style, label=f"{name} = {tau:.0f}")
    ax.set_xlabel("squared Mahalanobis distance d$^2$ (higher = riskier)")
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path, dpi=120)


def plot_roc_curves(curves, path, title="Stage 1 ROC (OOD = positive)") -> Path:
    """ROC curves, one per OOD set.

    Args:
        curves: name -> (fpr, tpr, auroc); FPR = share of ID rejected,
            TPR = share of OOD rejected.
        path: PNG to write.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for name, (fpr, tpr, auc) in curves.items():
        ax.plot(fpr, tpr, label=f"{name} (AUROC {auc:.3f})")
    ax.plot([0, 1], [0, 1], color="0.7", linestyle=":")
    ax.set_xlabel("ID rejected (FPR)")
    ax.set_ylabel("OOD rejected (TPR)")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path, dpi=120)


def decision_timeline(records, path, title: str = "flowguard streaming session"):
    """R, d^2 and the Gate's decisions over a session (one record per step).

    Args:
        records: decision-log records (``Decision.to_record()`` dicts).
        path: PNG to write.
    """
    import numpy as np

    plt = _pyplot()
    records = list(records)
    t = np.array([r["time_s"] for r in records], dtype=float)

    def series(stage):
        vals, taus = [], []
        for r in records:
            s = r["stages"].get(stage, {})
            score = s.get("score")
            vals.append(np.nan if score is None else (np.inf if score == "inf" else float(score)))
            tau = s.get("threshold")
            taus.append(np.nan if tau is None else float(tau))
        return np.array(vals), np.array(taus)

    R, tau_R = series("instability")
    d2, tau_d2 = series("semantic")
    fig, axes = plt.subplots(3, 1, figsize=(10, 6.5), sharex=True, height_ratios=[2, 2, 1.3])
    ax = axes[0]
    finite = np.where(np.isfinite(R), R, np.nan)
    ax.plot(t, finite, ".-", color="tab:blue", label="R (Stage 2)")
    if np.isfinite(tau_R).any():
        ax.axhline(np.nanmax(tau_R), color="tab:red", ls="--", label=r"$\tau_{stab}$")
    ax.set_ylabel("R")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1]
    ax.plot(t, d2, ".-", color="tab:purple", label=r"$d^2$ (Stage 1)")
    if np.isfinite(tau_d2).any():
        ax.axhline(np.nanmax(tau_d2), color="tab:red", ls="--", label=r"$\tau_{sem}$")
    ax.set_ylabel(r"$d^2$")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    colours = {None: "tab:green", "semantic": "tab:purple", "instability": "tab:blue",
               "kinematic": "tab:orange", "generator": "tab:red"}
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.16)) if len(t) else []
    for ti, w, r in zip(t, dt, records):
        colour = "tab:olive" if r["awaiting"] else colours.get(r["stage"], "tab:gray")
        ax.barh(0, w, left=ti, color=colour, height=0.8)
    prev = None
    for ti, r in zip(t, records):
        if r["prompt"] != prev:
            ax.axvline(ti, color="k", lw=0.6)
            ax.text(ti, 0.55, r["prompt"][:22], fontsize=7, rotation=20, va="bottom")
            prev = r["prompt"]
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours.values()] + [plt.Rectangle((0, 0), 1, 1, color="tab:olive")]
    labels = ["accepted", "rej. Stage 1", "rej. Stage 2", "rej. Stage 3", "rej. generator", "awaiting (stand)"]
    ax.legend(handles, labels, ncol=6, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.45))
    ax.set_yticks([])
    ax.set_ylim(-0.5, 1.6)
    ax.set_xlabel("session time (s)")
    axes[0].set_title(title)
    return _save(fig, path, dpi=110)


# --- closed-loop evaluation (flowguard evaluate) -------------------------------------------
def plot_instability_quintiles(quintiles, path, title="Tracking MPJPE per shared R quintile") -> Path:
    """Mean window MPJPE per shared absolute R quintile, one bar per group, counts on top
    (the layout of the paper's Fig. 5).

    Args:
        quintiles: :func:`flowguard.metrics.shared_quintiles` output (``group, bin, lo, hi, mean, count``).
        path: PNG to write.
    """
    import numpy as np

    plt = _pyplot()
    groups = list(dict.fromkeys(quintiles["group"]))
    bins = sorted(set(int(b) for b in quintiles["bin"]))
    width = 0.8 / max(len(groups), 1)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for i, g in enumerate(groups):
        d = quintiles[quintiles["group"] == g].set_index("bin").reindex(bins)
        x = np.arange(len(bins)) + (i - (len(groups) - 1) / 2) * width
        bars = ax.bar(x, d["mean"].fillna(0.0), width, label=g)
        for b, n in zip(bars, d["count"].fillna(0).astype(int)):
            ax.annotate(f"n={n}", (b.get_x() + b.get_width() / 2, b.get_height()), ha="center", va="bottom", fontsize=7)
    first = quintiles[quintiles["group"] == groups[0]].set_index("bin").reindex(bins)
    ax.set_xticks(np.arange(len(bins)))
    ax.set_xticklabels([f"Q{b + 1}\n[{lo:.2g}, {hi:.2g}]" for b, lo, hi in zip(bins, first["lo"], first["hi"])], fontsize=8)
    ax.set_xlabel("shared absolute R quintile (R range)")
    ax.set_ylabel("mean window MPJPE (mm)")
    ax.legend()
    ax.set_title(title, fontsize=10)
    return _save(fig, path, dpi=80)


def plot_results_table(df, path, title="", float_fmt="{:.2f}") -> Path:
    """A DataFrame rendered as a table image (the evaluation tables as PNG)."""
    plt = _pyplot()
    cells = [[(float_fmt.format(v) if isinstance(v, float) else str(v)) for v in row] for row in df.itertuples(index=False)]
    fig, ax = plt.subplots(figsize=(min(2 + 1.3 * len(df.columns), 22), 0.9 + 0.32 * (len(df) + 1)))
    ax.axis("off")
    table = ax.table(cellText=cells, colLabels=[str(c) for c in df.columns], loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    table.scale(1, 1.3)
    if title:
        ax.set_title(title, fontsize=9)
    return _save(fig, path, dpi=80)
