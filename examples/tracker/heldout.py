"""The held-out dynamic clips: chosen by a hash of the clip name before any v4 tuning.

    python -m examples.tracker.heldout > examples/tracker/heldout_clips.txt

Rule: the dynamic clips (not in :data:`eval_clips.QUASI_STATIC`) are grouped by kind from
their name (jump / kick / steps = walk, crawl, box, step / dance = the rest); within a kind
they are sorted by ``sha256(name)`` and the first ``HELD_OUT_PER_KIND[kind]`` are held out.
No tuning decision of v4 looked at their results; they are reported separately.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

HELD_OUT_PER_KIND = {"jump": 3, "kick": 2, "dance": 3, "steps": 2}
HELD_OUT_FILE = Path(__file__).with_name("heldout_clips.txt")


def kind_of(name: str) -> str:
    """Kind of a clip from its name: ``jump``, ``kick``, ``steps`` or ``dance``."""
    if "jump" in name:
        return "jump"
    if "kick" in name:
        return "kick"
    if any(s in name for s in ("walk", "crawl", "box", "step")):
        return "steps"
    return "dance"


def choose(dynamic_names) -> list[str]:
    """The held-out names among ``dynamic_names`` by the rule above (sorted)."""
    out = []
    for kind, k in HELD_OUT_PER_KIND.items():
        group = sorted((n for n in dynamic_names if kind_of(n) == kind), key=lambda n: hashlib.sha256(n.encode()).hexdigest())
        out += group[:k]
    return sorted(out)


def held_out() -> frozenset[str]:
    """The committed held-out list (``heldout_clips.txt``, ``#`` comments ignored)."""
    lines = HELD_OUT_FILE.read_text().splitlines()
    return frozenset(s.strip() for s in lines if s.strip() and not s.lstrip().startswith("#"))


if __name__ == "__main__":
    from .eval_clips import QUASI_STATIC, default_motions_dir

    names = sorted(p.stem for p in default_motions_dir().glob("*.npz"))
    print("# Held-out dynamic clips (examples/tracker/heldout.py: per kind, the first by sha256(name)).")
    print("# Chosen before any v4 tuning; no tuning decision looked at their results.")
    for n in choose([n for n in names if n not in QUASI_STATIC]):
        print(n)
