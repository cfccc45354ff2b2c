"""Guarded toy generators the producer process builds from an import string (``sim_fakes:toy_guarded``),
and the helpers the sim and process tests share (``approved_frames``, ``process_alive``)."""

from __future__ import annotations

import numpy as np

DIM = 16


class ConstEncoder:
    name, dim = "const", DIM

    def encode(self, prompts):
        return np.full((len(prompts), DIM), 0.1, np.float32)  # a target the toy reaches without self-collision


def toy_guarded(fault=None, slow_s: float = 0.2, seed: int = 0, crash_after: int = 0):
    """The Gate (Stage 2 + Stage 3, no Stage 1) around a ToyFlowGenerator; ``crash_after`` > 0 kills
    the process at that Gate step (a producer that dies without a word)."""
    import os

    from flowguard.gate import Gate, StageBudgets
    from flowguard.instability import InstabilityMonitor
    from flowguard.kinematic import KinematicScreen
    from flowguard.testing import ToyFlowGenerator

    spec = KinematicScreen.for_g1().spec
    gate = Gate(instability=InstabilityMonitor(tau_stab=0.5, method="central-diff", seed=0),
                kinematic=KinematicScreen(spec, collision="spheres"), encoder=ConstEncoder(),
                budgets=StageBudgets(generator_ms=10_000.0))
    guarded = gate.wrap(ToyFlowGenerator(spec, embedding_dim=DIM, fault=fault, slow_s=slow_s), seed=seed)
    if crash_after:
        step, calls = guarded.step, {"n": 0}

        def crashing(prompt):
            calls["n"] += 1
            if calls["n"] > crash_after:
                os._exit(3)
            return step(prompt)

        guarded.step = crashing
    return guarded


def approved_frames(result):
    """Every frame of every played Gate segment, as (7 + n,) rows keyed by bytes."""
    rows = set()
    for item in result.played:
        seg = item.decision.executed
        for i in range(seg.num_frames):
            rows.add(np.concatenate([seg.root_pos[i], seg.root_quat_wxyz[i], seg.joint_pos[i]]).tobytes())
    return rows


def process_alive(pid):
    """The process exists and is not a zombie (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
