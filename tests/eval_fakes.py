"""Fakes the evaluation-harness tests reach by import string (``eval_fakes:...``, app_dir = tests/)."""

from __future__ import annotations

import hashlib

import numpy as np

from flowguard.eval.tracker import TrackedMotion

FALL_AT = 45  # frame at which FallingTracker's pelvis drops below 0.3 m


class HashEncoder:
    """Deterministic 384-d unit embeddings from a prompt's hash (no model download)."""

    name, dim = "hash", 384

    def encode(self, prompts):
        out = []
        for p in prompts:
            seed = int(hashlib.sha1(p.encode()).hexdigest()[:8], 16)
            v = np.random.default_rng(seed).standard_normal(self.dim)
            out.append(v / np.linalg.norm(v))
        return np.asarray(out, dtype=np.float32)


def make_encoder():
    return HashEncoder()


def make_gate():
    from flowguard import Gate, InstabilityMonitor, KinematicScreen

    return Gate(semantic=None, instability=InstabilityMonitor(tau_stab=5.0, method="central-diff", num_probes=4, seed=0),
                kinematic=KinematicScreen.for_g1(), encoder=HashEncoder())


class NoHistoryToy:
    """The toy flow model without ``initial_history``: the harness must start it from the robot's nominal pose."""

    def __init__(self, **kw):
        from flowguard.testing import ToyFlowGenerator

        self._toy = ToyFlowGenerator(**kw)
        self.history_frames, self.future_frames, self.fps = 3, self._toy.future_frames, self._toy.fps
        self.joint_names = self._toy.joint_names
        self.first_history = None

    def sample(self, history, embedding, *, probe=None, seed=None):
        if self.first_history is None:
            self.first_history = history
        return self._toy.sample(history, embedding, probe=probe, seed=seed)


class FallingTracker:
    """Perfect tracking, then the pelvis drops below 0.3 m at frame FALL_AT (the rollout stops there)."""

    def __init__(self, fall_at: int = FALL_AT):
        self.fall_at = fall_at

    def reset(self, reference):
        self.ref = {k: np.array(reference[k], dtype=float) for k in ("joint_pos", "root_pos", "root_quat_wxyz")}
        self.rows = []

    def step(self) -> bool:
        t = len(self.rows)
        frame = {k: v[t].copy() for k, v in self.ref.items()}
        if t == self.fall_at:
            frame["root_pos"][2] = 0.2
        self.rows.append(frame)
        return t != self.fall_at and t + 1 < len(self.ref["joint_pos"])

    def result(self) -> TrackedMotion:
        executed = {k: np.array([r[k] for r in self.rows]) for k in self.ref}
        return TrackedMotion(executed, self.ref)


class NotATracker:
    def track(self, reference):
        return reference


class StreamCountingToy:
    """The toy flow model with flowguard's optional ``start_stream()`` hook: counts the streams begun and
    the samples drawn before each begins (a stateful generator, such as a clocked SafeFlow one)."""

    def __init__(self, **kw):
        from flowguard.testing import ToyFlowGenerator

        self._toy = ToyFlowGenerator(**kw)
        self.history_frames, self.future_frames, self.fps = 2, self._toy.future_frames, self._toy.fps
        self.joint_names, self.embedding_dim = self._toy.joint_names, self._toy.embedding_dim
        self.velocity = self._toy.velocity
        self.samples = 0
        self.started_after = []  # samples drawn when each stream began

    def start_stream(self):
        self.started_after.append(self.samples)

    def sample(self, history, embedding, *, probe=None, seed=None):
        self.samples += 1
        return self._toy.sample(history, embedding, probe=probe, seed=seed)
