"""Generate and track SafeFlow rollouts for the Stage 3 dynamics fall study (docs/stage3-dynamics.md).

    python benchmarks/dynamics_rollouts.py --out /tmp/dyn_rollouts --num-prompts 12 --seeds 2 --variants flow reflow

Each rollout is streamed ungated from the nominal stand (R measured per 8-frame step by a
never-triggering Stage 2 probe, ``flowguard.eval.rollout.stream_ungated``), tracked by the shipped
tracker, and written as ``OUT/<task_id>.npz``: the reference the tracker received (50 fps,
ground-aligned; ``joint_pos``, ``root_pos``, ``root_quat_wxyz``, ``fps``), ``fall_frame``
(-1 if none), ``step_R``, ``step_frames``, ``variant``, ``group``, ``prompt``, ``seed``.
Existing files are skipped, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--num-prompts", type=int, default=12)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--variants", nargs="+", default=["flow", "reflow"])
    args = ap.parse_args(argv)
    import json

    from examples.tracker import track
    from flowguard.eval.context import RunContext
    from flowguard.eval.rollout import stream_ungated
    from flowguard.eval.tasks import RolloutTask, pick_prompts
    from flowguard.protocols import Segment

    read = lambda p: [ln.strip() for ln in open(ROOT / p) if ln.strip() and not ln.startswith("#")]  # noqa: E731
    groups = {"ID": pick_prompts(read("calibration/id_val_prompts.txt"), args.num_prompts),
              "OOD": pick_prompts(read("calibration/ood_extreme_dynamics.txt"), args.num_prompts)}
    ctx = RunContext(tracker="examples.tracker:track", app_dir=str(ROOT))  # tracked below, not by the harness
    args.out.mkdir(parents=True, exist_ok=True)
    tasks = [RolloutTask(v, "examples.safeflow:load_pretrained", json.dumps({"variant": v}, sort_keys=True), False,
                         ((0.0, p),), s, args.frames, g)
             for s in range(args.seeds) for v in args.variants for g, ps in groups.items() for p in ps]
    for i, t in enumerate(tasks):
        path = args.out / f"{t.task_id}.npz"
        if path.exists():
            continue
        parts, steps, fps = stream_ungated(t, ctx)
        ref = Segment.concat(parts)
        T = min(t.frames, ref.num_frames)
        reference = {"joint_pos": np.array(ref.joint_pos[:T]), "root_pos": np.array(ref.root_pos[:T]),
                     "root_quat_wxyz": np.array(ref.root_quat_wxyz[:T]), "fps": fps}
        res = track(reference)
        ff = res.metrics.fall_frame
        tracked = res.reference
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, joint_pos=tracked["joint_pos"], root_pos=tracked["root_pos"],
                 root_quat_wxyz=tracked["root_quat_wxyz"], fps=np.float64(tracked["fps"]),
                 fall_frame=np.int64(-1 if ff is None else ff),
                 step_R=np.array([s["R"] for s in steps]), step_frames=np.array([s["frames"] for s in steps]),
                 variant=np.str_(t.arm), group=np.str_(t.group), prompt=np.str_(t.schedule[0][1]),
                 seed=np.int64(t.seed))
        os.replace(tmp, path)
        print(f"[{i + 1}/{len(tasks)}] {t.arm} {t.group} seed {t.seed} {t.schedule[0][1]!r}: "
              f"fall {ff} ({res.wall_s:.1f} s tracking)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
