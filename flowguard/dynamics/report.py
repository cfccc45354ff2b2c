"""Per-clip tables and figures of ``flowguard screen --report``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def write_table(folder: Path, rows: list, checks) -> tuple:
    """``screen.csv`` and ``screen.md``: one row per clip, the flagged share per check (%)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cols = [*checks, "any"]
    with open(folder / "screen.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["file", "frames", "fps", "ground_offset_m", *cols])
        for r in rows:
            w.writerow([r["file"], r["frames"], r["fps"], r["ground_offset_m"], *(r["flagged_share"][c] for c in cols)])
    lines = ["| clip | frames | fps | " + " | ".join(f"{c} %" for c in cols) + " |",
             "|---|---|---|" + "---|" * len(cols)]
    for r in rows:
        lines.append(f"| {Path(r['file']).stem} | {r['frames']} | {r['fps']:g} | "
                     + " | ".join(f"{100 * r['flagged_share'][c]:.1f}" for c in cols) + " |")
    (folder / "screen.md").write_text("\n".join(lines) + "\n")
    return folder / "screen.csv", folder / "screen.md"


def plot_clip(path: Path, title: str, report, checks, fps: float) -> Path:
    """Flag raster (one row per check) over time, with the ZMP margin and torque ratio when screened."""
    from ..plots import _pyplot, _save

    plt = _pyplot()
    values = getattr(report, "values", {}) or {}
    curves = [c for c in ("balance", "torque") if c in values]
    fig, axes = plt.subplots(1 + len(curves), 1, figsize=(9, 1.2 + 0.3 * len(checks) + 1.6 * len(curves)),
                             sharex=True, squeeze=False)
    T = len(report.frame_flags)
    t = np.arange(T) / fps
    raster = np.array([report.kind_flags.get(c, np.zeros(T, bool)) for c in checks], float)
    ax = axes[0, 0]
    ax.imshow(raster, aspect="auto", interpolation="nearest", cmap="Reds", vmin=0, vmax=1,
              extent=(0, T / fps, len(checks) - 0.5, -0.5))
    ax.set_yticks(range(len(checks)), checks)
    ax.set_title(f"{title}: flagged frames ({100 * report.frame_flags.mean():.1f}% any)")
    labels = {"balance": ("ZMP margin (m)", 0.0), "torque": ("max |tau| / effort", 1.0)}
    for ax, c in zip(axes[1:, 0], curves):
        ax.plot(t, values[c], lw=0.8)
        ax.axhline(labels[c][1], color="k", lw=0.6, ls="--")
        ax.set_ylabel(labels[c][0])
    axes[-1, 0].set_xlabel("time (s)")
    return _save(fig, path, 110)
