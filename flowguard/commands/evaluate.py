"""``flowguard evaluate {executability,stage2,gate,latency,all}``: the closed-loop experiments.

Rollouts (prompt schedule x generator variant x seed x gated or not) are generated,
tracked in simulation and scored; each finished rollout is a Parquet file under
``--data`` (default ``OUT/rollouts``), so ``--resume`` continues an interrupted run and
rollouts shared by two experiments run once. Tables go to ``OUT`` as CSV and PNG.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXPERIMENTS = ("executability", "stage2", "gate", "latency")


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="closed-loop experiments: executability, Stage 2 validation, Gate on/off, latency")
    _arguments(p)
    p.set_defaults(func=run)


def _arguments(p) -> None:
    p.add_argument("experiment", choices=(*EXPERIMENTS, "all"))
    p.add_argument("--prompts", default="calibration/id_val_prompts.txt", help="in-distribution prompt file")
    p.add_argument("--ood", default="calibration/ood_extreme_dynamics.txt", help="extreme-dynamics OOD prompt file")
    p.add_argument("--ood-semantic", default="calibration/ood_unseen_verbs.txt",
                   help="semantic OOD prompts, mixed into the Gate sessions with --ood")
    p.add_argument("--num-prompts", type=int, default=6, help="prompts per set, spread over the file")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--frames", type=int, default=300, help="reference frames per rollout (50 fps)")
    p.add_argument("--runs", type=int, default=100, help="latency: runs per component")
    p.add_argument("--out", default="evaluation", help="directory of the CSV/PNG tables")
    p.add_argument("--data", default=None, help="Parquet dataset directory (default OUT/rollouts)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--executor", default="auto", choices=("auto", "ray", "process", "serial"))
    p.add_argument("--address", default=None, help="an existing Ray cluster (ray.init(address=...))")
    p.add_argument("--resume", action="store_true", help="skip rollouts already in the dataset")
    p.add_argument("--generator", default="examples.safeflow:load_pretrained", help="generator factory (takes variant=)")
    p.add_argument("--tracker", default="examples.tracker:track", help="tracker: track(reference) -> TrackResult")
    p.add_argument("--gate-config", default="examples/gate.toml", help="Gate TOML (or module:callable)")
    p.add_argument("--app-dir", default=".",
                   help="directory the import strings and relative files resolve from (default: the working directory)")
    p.add_argument("--no-progress", action="store_true")


def _prompts(path: str, n: int, app_dir: str) -> list:
    from ..encoders import read_prompt_file
    from ..experiments import pick_prompts

    p = Path(path)
    return pick_prompts(read_prompt_file(p if p.is_absolute() else Path(app_dir) / p), n)


def md_table(df, digits: int = 2) -> str:
    """A DataFrame as a GitHub markdown table (no tabulate dependency)."""
    def fmt(v):
        if isinstance(v, float):
            return "nan" if v != v else f"{v:.{digits}f}"
        return str(v)

    head = "| " + " | ".join(map(str, df.columns)) + " |"
    sep = "|" + "---|" * len(df.columns)
    return "\n".join([head, sep] + ["| " + " | ".join(fmt(v) for v in row) + " |" for row in df.itertuples(index=False)])


def _save(df, out: Path, name: str, title: str, png: bool = True) -> None:
    from ..plots import plot_results_table

    df.to_csv(out / f"{name}.csv", index=False, float_format="%.4g")
    if png and len(df):
        plot_results_table(df, out / f"{name}.png", title=title)
    print(f"\n## {title}  ({out / (name + '.csv')})\n\n{md_table(df)}")


def _rollout_csv(df, out: Path, name: str) -> None:
    cols = [c for c in df.columns if not c.startswith(("step_", "frame_"))]
    df[cols].to_csv(out / f"{name}_rollouts.csv", index=False, float_format="%.4g")


def _run_tasks(name, tasks, ctx, store, args, out):
    from ..experiments import execute

    info = execute(tasks, ctx, store, workers=args.workers, executor=args.executor, address=args.address,
                   resume=args.resume, progress=not args.no_progress)
    # Later experiments of this invocation reuse the rollouts they share with earlier ones.
    args.resume = True
    info.update(experiment=name, tasks=len({t.task_id for t in tasks}), workers=args.workers)
    if info["ran"]:  # a pure re-analysis (everything resumed) keeps the measured run's record
        (out / f"run_{name}.json").write_text(json.dumps(info, indent=1))
    print(f"{name}: {info['ran']} rollouts run, {info['skipped']} resumed, executor {info['executor']}, "
          f"{info['wall_s']:.0f} s, {info['rollouts_per_min']:.2f} rollouts/min, {len(info['errors'])} errors",
          file=sys.stderr)
    for e in info["errors"][:5]:
        print(f"  error {e}", file=sys.stderr)
    df = store.read([t.task_id for t in tasks])
    # Rows are keyed by content; label them with this experiment's arm names.
    arms = {t.task_id: t.arm for t in tasks}
    df["arm"] = df["task_id"].map(arms)
    return df, info


def run(args) -> int:
    from .. import experiments as ex

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = ex.RunContext(generator=args.generator, tracker=args.tracker, gate=args.gate_config, app_dir=args.app_dir)
    store = ex.RolloutStore(args.data or out / "rollouts")
    todo = EXPERIMENTS if args.experiment == "all" else (args.experiment,)
    id_p = _prompts(args.prompts, args.num_prompts, args.app_dir)
    errors = 0
    if "executability" in todo:
        df, info = _run_tasks("executability", ex.executability_tasks(id_p, args.seeds, args.frames), ctx, store, args, out)
        errors += len(info["errors"])
        _rollout_csv(df, out, "executability")
        t = ex.summarize_arms(df)
        _save(t[["arm", "rollouts", "Succ %", "E_mpjpe (mm)", "E_dof (deg)", "JV %", "SC %", "torque sat. %", "fallback episodes"]],
              out, "executability", f"Executability, ID prompts ({len(id_p)} prompts x {args.seeds} seeds x {args.frames} frames)")
    if "stage2" in todo:
        ood = _prompts(args.ood, args.num_prompts, args.app_dir)
        df, info = _run_tasks("stage2", ex.stage2_tasks(id_p, ood, args.seeds, args.frames), ctx, store, args, out)
        errors += len(info["errors"])
        _rollout_csv(df, out, "stage2")
        res = ex.stage2_analysis(df)
        res["windows"].to_csv(out / "stage2_windows.csv", index=False, float_format="%.4g")
        _save(res["quintiles"], out, "stage2_quintiles", "Window MPJPE per shared R quintile", png=False)
        if len(res["quintiles"]):
            from ..plots import plot_instability_quintiles

            plot_instability_quintiles(res["quintiles"], out / "stage2_quintiles.png",
                                       title=f"10-frame windows, +Guid.&Reflow, {args.frames}-frame rollouts")
        _save(res["auc"], out, "stage2_auc", "R and g-bar as fall predictors (AUC)")
        _save(res["tau"], out, "stage2_tau", "F1-optimal tau_stab per seed (window: fall within 1 s after it; rollout: max R vs fell)")
    if "gate" in todo:
        ood = _prompts(args.ood, args.num_prompts, args.app_dir)
        sem = _prompts(args.ood_semantic, args.num_prompts, args.app_dir)
        mixed = [o for pair in zip(ood, sem) for o in pair][: len(id_p)]
        df, info = _run_tasks("gate", ex.gate_tasks(id_p, mixed, args.seeds, args.frames), ctx, store, args, out)
        errors += len(info["errors"])
        _rollout_csv(df, out, "gate")
        t = ex.summarize_arms(df)
        _save(t[["arm", "rollouts", "falls", "Succ %", "E_mpjpe (mm)", "E_dof (deg)", "JV %", "SC %",
                 "rej. semantic", "rej. generator", "rej. instability", "rej. kinematic", "fallback episodes", "steps"]],
              out, "gate", "Gate on/off: sessions ID -> OOD -> ID")
    if "latency" in todo:
        lat = ex.run_latency(ctx, runs=args.runs)
        _save(lat, out, "latency", f"Latency per generation step ({args.runs} runs, 1 torch thread)")
    return 1 if errors else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="flowguard evaluate", description=__doc__.splitlines()[0])
    _arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
