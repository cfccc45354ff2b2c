"""The rollout tasks of each experiment: content-addressed, so a shared rollout runs once."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputValidationError
from .components import Component

#: Base seed rule: step ``k`` of a rollout with seed ``s`` samples with ``s * SEED_STRIDE + k``.
SEED_STRIDE = 100003


@dataclass(frozen=True)
class RolloutTask:
    """One independent rollout.

    Attributes:
        arm: row label (an arm name of the plan).
        generator: import string of the generator factory.
        generator_kwargs: its keyword arguments as canonical JSON.
        gated: run through the Gate.
        schedule: ``((start_s, prompt), ...)``: each prompt holds until the next start.
        seed: base seed (see :data:`SEED_STRIDE`).
        frames: reference length, frames.
        group: "ID", "OOD" or "mixed" (what the prompts are).
    """

    arm: str
    generator: str
    generator_kwargs: str
    gated: bool
    schedule: tuple
    seed: int
    frames: int
    group: str

    @property
    def component(self) -> Component:
        return Component(self.generator, self.generator_kwargs)

    @property
    def task_id(self) -> str:
        """Stable id of the task's content (not its arm label or group)."""
        blob = json.dumps([self.generator, json.loads(self.generator_kwargs), self.gated,
                           [list(p) for p in self.schedule], self.seed, self.frames], sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["schedule"] = [list(p) for p in self.schedule]
        return d

    @staticmethod
    def from_dict(d: Mapping) -> "RolloutTask":
        return RolloutTask(str(d["arm"]), str(d["generator"]), str(d["generator_kwargs"]), bool(d["gated"]),
                           tuple((float(t), str(p)) for t, p in d["schedule"]), int(d["seed"]), int(d["frames"]),
                           str(d["group"]))


def task(arm, schedule, seed: int, frames: int, group: str) -> RolloutTask:
    """The task of ``arm`` (a :class:`~flowguard.eval.plan.Arm`) on ``schedule``."""
    return RolloutTask(arm.name, arm.generator.target, arm.generator.kwargs_json, arm.gated,
                       tuple((float(t), str(p)) for t, p in schedule), int(seed), int(frames), group)


def pick_prompts(prompts: Sequence[str], n: int) -> list:
    """``n`` prompts spread evenly over a list (prompt files are grouped by action)."""
    prompts = [p for p in prompts if p.strip()]
    if not prompts or n < 1:
        raise InputValidationError(f"need at least one prompt and n >= 1; got {len(prompts)} prompts, n={n}")
    idx = np.linspace(0, len(prompts) - 1, min(n, len(prompts))).round().astype(int)
    return [prompts[i] for i in dict.fromkeys(idx)]


def seed_range(seeds: int, first_seed: int = 0) -> range:
    """The base seeds of an experiment: ``first_seed`` .. ``first_seed + seeds - 1``. A generator tuned at some
    seeds is best read at others: one seed's noises are the same for every prompt, so a model chosen for doing
    well on them does well on them again."""
    if seeds < 1 or first_seed < 0:
        raise InputValidationError(f"need seeds >= 1 and first_seed >= 0; got seeds={seeds}, first_seed={first_seed}")
    return range(first_seed, first_seed + seeds)


def executability_tasks(arms: Sequence, prompts: Sequence[str], seeds: int, frames: int, first_seed: int = 0) -> list:
    """Experiment 1: every arm x ID prompt x seed, one prompt per rollout."""
    base_seeds = seed_range(seeds, first_seed)
    return [task(a, ((0.0, p),), s, frames, "ID") for a in arms for p in prompts for s in base_seeds]


def stage2_tasks(arm, id_prompts: Sequence[str], ood_prompts: Sequence[str], seeds: int, frames: int,
                 first_seed: int = 0) -> list:
    """Experiment 2: one ungated arm (Stage 1 off, so OOD prompts reach the generator) on ID and OOD prompts."""
    if arm.gated:
        raise InputValidationError(f"stage2 needs an ungated arm; {arm.name!r} is gated")
    base_seeds = seed_range(seeds, first_seed)
    return [task(arm, ((0.0, p),), s, frames, g)
            for g, ps in (("ID", id_prompts), ("OOD", ood_prompts)) for p in ps for s in base_seeds]


def gate_tasks(ungated, gated, id_prompts: Sequence[str], ood_prompts: Sequence[str], seeds: int, frames: int,
               fps: float = 50.0, first_seed: int = 0) -> list:
    """Experiment 3: sessions ID -> OOD -> ID (thirds of the session), ungated and gated."""
    base_seeds = seed_range(seeds, first_seed)
    third = frames / fps / 3.0
    n = min(len(id_prompts), len(ood_prompts))
    tasks = []
    for i in range(n):
        sched = ((0.0, id_prompts[i]), (round(third, 4), ood_prompts[i]),
                 (round(2 * third, 4), id_prompts[(i + 1) % len(id_prompts)]))
        for s in base_seeds:
            for arm in (ungated, gated):
                tasks.append(task(arm, sched, s, frames, "mixed"))
    return tasks
