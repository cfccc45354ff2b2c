"""Signature rules checked and re-derived on the real clips' 6 s windows only (never on generated motion).

    python -m examples.safeflow.rule_calibration [--motions DIR] [--out results/rules_real_windows.md]

A *real window* is a 300-frame (6 s, the fidelity rollouts' length) slice of a real clip, every
50 frames (the whole clip when shorter), labelled with its clip's prompt-set action
(:data:`fidelity.ACCEPTED`); clips of other data actions (turning jumps, golf swings, ...) are the
column "other". "stand" windows are the clips' quiet lead-in/out runs of >= 1 s (whole run, as no
real clip stands for 6 s). Every rate weighs each clip equally (a window weighs 1 / its clip's
windows), so the 135 s dance clip does not decide the dance rule alone.

**The principle of the v2 thresholds** (:func:`derive_thresholds`): a rule keeps the v1 rule's
measurements and directions (:data:`fidelity.RULE_CONDITIONS`); only the rules that hold on fewer
than :data:`MIN_SENSITIVITY` of their own action's real windows are re-derived ("stand" is the
issue's specification and never is). For a quantile level q in :data:`QUANTILE_LEVELS`, each ">="
threshold becomes min(v1 threshold, clip-weighted q-quantile of the measurement over the own
action's windows) and each "<=" threshold max(v1, (1 - q)-quantile): a threshold is only loosened,
and only as far as the own action's real windows need (a condition v1 does not have, such as the
side jump's upright pelvis, sits at the quantile itself). The smallest q (the most sensitive rule) is
taken for which no other action's windows pass more often than max(:data:`OTHER_ACTION_CAP`, their
v1 rate). If no level meets that, the measurements cannot separate the action on the real data and
the rule keeps its v1 thresholds (reported, not hidden).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from .fidelity import (ACCEPTED, HERE, REDERIVED_V2, RULE_CONDITIONS, RULE_SETS, THRESHOLDS_V1, Measures,
                       feature_value, measure, rule_from_thresholds, sole_heights)

WINDOW_FRAMES = 300         # the fidelity rollouts' length (6 s at 50 fps)
WINDOW_STRIDE = 50
MIN_STAND_FRAMES = 50       # quiet edge runs at least 1 s long are "stand" windows
MIN_SENSITIVITY = 0.8       # a rule re-derived when it holds on fewer of its own action's windows
OTHER_ACTION_CAP = 0.25     # at most this share of any other action's windows may pass a re-derived rule
QUANTILE_LEVELS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3)
ACTIONS = tuple(ACCEPTED)   # the ten prompt-set actions
# "stand" is the specification of the fallback (< 0.1 m drift, no lift), not a calibration
FIXED_RULES = ("stand",)


@dataclass(frozen=True)
class RealWindow:
    clip: str
    action: str       # prompt-set action of the clip, or "other"
    weight: float     # 1 / windows of the clip (per column)
    measures: Measures


def real_windows(clips) -> list:
    """:class:`RealWindow` s of ``clips`` (``data.load_clips`` output): 6 s windows and quiet-edge stand runs."""
    from .data import quiet_frames

    action_of = {d: a for a, ds in ACCEPTED.items() for d in ds}
    out = []
    for c in clips:
        soles = sole_heights(c.joint_pos, c.root_pos, c.root_quat)
        cut = lambda a, b: measure(c.joint_pos[a:b], c.root_pos[a:b], c.root_quat[a:b], soles=soles[a:b])  # noqa: E731
        starts = range(0, max(len(c.joint_pos) - WINDOW_FRAMES, 0) + 1, WINDOW_STRIDE)
        out += [RealWindow(c.name, action_of.get(c.action, "other"), 1.0 / len(starts), cut(s, s + WINDOW_FRAMES))
                for s in starts]
        runs = _quiet_edge_runs(quiet_frames(c))
        out += [RealWindow(c.name, "stand", 1.0 / len(runs), cut(a, b)) for a, b in runs]
    return out


def _quiet_edge_runs(quiet: np.ndarray) -> list:
    """(start, stop) of the quiet run touching the clip's start and the one touching its end, if >= 1 s."""
    n, runs = len(quiet), []
    head = int(np.argmin(quiet)) if not quiet.all() else n
    tail = int(np.argmin(quiet[::-1])) if not quiet.all() else 0
    if head >= MIN_STAND_FRAMES:
        runs.append((0, head))
    if tail >= MIN_STAND_FRAMES and n - tail > head:
        runs.append((n - tail, n))
    return runs


def pass_rates(rule, windows) -> dict:
    """Window action -> clip-weighted share of its windows on which ``rule`` (Measures -> bool) holds."""
    out = {}
    for a in sorted({w.action for w in windows}):
        ws = [w for w in windows if w.action == a]
        out[a] = float(np.average([bool(rule(w.measures)) for w in ws], weights=[w.weight for w in ws]))
    return out


def confusion(rules: dict, windows) -> dict:
    """{rule action: {window action: pass rate}} for the ``rules`` of one rule set."""
    return {a: pass_rates(rules[a], windows) for a in ACTIONS}


def weighted_quantile(values, weights, q: float) -> float:
    """Lower weighted quantile: the smallest value whose cumulative weight share reaches ``q``."""
    v, w = np.asarray(values, float), np.asarray(weights, float)
    order = np.argsort(v, kind="stable")
    cum = np.cumsum(w[order]) / w.sum()
    return float(v[order][min(np.searchsorted(cum, q - 1e-12), len(v) - 1)])


def derive_thresholds(windows) -> tuple:
    """(thresholds {action: {measurement: value}}, report {action: str}) by the module's principle."""
    v1 = RULE_SETS["v1"]
    thresholds, report = {}, {}
    others_of = lambda a: [w for w in windows if w.action not in (a, "other")]  # noqa: E731
    for a in ACTIONS:
        own = [w for w in windows if w.action == a]
        sens = pass_rates(v1[a], own).get(a, 0.0)
        if a in FIXED_RULES or not own or sens >= MIN_SENSITIVITY:
            thresholds[a] = dict(THRESHOLDS_V1[a])
            why = "a specification, not calibrated" if a in FIXED_RULES else "v1 already holds"
            report[a] = f"kept v1 ({why}; sensitivity {sens:.0%})"
            continue
        weights = [w.weight for w in own]
        allowed = {b: max(OTHER_ACTION_CAP, r) for b, r in pass_rates(v1[a], others_of(a)).items()}
        best = None
        for q in QUANTILE_LEVELS:
            th = {}
            for f, op in RULE_CONDITIONS[a]:
                edge = weighted_quantile([feature_value(w.measures, f) for w in own], weights, q if op == ">=" else 1 - q)
                v1_t = THRESHOLDS_V1[a][f]
                # loosen only: a v1 threshold moves to the own windows' quantile only where it rejects
                # them; a condition v1 lacks sits at the quantile itself
                th[f] = round(edge if v1_t is None else min(v1_t, edge) if op == ">=" else max(v1_t, edge), 3)
            rates = pass_rates(rule_from_thresholds(a, th), others_of(a))
            if all(r <= allowed[b] + 1e-9 for b, r in rates.items()):
                best = (q, th, max(rates, key=rates.get))
                best = best + (rates[best[2]],)
                break
        if best is None:
            thresholds[a] = dict(THRESHOLDS_V1[a])
            report[a] = (f"kept v1: loosening at any quantile level in {QUANTILE_LEVELS} lets another action's "
                         f"windows pass above max({OTHER_ACTION_CAP:.0%}, their v1 rate) (v1 sensitivity {sens:.0%})")
        else:
            q, th, worst, rate = best
            if th == THRESHOLDS_V1[a]:
                thresholds[a] = th
                report[a] = (f"kept v1: the first quantile level meeting the cap (q = {q}) loosens nothing "
                             f"(sensitivity {sens:.0%})")
                continue
            own_rate = pass_rates(rule_from_thresholds(a, th), own)[a]
            report[a] = (f"re-derived at q = {q}: sensitivity {sens:.0%} -> {own_rate:.0%}; most-passed other "
                         f"action {worst} {rate:.0%}")
            thresholds[a] = th
    return thresholds, report


def confusion_markdown(conf: dict, windows) -> str:
    cols = [a for a in ACTIONS + ("other",) if any(w.action == a for w in windows)]
    n = {a: (sum(w.action == a for w in windows), len({w.clip for w in windows if w.action == a})) for a in cols}
    lines = ["| rule \\ window action | " + " | ".join(f"{a} ({n[a][0]} w / {n[a][1]} clips)" for a in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for r in ACTIONS:
        cells = [f"**{100 * conf[r][a]:.0f}**" if a == r else f"{100 * conf[r][a]:.0f}" for a in cols]
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Optional[list] = None) -> int:
    from .data import default_motions_dir, load_clips

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "rules_real_windows.md")
    args = ap.parse_args(argv)
    windows = real_windows(load_clips(args.motions or default_motions_dir()))
    thresholds, report = derive_thresholds(windows)
    text = ["# Signature rules on the real clips' windows (no generated motion)", "",
            "`python -m examples.safeflow.rule_calibration` (principle: `examples/safeflow/rule_calibration.py`). "
            "Cells: % of the column action's real windows on which the row's rule holds, each clip weighing equally; "
            "diagonal = sensitivity. 6 s windows every 1 s (whole clip when shorter); stand = quiet lead-in/out "
            "runs >= 1 s; other = clips of data actions outside the ten.", ""]
    for name in ("v1", "v2"):
        text += [f"## Rules {name}", "", confusion_markdown(confusion(RULE_SETS[name], windows), windows), ""]
    text += ["## Derivation (v2)", ""] + [f"* {a}: {report[a]}; thresholds {thresholds[a]}" for a in ACTIONS]
    derived = {a: thresholds[a] for a in ACTIONS if thresholds[a] != THRESHOLDS_V1[a]}
    text += ["", f"`fidelity.REDERIVED_V2` equals this derivation: {REDERIVED_V2 == derived} ({derived})"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(text) + "\n")
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
