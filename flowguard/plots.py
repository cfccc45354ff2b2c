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


def _out(path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path
