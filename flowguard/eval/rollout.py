"""One rollout: stream a reference (through the Gate or not), track it in closed loop, score it.

Ungated rollouts record R with an :class:`~flowguard.InstabilityMonitor` whose
threshold never triggers, so the probe only measures. A worker builds each
generator, tracker, encoder and Gate once and reuses it for its tasks.
"""

from __future__ import annotations

import json
import sys
import time
from functools import lru_cache
from typing import Callable, Mapping, Sequence

import numpy as np

from ..errors import InputValidationError
from .components import Component, build_cached
from .context import RunContext
from .tasks import SEED_STRIDE, RolloutTask
from .tracker import TrackedMotion, as_tracker, run_tracker

NEVER = sys.float_info.max  # tau_stab of the measuring-only probe (the monitor needs a finite tau)
REJECT_STAGES = ("semantic", "generator", "instability", "kinematic")


# --- per-process caches -------------------------------------------------------------------------
def generator_of(component: Component, app_dir: str):
    return build_cached(component, app_dir)


def tracker_of(ctx: RunContext):
    return as_tracker(build_cached(ctx.tracker_component, ctx.app_dir), f"tracker {ctx.tracker_component.describe()}")


@lru_cache(maxsize=2)
def encoder_of(name: str, app_dir: str):
    if ":" in name:
        return Component(name).build(app_dir)
    from ..encoders import get_encoder

    return get_encoder(name)


@lru_cache(maxsize=2)
def gate_of(spec: str, app_dir: str):
    from pathlib import Path

    from ..errors import ConfigError

    if not spec:
        raise ConfigError("a gated arm needs a Gate: pass --gate-config FILE or set gate in the evaluation plan")
    if ":" in spec and not spec.endswith(".toml"):
        return Component(spec).build(app_dir)
    from ..gate import Gate

    path = Path(spec)
    return Gate.from_config(path if path.is_absolute() else Path(app_dir) / path)


@lru_cache(maxsize=2)
def screen_of(robot: str):
    from ..kinematic import KinematicScreen
    from ..robots import get_robot

    return KinematicScreen(get_robot(robot))


@lru_cache(maxsize=64)
def embedding_of(encoder: str, app_dir: str, prompt: str) -> np.ndarray:
    return np.asarray(encoder_of(encoder, app_dir).encode([prompt]), dtype=np.float32)[0]


def initial_history(generator, robot: str):
    """``generator.initial_history()`` when it offers one, else the robot's nominal pose held
    for ``history_frames`` frames (pelvis at the nominal height, upright)."""
    from ..protocols import Segment
    from ..robots import get_robot

    make = getattr(generator, "initial_history", None)
    if callable(make):
        return make()
    spec = get_robot(robot)
    return Segment.hold(spec.nominal_q, [0.0, 0.0, float(spec.nominal_root_pos[2])], [1.0, 0.0, 0.0, 0.0],
                        max(1, int(generator.history_frames)), float(generator.fps))


def schedule_fn(schedule) -> Callable[[float], str]:
    """The prompt in force at session time ``t`` (s) of a ``((start_s, prompt), ...)`` schedule."""
    pairs = sorted((float(t), str(p)) for t, p in schedule)

    def at(t: float) -> str:
        return [p for t0, p in pairs if t + 1e-9 >= t0][-1] if t + 1e-9 >= pairs[0][0] else pairs[0][1]

    return at


# --- streaming ------------------------------------------------------------------------------------
def stream_ungated(task: RolloutTask, ctx: RunContext):
    """Reference segments and per-step records of the bare generator, R measured by a never-triggering probe."""
    from ..instability import InstabilityMonitor
    from ..protocols import Segment, has_velocity_field, start_stream

    gen = generator_of(task.component, ctx.app_dir)
    start_stream(gen)  # the generator is shared by the rollouts of this process
    probe = (InstabilityMonitor(tau_stab=NEVER, num_probes=ctx.num_probes, method=ctx.method, seed=0)
             if has_velocity_field(gen) else None)
    prompt_at = schedule_fn(task.schedule)
    history = initial_history(gen, ctx.robot)
    parts, steps, n, k = [], [], 0, 0
    while n < task.frames:
        prompt = prompt_at(n / float(gen.fps))
        emb = embedding_of(ctx.encoder, ctx.app_dir, prompt)
        if probe is not None:
            probe.begin_step()
        t0 = time.perf_counter()
        seg = gen.sample(history, emb, probe=probe, seed=task.seed * SEED_STRIDE + k)
        ms = 1e3 * (time.perf_counter() - t0)
        reading = probe.end_step() if probe is not None else None
        if not isinstance(seg, Segment) or not seg.is_finite() or seg.num_frames < 1:
            raise InputValidationError(f"generator returned a non-finite, empty or invalid segment at step {k}")
        steps.append(dict(prompt=prompt, accepted=True, stage="", reason="", fallback=False,
                          R=float(reading.R) if reading is not None else float("nan"),
                          g_mean=float(reading.g_mean) if reading is not None else float("nan"),
                          frames=seg.num_frames, gen_ms=ms))
        parts.append(seg)
        history = seg.tail(int(gen.history_frames))
        n += seg.num_frames
        k += 1
    return parts, steps, float(gen.fps)


def stream_gated(task: RolloutTask, ctx: RunContext):
    """Executed segments (generated, fallback or hold) and per-step decisions of a Gate session."""
    gen = generator_of(task.component, ctx.app_dir)
    gate = gate_of(ctx.gate, ctx.app_dir)
    guarded = gate.wrap(gen, seed=task.seed * SEED_STRIDE)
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


# --- scoring --------------------------------------------------------------------------------------
def frame_mpjpe_mm(executed: Mapping, reference: Mapping, n: int, spec=None) -> np.ndarray:
    """(n,) root-relative MPJPE per frame, mm, over the first ``n`` frames (Pinocchio FK of ``spec``)."""
    from ..evaluation import body_positions

    if n <= 0:
        return np.zeros(0)
    a = body_positions(np.asarray(executed["joint_pos"])[:n], np.asarray(executed["root_pos"])[:n],
                       np.asarray(executed["root_quat_wxyz"])[:n], spec)
    b = body_positions(np.asarray(reference["joint_pos"])[:n], np.asarray(reference["root_pos"])[:n],
                       np.asarray(reference["root_quat_wxyz"])[:n], spec)
    a, b = a - a[:, :1], b - b[:, :1]
    return 1000.0 * np.linalg.norm(a - b, axis=2).mean(axis=1)


def episodes(flags: Sequence[bool]) -> int:
    """Number of maximal runs of True."""
    f = np.asarray(flags, bool)
    return int(f[0] + np.sum(f[1:] & ~f[:-1])) if f.size else 0


def run_rollout(task: Mapping, ctx: Mapping) -> dict:
    """Generate, track and score one task; never raises (a failure is a row with ``error`` set).

    Args:
        task: :meth:`RolloutTask.to_dict`. ctx: :meth:`RunContext.to_dict`.

    Returns:
        One flat row: the task, the tracking metrics, JV/SC of the reference, per-step lists
        (``step_R``, ``step_g_mean``, ``step_accepted``, ``step_stage``, ``step_fallback``,
        ``step_frames``) and ``frame_mpjpe_mm`` over the valid frames.
    """
    t = RolloutTask.from_dict(task)
    row = {"task_id": t.task_id, **{k: v for k, v in t.to_dict().items() if k != "schedule"},
           "schedule": json.dumps(t.to_dict()["schedule"]), "error": ""}
    t_start = time.perf_counter()
    try:
        from ..evaluation import tracking_metrics
        from ..protocols import Segment
        from ..robots import get_robot

        c = RunContext.from_dict(ctx)
        spec = get_robot(c.robot)
        parts, steps, fps = (stream_gated if t.gated else stream_ungated)(t, c)
        ref = Segment.concat(parts)
        T = min(t.frames, ref.num_frames)
        reference = {"joint_pos": np.array(ref.joint_pos[:T]), "root_pos": np.array(ref.root_pos[:T]),
                     "root_quat_wxyz": np.array(ref.root_quat_wxyz[:T]), "fps": fps}
        rep = screen_of(c.robot).check(reference["joint_pos"], 1.0 / fps, root_pos=reference["root_pos"],
                                       root_quat_wxyz=reference["root_quat_wxyz"])
        t_track = time.perf_counter()
        tracked: TrackedMotion = run_tracker(tracker_of(c), reference)
        track_s = time.perf_counter() - t_track
        m = tracking_metrics(tracked.executed, tracked.reference, saturation=tracked.saturation, spec=spec,
                             e_dof_exclude=c.e_dof_exclude)
        per_frame = frame_mpjpe_mm(tracked.executed, tracked.reference, int(m.valid_frames), spec)
        accepted = [s["accepted"] for s in steps]
        row.update(
            success=bool(m.success), fell=m.fall_frame is not None, fall_frame=-1 if m.fall_frame is None else int(m.fall_frame),
            valid_frames=int(m.valid_frames), e_mpjpe_mm=float(m.e_mpjpe_mm), e_gmpjpe_mm=float(m.e_gmpjpe_mm),
            e_dof_deg=float(m.e_dof_deg), torque_sat=float(m.torque_saturation_rate),
            jv=float(rep.joint_limit_violation_rate), sc=float(rep.self_collision_rate),
            n_steps=len(steps), accepted_steps=int(sum(accepted)),
            fallback_episodes=episodes([not a for a in accepted]),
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
