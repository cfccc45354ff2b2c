"""Shared parts of the Gate tests: a table encoder, a calibrated scorer, a Gate factory.

Only public API that also exists before the fail-closed work, so that the finding
tests can be run against an older checkout to show they fail there.
"""

from __future__ import annotations

import numpy as np

DIM = 16
ID_PROMPTS = ["walk forward", "squat down", "stand", "wave", "turn left"]
OOD_PROMPT = "do a double backflip"


class TableEncoder:
    """A deterministic encoder over a fixed prompt table; counts its calls."""

    name = "test-table"
    dim = DIM

    def __init__(self, table):
        self.table = table
        self.calls = 0
        self.seen_chars = 0

    def encode(self, prompts):
        self.calls += 1
        self.seen_chars += sum(len(p) for p in prompts)
        return np.stack([self.table.get(p, self.table["walk forward"]) for p in prompts]).astype(np.float32)


def make_parts():
    from flowguard.semantic import MahalanobisScorer

    rng = np.random.default_rng(0)
    centre = rng.standard_normal(DIM)
    train = centre + 0.3 * rng.standard_normal((400, DIM))
    table = {p: (centre + 0.3 * rng.standard_normal(DIM)).astype(np.float32) for p in ID_PROMPTS}
    table[OOD_PROMPT] = (centre + 3.0 * rng.standard_normal(DIM)).astype(np.float32)
    table["nan prompt"] = np.full(DIM, np.nan, np.float32)
    scorer = MahalanobisScorer(encoder_name=TableEncoder.name).fit(train)
    scorer.calibrate(accept=0.999)
    return scorer, table


def make_gate(spec, parts, *, budgets=None, stage2=True, tau=0.5, screen=None, **kw):
    from flowguard.gate import Gate, StageBudgets
    from flowguard.instability import InstabilityMonitor
    from flowguard.kinematic import KinematicScreen

    scorer, table = parts
    monitor = InstabilityMonitor(tau_stab=tau, method="central-diff", seed=0, history_size=200) if stage2 else None
    screen = screen if screen is not None else KinematicScreen(spec, collision="spheres")
    # A generous generator budget: the shared test machine must not turn load into timeouts.
    budgets = budgets if budgets is not None else StageBudgets(generator_ms=5000.0)
    return Gate(semantic=scorer, instability=monitor, kinematic=screen, encoder=TableEncoder(table),
                budgets=budgets, **kw)
