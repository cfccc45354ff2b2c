"""Closed-loop experiments of the paper's system-level evaluation (Sec. IV-B, IV-C, Tables II-III, Fig. 5).

A rollout is one independent task: a prompt schedule, a generator variant, a
seed, gated or not. It is generated as a streamed reference (through the Gate
when gated), tracked by the tracker and scored; the row it yields goes to a
Parquet dataset, one file per task, so an interrupted run resumes by skipping
the task ids already written. The generator, tracker and Gate are reached
through import strings (``"examples.safeflow:load_pretrained"``,
``"examples.tracker:track"``, a TOML path), so ``flowguard`` never imports
``examples``.

Experiments (see :mod:`flowguard.commands.evaluate`):

1. **executability**: Flow, +Guid., +Guid.&Reflow unguarded and +Guid.&Reflow behind
   the Gate on in-distribution prompts (Table II layout).
2. **stage2**: R per 10-frame window against tracking MPJPE (shared absolute quintiles,
   ID vs extreme-dynamics OOD), R and g-bar as fall predictors, F1-optimal tau_stab per seed.
3. **gate**: streaming sessions ID -> OOD -> ID with and without the Gate.
4. **latency**: :func:`run_latency` (Table III layout).

Ungated rollouts record R with an :class:`~flowguard.InstabilityMonitor` whose
threshold never triggers, so the probe only measures.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterable, Mapping, Optional, Sequence

import numpy as np

from .config import resolve_import
from .errors import ConfigError, InputValidationError

ARMS = {  # arm label -> (generator variant, gated)
    "Flow": ("flow", False),
    "+Guid.": ("guided", False),
    "+Guid.&Reflow": ("reflow", False),
    "+Guid.&Reflow + Gate": ("reflow", True),
}
STEP_FRAMES = 8  # frames per generation step of the reference generator (50 fps, 6.25 Hz)
WINDOW = 10  # frames per Stage 2 validation window (paper Sec. IV-C)
FALL_HORIZON = 50  # frames: a window is "fall-preceding" when the fall comes within 1 s after it
NEVER = sys.float_info.max  # tau_stab of the measuring-only probe (the monitor needs a finite tau)
REJECT_STAGES = ("semantic", "generator", "instability", "kinematic")


# --- tasks -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutTask:
    """One independent rollout.

    Attributes:
        arm: row label (a key of :data:`ARMS` for the standard arms).
        variant: generator variant passed as ``variant=`` to the generator factory.
        gated: run through the Gate.
        schedule: ``((start_s, prompt), ...)``: each prompt holds until the next start.
        seed: base seed; step ``k`` samples with ``seed * 100003 + k`` gated or not.
        frames: reference length, frames.
        group: "ID", "OOD" or "mixed" (what the prompts are).
    """

    arm: str
    variant: str
    gated: bool
    schedule: tuple
    seed: int
    frames: int
    group: str

    @property
    def task_id(self) -> str:
        """Stable id of the task's content (the same rollout in two experiments is run once)."""
        blob = json.dumps([self.variant, self.gated, [list(p) for p in self.schedule], self.seed, self.frames],
                          sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["schedule"] = [list(p) for p in self.schedule]
        return d

    @staticmethod
    def from_dict(d: Mapping) -> "RolloutTask":
        return RolloutTask(d["arm"], d["variant"], bool(d["gated"]), tuple((float(t), str(p)) for t, p in d["schedule"]),
                           int(d["seed"]), int(d["frames"]), d["group"])


def pick_prompts(prompts: Sequence[str], n: int) -> list:
    """``n`` prompts spread evenly over a list (prompt files are grouped by action)."""
    prompts = [p for p in prompts if p.strip()]
    if not prompts or n < 1:
        raise InputValidationError(f"need at least one prompt and n >= 1; got {len(prompts)} prompts, n={n}")
    idx = np.linspace(0, len(prompts) - 1, min(n, len(prompts))).round().astype(int)
    return [prompts[i] for i in dict.fromkeys(idx)]


def executability_tasks(prompts: Sequence[str], seeds: int, frames: int, arms: Iterable[str] = tuple(ARMS)) -> list:
    """Experiment 1: every arm x ID prompt x seed, one prompt per rollout."""
    return [RolloutTask(a, ARMS[a][0], ARMS[a][1], ((0.0, p),), s, frames, "ID")
            for a in arms for p in prompts for s in range(seeds)]


def stage2_tasks(id_prompts: Sequence[str], ood_prompts: Sequence[str], seeds: int, frames: int,
                 arm: str = "+Guid.&Reflow") -> list:
    """Experiment 2: the deployed model, ungated (Stage 1 off: OOD prompts reach the generator)."""
    variant = ARMS[arm][0]
    return [RolloutTask(arm, variant, False, ((0.0, p),), s, frames, g)
            for g, ps in (("ID", id_prompts), ("OOD", ood_prompts)) for p in ps for s in range(seeds)]


def gate_tasks(id_prompts: Sequence[str], ood_prompts: Sequence[str], seeds: int, frames: int, fps: float = 50.0) -> list:
    """Experiment 3: sessions ID -> OOD -> ID (thirds of the session), with and without the Gate."""
    third = frames / fps / 3.0
    n = min(len(id_prompts), len(ood_prompts))
    tasks = []
    for i in range(n):
        sched = ((0.0, id_prompts[i]), (round(third, 4), ood_prompts[i]), (round(2 * third, 4), id_prompts[(i + 1) % len(id_prompts)]))
        for s in range(seeds):
            for arm, gated in (("+Guid.&Reflow", False), ("+Guid.&Reflow + Gate", True)):
                tasks.append(RolloutTask(arm, "reflow", gated, sched, s, frames, "mixed"))
    return tasks


# --- what a worker needs ----------------------------------------------------------------------
@dataclass(frozen=True)
class RunContext:
    """How to reach the generator, tracker, encoder and Gate (plain strings, so workers can rebuild them).

    Attributes:
        generator: ``"module:callable"`` taking ``variant=``.
        tracker: ``"module:callable"``: ``track(reference_dict) -> TrackResult`` (``.metrics``,
            ``.executed``, ``.reference``).
        gate: Gate TOML path, or ``"module:callable"`` returning a Gate.
        encoder: encoder registry name (``"minilm"``) or ``"module:callable"``.
        app_dir: put on ``sys.path`` before importing (the project checkout).
        num_probes, method: the measuring-only Stage 2 probe of ungated rollouts.
    """

    generator: str = "examples.safeflow:load_pretrained"
    tracker: str = "examples.tracker:track"
    gate: str = "examples/gate.toml"
    encoder: str = "minilm"
    app_dir: str = field(default_factory=lambda: str(Path.cwd()))
    num_probes: int = 16
    method: str = "auto"

    def fingerprint(self) -> dict:
        """What a rollout depends on beyond its task, as ``{component: sha256}``.

        ``settings`` (every field but ``app_dir``), and the bytes of the files behind
        ``generator``, ``tracker`` and ``encoder`` (the module's whole package
        directory: code and checkpoint, not its docs, figures or CSVs) and behind
        ``gate`` (the completed TOML and the files it names, e.g. the Stage 1
        calibration). A Parquet dataset records it, and :meth:`RolloutStore.bind`
        refuses to mix rollouts made under another one: the task id alone says nothing
        about the model or tracker that ran it.
        """
        fields = {k: v for k, v in asdict(self).items() if k != "app_dir"}
        out = {"settings": hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()}
        for name in ("generator", "tracker", "encoder"):
            target = getattr(self, name)
            if ":" in target:
                out[name] = _digest(_import_files(target.partition(":")[0], self.app_dir))
        if self.gate.endswith(".toml") or ":" not in self.gate:
            path = Path(self.gate) if Path(self.gate).is_absolute() else Path(self.app_dir) / self.gate
            out["gate"] = _gate_digest(path)
        else:
            out["gate"] = _digest(_import_files(self.gate.partition(":")[0], self.app_dir))
        return out


# Documentation, figures and result tables next to the code do not change what a rollout does
# (and ``eval_clips`` rewrites its CSV in the tracker's own folder).
_NOT_INPUTS = {".md", ".rst", ".txt", ".png", ".jpg", ".jpeg", ".svg", ".gif", ".pdf", ".html", ".csv", ".pyc"}


def _import_files(module: str, app_dir: str) -> list:
    """The files behind a module: its package directory (code, weights, configs; not docs,
    figures or CSV tables), or the module file itself."""
    import importlib.util

    if app_dir and app_dir not in sys.path:
        sys.path.insert(0, app_dir)
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.origin or not Path(spec.origin).is_file():
        return []  # unresolvable here: only the name (in "settings") is fingerprinted
    origin = Path(spec.origin)
    if spec.submodule_search_locations:  # a package: everything under its directory
        return sorted(f for f in origin.parent.rglob("*")
                      if f.is_file() and "__pycache__" not in f.parts and f.suffix.lower() not in _NOT_INPUTS)
    return [origin]


def _gate_digest(path: Path) -> str:
    """sha256 of a Gate TOML as :func:`~flowguard.config.load_config` completes it (defaults
    filled in, so an edited comment is not a new Gate), with each file or folder it names
    (the Stage 1 calibration, the limits) counted by its content, not by its path."""
    from .config import PATH_KEYS, load_config

    try:
        cfg = load_config(path)
    except ConfigError:
        return _digest([path])  # missing or invalid here: its name and bytes only
    cfg.pop("_base_dir")
    for section, key in PATH_KEYS:
        value = cfg[section][key]
        if value is not None:
            p = Path(value)
            cfg[section][key] = _digest(sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p])
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()


def _digest(files: Iterable[Path]) -> str:
    """sha256 over (name, bytes) of each file; a missing file counts by its name only."""
    h = hashlib.sha256()
    for f in files:
        f = Path(f)
        h.update(f.name.encode() + b"\0")
        if f.is_file():
            h.update(f.read_bytes())
        h.update(b"\1")
    return h.hexdigest()


def resolve(target: str, app_dir: Optional[str] = None):
    """The object named by ``"package.module:attr"`` (see :func:`flowguard.config.resolve_import`)."""
    return resolve_import(target, app_dir)


# Per-process caches: a Ray or pool worker builds each model once and reuses it for its tasks.
@lru_cache(maxsize=8)
def _generator(target: str, variant: str, app_dir: str):
    return resolve(target, app_dir)(variant=variant)


@lru_cache(maxsize=2)
def _encoder(name: str, app_dir: str):
    if ":" in name:
        return resolve(name, app_dir)()
    from .encoders import get_encoder

    return get_encoder(name)


@lru_cache(maxsize=2)
def _gate(spec: str, app_dir: str):
    if ":" in spec and not spec.endswith(".toml"):
        return resolve(spec, app_dir)()
    from .config import build_gate

    path = Path(spec)
    return build_gate(path if path.is_absolute() else Path(app_dir) / path)


@lru_cache(maxsize=1)
def _screen():
    from .kinematic import KinematicScreen

    return KinematicScreen.for_g1()


@lru_cache(maxsize=64)
def _embedding(encoder: str, app_dir: str, prompt: str) -> np.ndarray:
    return np.asarray(_encoder(encoder, app_dir).encode([prompt]), dtype=np.float32)[0]


def _schedule_fn(schedule) -> Callable[[float], str]:
    pairs = sorted((float(t), str(p)) for t, p in schedule)

    def at(t: float) -> str:
        return [p for t0, p in pairs if t + 1e-9 >= t0][-1] if t + 1e-9 >= pairs[0][0] else pairs[0][1]

    return at


# --- one rollout ------------------------------------------------------------------------------
def _stream_ungated(task: RolloutTask, ctx: RunContext):
    """Reference segments and per-step records of the bare generator, R measured by a never-triggering probe."""
    from .instability import InstabilityMonitor
    from .protocols import Segment, has_velocity_field

    gen = _generator(ctx.generator, task.variant, ctx.app_dir)
    probe = (InstabilityMonitor(tau_stab=NEVER, num_probes=ctx.num_probes, method=ctx.method, seed=0)
             if has_velocity_field(gen) else None)
    prompt_at = _schedule_fn(task.schedule)
    history = gen.initial_history()
    parts, steps, n, k = [], [], 0, 0
    while n < task.frames:
        prompt = prompt_at(n / float(gen.fps))
        emb = _embedding(ctx.encoder, ctx.app_dir, prompt)
        if probe is not None:
            probe.begin_step()
        t0 = time.perf_counter()
        seg = gen.sample(history, emb, probe=probe, seed=task.seed * 100003 + k)
        ms = 1e3 * (time.perf_counter() - t0)
        reading = probe.end_step() if probe is not None else None
        if not isinstance(seg, Segment) or not seg.is_finite():
            raise InputValidationError(f"generator returned a non-finite or invalid segment at step {k}")
        steps.append(dict(prompt=prompt, accepted=True, stage="", reason="", fallback=False,
                          R=float(reading.R) if reading is not None else float("nan"),
                          g_mean=float(reading.g_mean) if reading is not None else float("nan"),
                          frames=seg.num_frames, gen_ms=ms))
        parts.append(seg)
        history = seg.tail(int(gen.history_frames))
        n += seg.num_frames
        k += 1
    return parts, steps, float(gen.fps)


def _stream_gated(task: RolloutTask, ctx: RunContext):
    """Executed segments (generated, fallback or hold) and per-step decisions of a Gate session."""
    gen = _generator(ctx.generator, task.variant, ctx.app_dir)
    gate = _gate(ctx.gate, ctx.app_dir)
    guarded = gate.wrap(gen, seed=task.seed * 100003)
    fps = float(gen.fps)
    decisions = guarded.run(list(task.schedule), seconds=task.frames / fps)
    steps = []
    for d in decisions:
        r = d.stages.get("instability")
        g = d.stages.get("generator")
        steps.append(dict(prompt=d.prompt, accepted=bool(d.accepted), stage=d.stage or "", reason=d.reason[:160],
                          fallback=bool(d.fallback or d.held),
                          R=float(r.score) if r is not None and r.score is not None else float("nan"),
                          g_mean=float("nan"), frames=d.executed.num_frames,
                          gen_ms=float(g.latency_ms) if g is not None else float("nan")))
    return [d.executed for d in decisions], steps, fps


def frame_mpjpe_mm(executed: Mapping, reference: Mapping, n: int) -> np.ndarray:
    """(n,) root-relative MPJPE per frame, mm, over the first ``n`` frames (Pinocchio FK)."""
    from .evaluation import body_positions

    if n <= 0:
        return np.zeros(0)
    a = body_positions(np.asarray(executed["joint_pos"])[:n], np.asarray(executed["root_pos"])[:n],
                       np.asarray(executed["root_quat_wxyz"])[:n])
    b = body_positions(np.asarray(reference["joint_pos"])[:n], np.asarray(reference["root_pos"])[:n],
                       np.asarray(reference["root_quat_wxyz"])[:n])
    a, b = a - a[:, :1], b - b[:, :1]
    return 1000.0 * np.linalg.norm(a - b, axis=2).mean(axis=1)


def _episodes(flags: Sequence[bool]) -> int:
    """Number of maximal runs of True."""
    f = np.asarray(flags, bool)
    return int(f[0] + np.sum(f[1:] & ~f[:-1])) if f.size else 0


def run_rollout(task: Mapping, ctx: Mapping) -> dict:
    """Generate, track and score one task; never raises (a failure is a row with ``error`` set).

    Args:
        task: :meth:`RolloutTask.to_dict`. ctx: ``asdict(RunContext)``.

    Returns:
        One flat row: the task, the tracking metrics, JV/SC of the reference, per-step lists
        (``step_R``, ``step_g_mean``, ``step_accepted``, ``step_stage``, ``step_fallback``) and
        ``frame_mpjpe_mm`` over the valid frames.
    """
    t = RolloutTask.from_dict(task)
    c = RunContext(**ctx)
    row = {"task_id": t.task_id, **{k: v for k, v in t.to_dict().items() if k != "schedule"},
           "schedule": json.dumps(t.to_dict()["schedule"]), "error": ""}
    t_start = time.perf_counter()
    try:
        from .protocols import Segment

        parts, steps, fps = (_stream_gated if t.gated else _stream_ungated)(t, c)
        ref = Segment.concat(parts)
        T = min(t.frames, ref.num_frames)
        reference = {"joint_pos": np.array(ref.joint_pos[:T]), "root_pos": np.array(ref.root_pos[:T]),
                     "root_quat_wxyz": np.array(ref.root_quat_wxyz[:T]), "fps": fps}
        rep = _screen().check(reference["joint_pos"], 1.0 / fps, root_pos=reference["root_pos"],
                              root_quat_wxyz=reference["root_quat_wxyz"])
        t_track = time.perf_counter()
        result = resolve(c.tracker, c.app_dir)(reference)
        track_s = time.perf_counter() - t_track
        m = result.metrics
        per_frame = frame_mpjpe_mm(result.executed, result.reference, int(m.valid_frames))
        accepted = [s["accepted"] for s in steps]
        row.update(
            success=bool(m.success), fell=m.fall_frame is not None, fall_frame=-1 if m.fall_frame is None else int(m.fall_frame),
            valid_frames=int(m.valid_frames), e_mpjpe_mm=float(m.e_mpjpe_mm), e_gmpjpe_mm=float(m.e_gmpjpe_mm),
            e_dof_deg=float(m.e_dof_deg), torque_sat=float(m.torque_saturation_rate),
            jv=float(rep.joint_limit_violation_rate), sc=float(rep.self_collision_rate),
            n_steps=len(steps), accepted_steps=int(sum(accepted)),
            fallback_episodes=_episodes([not a for a in accepted]),
            **{f"rej_{s}": int(sum(1 for st in steps if st["stage"] == s)) for s in REJECT_STAGES},
            gen_ms_median=float(np.nanmedian([s["gen_ms"] for s in steps])) if steps else float("nan"),
            track_s=float(track_s),
            step_R=[float(s["R"]) for s in steps], step_g_mean=[float(s["g_mean"]) for s in steps],
            step_accepted=accepted, step_stage=[s["stage"] for s in steps], step_reason=[s["reason"] for s in steps],
            step_fallback=[bool(s["fallback"]) for s in steps], step_frames=[int(s["frames"]) for s in steps],
            frame_mpjpe_mm=[float(x) for x in per_frame],
        )
    except Exception as exc:  # one broken rollout must not end a long run; the row says why
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = float(time.perf_counter() - t_start)
    return row


# --- the Parquet dataset --------------------------------------------------------------------------
class RolloutStore:
    """A Parquet dataset directory with one file per finished rollout (``<task_id>.parquet``).

    A file is written to a temporary name and renamed, so an interrupted run leaves
    only whole rollouts behind; rows with an ``error`` are kept but redone on resume.
    """

    def __init__(self, root):
        from .errors import require

        self.pa = require("pyarrow", "cluster")
        import pyarrow.parquet as pq

        self.pq = pq
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def bind(self, fingerprint: Mapping[str, str]) -> None:
        """Tie the dataset to a :meth:`RunContext.fingerprint`, or refuse a different one.

        A dataset that already holds rollouts made under another generator, tracker,
        Gate or settings raises :class:`~flowguard.errors.ConfigError` naming what
        changed (resuming it would mix two systems in one table); an empty one, or
        one without a record (written before records existed), takes the new one.
        """
        from .errors import ConfigError

        path = self.root / "context.json"
        fingerprint = dict(fingerprint)
        if path.is_file() and self.done_ids():
            try:
                old = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ConfigError(f"{path} is not valid JSON ({exc}); delete it or choose another --data directory") from exc
            changed = sorted(k for k in set(old) | set(fingerprint) if old.get(k) != fingerprint.get(k))
            if changed:
                raise ConfigError(f"{self.root} holds rollouts made with a different {', '.join(changed)} "
                                  f"(files or settings changed since); choose another --data directory or delete it")
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(fingerprint, indent=1, sort_keys=True))
        os.replace(tmp, path)

    def done_ids(self) -> set:
        """Task ids already finished without error."""
        done = set()
        for f in self.root.glob("*.parquet"):
            try:
                err = self.pq.read_table(f, columns=["error"]).column("error").to_pylist()
            except Exception:  # an unreadable file is redone, not trusted
                continue
            if err and not err[0]:
                done.add(f.stem)
        return done

    def write(self, row: Mapping) -> Path:
        path = self.root / f"{row['task_id']}.parquet"
        tmp = path.with_suffix(".parquet.tmp")
        self.pq.write_table(self.pa.Table.from_pylist([dict(row)]), tmp)
        os.replace(tmp, path)
        return path

    def read(self, task_ids: Optional[Iterable[str]] = None):
        """The rows as a pandas DataFrame (all, or those of ``task_ids``, in that order)."""
        import pandas as pd

        ids = list(task_ids) if task_ids is not None else sorted(f.stem for f in self.root.glob("*.parquet"))
        rows = [self.pq.read_table(self.root / f"{i}.parquet").to_pylist()[0]
                for i in ids if (self.root / f"{i}.parquet").exists()]
        return pd.DataFrame(rows)


# --- fan-out -------------------------------------------------------------------------------------
def choose_executor(executor: str, workers: int, address: Optional[str]) -> str:
    """``"auto"``: Ray for an ``address`` or ``workers > 1`` when installed, else a process pool; serial for 1 worker."""
    if executor != "auto":
        if executor not in ("ray", "process", "serial"):
            raise ConfigError(f"executor must be auto, ray, process or serial; got {executor!r}")
        return executor
    try:
        import ray  # noqa: F401
        has_ray = True
    except ImportError:
        has_ray = False
    if address:
        if not has_ray:
            raise ConfigError("--address needs Ray: pip install 'flowguard[cluster]'")
        return "ray"
    if workers <= 1:
        return "serial"
    return "ray" if has_ray else "process"


def execute(tasks: Sequence[RolloutTask], ctx: RunContext, store: RolloutStore, *, workers: int = 1,
            executor: str = "auto", address: Optional[str] = None, resume: bool = False, progress: bool = True,
            worker: Callable = run_rollout) -> dict:
    """Run every task not yet in ``store``; each finished row is written as soon as it arrives.

    Args:
        tasks: the rollouts (duplicates by task id are run once).
        ctx: how workers reach the models.
        store: the Parquet dataset.
        workers: parallel workers (CPUs of the local Ray instance or the process pool).
        executor: "auto", "ray", "process" or "serial" (see :func:`choose_executor`).
        address: an existing Ray cluster (``ray.init(address=...)``).
        resume: skip task ids already finished; without it a non-empty store is an error.
            A store whose rollouts were made under another ``ctx.fingerprint()`` (a changed
            checkpoint, tracker, Gate TOML or calibration) is an error either way.
        worker: the task function (``run_rollout``; tests inject others).

    Returns:
        ``{"executor", "ran", "skipped", "errors", "wall_s", "rollouts_per_min"}``.
    """
    unique = list({t.task_id: t for t in tasks}.values())
    store.bind(ctx.fingerprint())
    done = store.done_ids()
    if done and not resume:
        mine = done & {t.task_id for t in unique}
        if mine:
            raise ConfigError(f"{store.root} already holds {len(mine)} of these rollouts; pass --resume to continue "
                              f"(or choose another --data directory)")
    todo = [t for t in unique if t.task_id not in done]
    kind = choose_executor(executor, workers, address)
    bar = _bar(len(todo), progress)
    errors = []

    def sink(row):
        store.write(row)
        if row.get("error"):
            errors.append(f"{row['task_id']}: {row['error']}")
        bar.update(1)

    t0 = time.perf_counter()
    payload = [(t.to_dict(), asdict(ctx)) for t in todo]
    if todo:
        if kind == "serial":
            for args in payload:
                sink(worker(*args))
        elif kind == "process":
            _run_pool(worker, payload, workers, sink)
        else:
            _run_ray(worker, payload, workers, address, ctx.app_dir, sink)
    bar.close()
    wall = time.perf_counter() - t0
    return {"executor": kind, "ran": len(todo), "skipped": len(unique) - len(todo), "errors": errors,
            "wall_s": wall, "rollouts_per_min": 60.0 * len(todo) / wall if todo and wall > 0 else float("nan")}


def _bar(total: int, progress: bool):
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is None or not progress:
        class _Null:
            def update(self, n): ...
            def close(self): ...
        return _Null()
    return tqdm(total=total, unit="rollout", file=sys.stderr, dynamic_ncols=True)


def _run_pool(worker, payload, workers, sink) -> None:
    import concurrent.futures
    import multiprocessing

    # spawn: torch and MuJoCo are not fork-safe once initialised in the parent.
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(worker, *args) for args in payload]
        for f in concurrent.futures.as_completed(futures):
            sink(f.result())


def _run_ray(worker, payload, workers, address, app_dir, sink) -> None:
    from .errors import require

    ray = require("ray", "cluster")
    started = not ray.is_initialized()
    if started:
        env = {"env_vars": {"PYTHONPATH": os.pathsep.join([app_dir, os.environ.get("PYTHONPATH", "")]),
                            "OMP_NUM_THREADS": "1"}}
        if address:
            # A remote cluster does not share this disk: ship the checkout (checkpoint included).
            env["working_dir"] = app_dir
            env["excludes"] = [".git", "evaluation", "**/__pycache__", "*.parquet"]
            ray.init(address=address, runtime_env=env, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env=env)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(worker)
        pending = [remote.remote(*args) for args in payload]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                sink(ray.get(r))
    finally:
        if started:
            ray.shutdown()


# --- analysis (pure functions on rows) --------------------------------------------------------------
def window_table(step_R: Sequence[float], frame_err: Sequence[float], fall_frame: Optional[int], *,
                 step_g: Optional[Sequence[float]] = None, step_frames=STEP_FRAMES, window: int = WINDOW,
                 horizon: int = FALL_HORIZON):
    """Per-window R, g-bar, tracking MPJPE and fall label of one rollout.

    Window ``w`` covers frames ``[w*window, (w+1)*window)``; only windows whose frames all
    lie before the fall (``frame_err`` holds exactly the valid frames) are kept, as in the
    paper. Its R is the largest R of the generation steps overlapping it (step ``s`` made
    frames ``[s*step_frames, (s+1)*step_frames)``), likewise g-bar; ``fall_soon`` is True
    when the fall frame comes less than ``horizon`` frames after the window ends.

    Args:
        step_R: (S,) R per generation step. frame_err: (T_valid,) per-frame MPJPE, mm.
        fall_frame: first fallen frame, or None.
        step_g: (S,) g-bar per step, optional.
        step_frames: frames per step, an int or (S,) counts (a Gate's fallback steps are longer).

    Returns:
        DataFrame with columns ``window, start, R, g_mean, mpjpe_mm, fall_soon``.
    """
    import pandas as pd

    R = np.asarray(step_R, dtype=np.float64)
    G = np.full_like(R, np.nan) if step_g is None else np.asarray(step_g, dtype=np.float64)
    err = np.asarray(frame_err, dtype=np.float64)
    if G.shape != R.shape or R.ndim != 1 or err.ndim != 1:
        raise InputValidationError(f"step_R and step_g must be equal (S,) arrays and frame_err (T,); got {R.shape}, {G.shape}, {err.shape}")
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


def _finite(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    big = np.nanmax(x[np.isfinite(x)]) * 10 + 1 if np.isfinite(x).any() else 1.0
    return np.where(np.isposinf(x), big, x)  # R = inf (non-finite field) is the riskiest, not missing


def fall_auc(scores, labels) -> float:
    """AUROC of ``scores`` as a predictor of ``labels`` (1 = fall, positive); NaN if a class is missing."""
    from .metrics import auroc

    s, y = _finite(scores), np.asarray(labels, bool)
    keep = ~np.isnan(s)
    s, y = s[keep], y[keep]
    if y.all() or not y.any():
        return float("nan")
    return auroc(s[~y], s[y])


def f1_tau(scores, labels) -> tuple:
    """F1-optimal threshold ``(tau, f1)`` of ``scores`` for ``labels``; NaNs if a class is missing."""
    from .metrics import f1_optimal_threshold

    s, y = _finite(scores), np.asarray(labels, bool)
    keep = ~np.isnan(s)
    if y[keep].all() or not y[keep].any():
        return float("nan"), float("nan")
    return f1_optimal_threshold(s[keep], y[keep].astype(int))


def summarize_arms(df, by: str = "arm"):
    """Experiment 1 / 3 table: per arm, Succ and means of the metrics (errors over valid frames)."""
    import pandas as pd

    ok = df[df["error"] == ""]
    out = []
    for arm, g in ok.groupby(by, sort=False):
        out.append({
            by: arm, "rollouts": len(g), "Succ %": 100.0 * g["success"].mean(), "falls": int(g["fell"].sum()),
            "E_mpjpe (mm)": g["e_mpjpe_mm"].mean(), "E_dof (deg)": g["e_dof_deg"].mean(),
            "JV %": 100.0 * g["jv"].mean(), "SC %": 100.0 * g["sc"].mean(), "torque sat. %": 100.0 * g["torque_sat"].mean(),
            **{f"rej. {s}": int(g[f"rej_{s}"].sum()) for s in REJECT_STAGES},
            "fallback episodes": int(g["fallback_episodes"].sum()), "steps": int(g["n_steps"].sum()),
        })
    return pd.DataFrame(out)


def stage2_analysis(df, horizon: int = FALL_HORIZON) -> dict:
    """Experiment 2 tables: quintiles (Fig. 5), fall-prediction AUCs and per-seed F1-optimal tau_stab.

    Per window: ``fall_soon`` (a fall within ``horizon`` frames after the window). Per
    rollout: max R over the steps before the fall against ``fell``.
    """
    import pandas as pd

    from .metrics import shared_quintiles

    ok = df[df["error"] == ""]
    win = rollout_windows(ok, horizon=horizon)
    win = win[np.isfinite(win["R"])] if len(win) else win
    groups = [g for g in ("ID", "OOD") if len(win) and (win["group"] == g).any()]
    quint = shared_quintiles({g: win.loc[win["group"] == g, "R"].to_numpy() for g in groups},
                             {g: win.loc[win["group"] == g, "mpjpe_mm"].to_numpy() for g in groups}) if groups else pd.DataFrame()
    per_roll = []
    for _, r in ok.iterrows():
        R = np.asarray(list(r["step_R"]), dtype=np.float64)
        G = np.asarray(list(r["step_g_mean"]), dtype=np.float64)
        ff = int(r["fall_frame"])
        n = len(R) if ff < 0 else max(1, -(-ff // STEP_FRAMES))  # steps that made frames before the fall
        per_roll.append({"task_id": r["task_id"], "group": r["group"], "seed": r["seed"], "fell": bool(r["fell"]),
                         "max_R": float(np.nanmax(_finite(R[:n]))) if np.isfinite(R[:n]).any() or np.isinf(R[:n]).any() else float("nan"),
                         "max_g_mean": float(np.nanmax(G[:n])) if np.isfinite(G[:n]).any() else float("nan")})
    roll = pd.DataFrame(per_roll)
    auc = []
    for unit, data, label in (("window", win, "fall_soon"), ("rollout", roll, "fell")):
        if not len(data):
            continue
        for score in (("R", "g_mean") if unit == "window" else ("max_R", "max_g_mean")):
            for g in ("all", *groups):
                d = data if g == "all" else data[data["group"] == g]
                auc.append({"unit": unit, "score": score, "group": g, "n": len(d), "positives": int(d[label].sum()),
                            "AUC": fall_auc(d[score], d[label])})
    taus = []
    for unit, data, score, label in (("window", win, "R", "fall_soon"), ("rollout", roll, "max_R", "fell")):
        if not len(data):
            continue
        per_seed = []
        for seed, d in data.groupby("seed"):
            tau, f1 = f1_tau(d[score], d[label])
            per_seed.append(tau)
            taus.append({"unit": unit, "seed": str(int(seed)), "n": len(d), "positives": int(d[label].sum()),
                         "tau_star": tau, "F1": f1})
        tau, f1 = f1_tau(data[score], data[label])
        taus.append({"unit": unit, "seed": "pooled", "n": len(data), "positives": int(data[label].sum()), "tau_star": tau, "F1": f1})
        finite = np.asarray(per_seed, dtype=float)
        finite = finite[np.isfinite(finite)]
        taus.append({"unit": unit, "seed": "spread (std over seeds)", "n": int(finite.size), "positives": -1,
                     "tau_star": float(np.std(finite)) if finite.size else float("nan"), "F1": float("nan")})
    tau_df = pd.DataFrame(taus)
    return {"windows": win, "quintiles": quint, "auc": pd.DataFrame(auc), "tau": tau_df, "rollouts": roll}


# --- experiment 4: latency ------------------------------------------------------------------------
def _stats(ms: Sequence[float]) -> dict:
    a = np.asarray(ms, dtype=np.float64)
    med = float(np.median(a))
    return {"median_ms": med, "std_ms": float(np.std(a)), "p99_ms": float(np.percentile(a, 99)), "hz": 1e3 / med if med > 0 else float("inf"), "runs": int(a.size)}


def run_latency(ctx: RunContext = RunContext(), runs: int = 100, controller: Optional[str] = None,
                prompt: str = "walk forward") -> "object":
    """Experiment 4 (Table III layout): per-step latency of the generator and each gate stage.

    Generator rows time ``sample`` without a probe; "+ Stage k" rows add, run by run, the
    Stage 1 decision on a cached embedding, the Stage 2 probe (the monitor's own latency
    during a probed sample) and the Stage 3 screen of the segment, and report the cumulative
    sums. The text encoder (a new prompt each run, uncached) and the controller's 50 Hz frame
    step (``controller``, default ``<tracker module>:Tracker``, standing) are reported apart.

    Returns:
        DataFrame with columns ``component, added_median_ms, added_std_ms, median_ms, std_ms, p99_ms, hz, runs``.
    """
    import pandas as pd

    from .instability import InstabilityMonitor

    gate = _gate(ctx.gate, ctx.app_dir)
    enc = gate.encoder
    emb = np.asarray(enc.encode([prompt]), dtype=np.float32)[0]
    rows = []
    base = {}
    for label, variant in (("Generator (+Guid., NFE 10)", "guided"), ("Generator (+Guid.&Reflow, NFE 1)", "reflow")):
        gen = _generator(ctx.generator, variant, ctx.app_dir)
        hist = gen.initial_history()
        gen.sample(hist, emb, seed=0)  # warm-up (lazy kernels)
        ms, segs = [], []
        for k in range(runs):
            if k % 25 == 0:
                hist = gen.initial_history()
            t0 = time.perf_counter()
            seg = gen.sample(hist, emb, seed=k)
            ms.append(1e3 * (time.perf_counter() - t0))
            segs.append((hist, seg))
            hist = seg.tail(int(gen.history_frames))
        rows.append({"component": label, **_stats(ms)})
        base[variant] = (gen, np.asarray(ms), segs)
    gen, gen_ms, segs = base["reflow"]
    s1 = []
    for _ in range(runs):
        t0 = time.perf_counter()
        if gate.semantic is not None:
            gate.semantic.decide(emb[None, :])
        s1.append(1e3 * (time.perf_counter() - t0))
    tau = gate.instability.tau_stab if gate.instability is not None else 5.0
    mon = InstabilityMonitor(tau_stab=tau, num_probes=gate.instability.num_probes if gate.instability else 16,
                             method="auto", seed=0)
    mon.begin_step(); gen.sample(segs[0][0], emb, probe=mon, seed=0); mon.end_step()  # calibrate "auto" once
    s2, s3 = [], []
    for k, (hist, seg) in enumerate(segs):
        mon.begin_step()
        gen.sample(hist, emb, probe=mon, seed=k)
        s2.append(float(mon.end_step().latency_ms))
        t0 = time.perf_counter()
        gate.kinematic.check(seg.joint_pos, 1.0 / float(seg.fps), prev=hist.joint_pos[-2:], root_pos=seg.root_pos,
                             root_quat_wxyz=seg.root_quat_wxyz)
        s3.append(1e3 * (time.perf_counter() - t0))
    cum = gen_ms.copy()
    for label, added in (("+ Stage 1 (semantic OOD)", s1), ("+ Stage 2 (generation instability)", s2),
                         ("+ Stage 3 (kinematic screen)", s3)):
        cum = cum + np.asarray(added)
        a = _stats(added)
        rows.append({"component": label, "added_median_ms": a["median_ms"], "added_std_ms": a["std_ms"], **_stats(cum)})
    enc_ms = []
    for k in range(runs):
        t0 = time.perf_counter()
        enc.encode([f"{prompt} number {k}"])
        enc_ms.append(1e3 * (time.perf_counter() - t0))
    rows.append({"component": "Text encoder (separate, uncached)", **_stats(enc_ms)})
    ctrl = controller or ctx.tracker.partition(":")[0] + ":Tracker"
    tracker = resolve(ctrl, ctx.app_dir)()
    h = gen.initial_history()
    frame = np.concatenate([h.root_pos[-1], h.root_quat_wxyz[-1], h.joint_pos[-1]])
    tracker.reset(frame)
    tracker.step(frame)
    c_ms = []
    for _ in range(runs):
        t0 = time.perf_counter()
        tracker.step(frame)
        c_ms.append(1e3 * (time.perf_counter() - t0))
    rows.append({"component": "Controller step (separate, per 50 Hz frame, 10 physics steps)", **_stats(c_ms)})
    cols = ["component", "added_median_ms", "added_std_ms", "median_ms", "std_ms", "p99_ms", "hz", "runs"]
    return pd.DataFrame(rows).reindex(columns=cols)
