"""``flowguard evaluate {executability,stage2,gate,latency,all}``: closed-loop experiments on any generator.

Rollouts (prompt schedule x arm x seed; an arm is a generator configuration, gated or
not) are generated, tracked in closed loop and scored; each finished rollout is a
Parquet file under ``--data`` (default ``OUT/rollouts``), so ``--resume`` continues an
interrupted run and rollouts shared by two experiments run once. Tables go to ``OUT``
as CSV and PNG, with 95 % intervals (Wilson on rates, bootstrap on AUCs and tau*).

The arms come from ``--arms FILE`` (default ``APP_DIR/examples/arms.toml`` when it
exists), or from one ``--generator module:callable`` (two arms: ``model`` and
``model + Gate``). ``flowguard evaluate stage2`` fits ``tau_stab`` for your model:
see ``docs/evaluation.md``. Any errored rollout makes the command exit 1, its error shown.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

EXPERIMENTS = ("executability", "stage2", "gate", "latency")
DEFAULT_PLAN = Path("examples") / "arms.toml"
DEFAULT_GATE = Path("examples") / "gate.toml"


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="closed-loop experiments: executability, Stage 2 (fit tau_stab), Gate on/off, latency")
    _arguments(p)
    p.set_defaults(func=run)


def _arguments(p) -> None:
    p.add_argument("experiment", choices=(*EXPERIMENTS, "all"))
    p.add_argument("--arms", default=None,
                   help="evaluation plan TOML: arms, tracker, Gate, robot (default: APP_DIR/examples/arms.toml "
                        "unless --generator is given)")
    p.add_argument("--generator", default=None,
                   help="generator factory 'module:callable' (arms 'model' and 'model + Gate'; overrides --arms)")
    p.add_argument("--generator-kwargs", default="{}", help="JSON object of keyword arguments for --generator")
    p.add_argument("--tracker", default=None,
                   help="tracker factory 'module:callable' building a flowguard.eval.tracker.Tracker (overrides the plan's)")
    p.add_argument("--tracker-kwargs", default="{}", help="JSON object of keyword arguments for --tracker")
    p.add_argument("--gate-config", default=None,
                   help="Gate TOML (or module:callable) of the gated arms (default: the plan's, else APP_DIR/examples/gate.toml)")
    p.add_argument("--robot", default=None, help="robot name of flowguard.robots (default: the plan's, else g1)")
    p.add_argument("--encoder", default=None, help="text encoder name or module:callable (default: the plan's, else minilm)")
    p.add_argument("--prompts", default="calibration/id_val_prompts.txt", help="in-distribution prompt file")
    p.add_argument("--ood", default="calibration/ood_extreme_dynamics.txt", help="extreme-dynamics OOD prompt file")
    p.add_argument("--ood-semantic", default="calibration/ood_unseen_verbs.txt",
                   help="semantic OOD prompts, mixed into the Gate sessions with --ood")
    p.add_argument("--num-prompts", type=int, default=6, help="prompts per set, spread over the file")
    p.add_argument("--seeds", type=int, default=2, help="base seeds per prompt")
    p.add_argument("--first-seed", type=int, default=0,
                   help="the first base seed (seeds FIRST .. FIRST + SEEDS - 1): read a generator tuned at seeds 0-9 at "
                        "others, e.g. 100")
    p.add_argument("--frames", type=int, default=300, help="reference frames per rollout")
    p.add_argument("--runs", type=int, default=100, help="latency: runs per component")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples of the AUC and tau* intervals")
    p.add_argument("--out", default="evaluation", help="directory of the CSV/PNG tables")
    p.add_argument("--data", default=None, help="rollout store directory (default OUT/rollouts)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--executor", default="auto", choices=("auto", "ray", "process", "serial"))
    p.add_argument("--address", default=None, help="an existing Ray cluster (ray.init(address=...))")
    p.add_argument("--resume", action="store_true", help="skip rollouts already in the store")
    p.add_argument("--app-dir", default=".",
                   help="directory the import strings and relative files resolve from (default: the working directory)")
    p.add_argument("--no-progress", action="store_true")


def _kwargs(text: str, flag: str) -> dict:
    from ..errors import ConfigError

    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{flag} must be a JSON object, e.g. '{{\"steps\": 4}}'; got {text!r} ({exc})") from exc
    if not isinstance(value, dict):
        raise ConfigError(f"{flag} must be a JSON object; got {text!r}")
    return value


def _in_app(path: str | Path, app_dir: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() else Path(app_dir) / p


def build_plan(args):
    """The :class:`~flowguard.eval.plan.Plan` the arguments describe (see the module docstring)."""
    from dataclasses import replace

    from ..errors import ConfigError
    from ..eval.components import Component
    from ..eval.plan import load_plan, single_generator_plan

    tracker = Component.of(args.tracker, _kwargs(args.tracker_kwargs, "--tracker-kwargs")) if args.tracker else None
    if args.generator:
        gen = Component.of(args.generator, _kwargs(args.generator_kwargs, "--generator-kwargs"))
        plan = single_generator_plan(gen, tracker=tracker)
        if args.arms:
            print("note: --generator given: --arms is ignored", file=sys.stderr)
    else:
        path = _in_app(args.arms or DEFAULT_PLAN, args.app_dir)
        if not args.arms and not path.is_file():
            raise ConfigError(f"no --generator and no {path}: pass --generator module:callable "
                              "(e.g. flowguard.testing:ToyFlowGenerator) or --arms FILE")
        plan = load_plan(path)
        if tracker is not None:
            plan = replace(plan, tracker=tracker)
    gate = args.gate_config or plan.gate
    if gate is None and _in_app(DEFAULT_GATE, args.app_dir).is_file():
        gate = str(DEFAULT_GATE)
    if gate and (gate.endswith(".toml") or ":" not in gate):
        gate = str(_in_app(gate, args.app_dir).resolve())
    return replace(plan, gate=gate, robot=args.robot or plan.robot, encoder=args.encoder or plan.encoder)


def _prompts(path: str, n: int, app_dir: str) -> list:
    from ..encoders import read_prompt_file
    from ..eval.tasks import pick_prompts

    return pick_prompts(read_prompt_file(_in_app(path, app_dir)), n)


def md_table(df, digits: int = 4) -> str:
    """A DataFrame as a GitHub markdown table (no tabulate dependency), floats to ``digits`` significant digits."""
    def fmt(v):
        if isinstance(v, float):
            return "nan" if v != v else f"{v:.{digits}g}"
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


def _report_errors(name: str, errors: list) -> None:
    """Every distinct error once, with how many rollouts it ended."""
    if not errors:
        return
    counts = Counter(e.partition(": ")[2] for e in errors)
    print(f"{name}: {len(errors)} rollouts errored:", file=sys.stderr)
    for msg, k in counts.most_common(10):
        print(f"  {k} x {msg}", file=sys.stderr)


def _run_tasks(name, tasks, ctx, store, args, out):
    from ..eval.runner import execute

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
    _report_errors(name, info["errors"])
    df = store.read([t.task_id for t in tasks])
    # Rows are keyed by content; label them with this experiment's arm names.
    arms = {t.task_id: t.arm for t in tasks}
    if len(df):
        df["arm"] = df["task_id"].map(arms)
    return df, info


def run(args) -> int:
    from ..eval import analysis
    from ..eval import tasks as tk
    from ..eval.context import RunContext
    from ..eval.store import RolloutStore

    tk.seed_range(args.seeds, args.first_seed)  # bad seeds fail before anything loads
    plan = build_plan(args)
    ctx = RunContext.from_plan(plan, app_dir=str(Path(args.app_dir).resolve()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = EXPERIMENTS if args.experiment == "all" else (args.experiment,)
    store = RolloutStore(args.data or out / "rollouts") if set(todo) - {"latency"} else None
    id_p = _prompts(args.prompts, args.num_prompts, args.app_dir)
    errors = 0
    cols = ["arm", "rollouts", "Succ %", "Succ 95% CI", "falls", "Fall 95% CI (%)", "E_mpjpe (mm)", "E_dof (deg)",
            "JV %", "SC %"]
    if "executability" in todo:
        df, info = _run_tasks("executability", tk.executability_tasks(plan.arms_of("executability"), id_p, args.seeds,
                                                                      args.frames, first_seed=args.first_seed), ctx, store, args, out)
        errors += len(info["errors"])
        _rollout_csv(df, out, "executability")
        t = analysis.summarize_arms(df)
        _save(t.reindex(columns=[*cols, "torque sat. %", "fallback episodes"]), out, "executability",
              f"Executability, ID prompts ({len(id_p)} prompts x {args.seeds} seeds x {args.frames} frames)")
    if "stage2" in todo:
        (arm,) = plan.arms_of("stage2")
        ood = _prompts(args.ood, args.num_prompts, args.app_dir)
        df, info = _run_tasks("stage2", tk.stage2_tasks(arm, id_p, ood, args.seeds, args.frames,
                                                        first_seed=args.first_seed), ctx, store, args, out)
        errors += len(info["errors"])
        _rollout_csv(df, out, "stage2")
        res = analysis.stage2_analysis(df, n_resamples=args.bootstrap)
        res["windows"].to_csv(out / "stage2_windows.csv", index=False, float_format="%.4g")
        _save(res["quintiles"], out, "stage2_quintiles", "Window MPJPE per shared R quintile", png=False)
        if len(res["quintiles"]):
            from ..plots import plot_instability_quintiles

            plot_instability_quintiles(res["quintiles"], out / "stage2_quintiles.png",
                                       title=f"10-frame windows, {arm.name}, {args.frames}-frame rollouts")
        _save(res["auc"], out, "stage2_auc", "R and g-bar as fall predictors (AUC, 95% bootstrap CI over rollouts)")
        _save(res["tau"], out, "stage2_tau", "F1-optimal tau_stab (window: fall within 1 s after it; "
                                             "rollout: max R vs fell; 95% bootstrap CI over rollouts)")
        _print_tau_advice(res["tau"])
    if "gate" in todo:
        ungated, gated = plan.arms_of("gate")
        ood = _prompts(args.ood, args.num_prompts, args.app_dir)
        sem = _prompts(args.ood_semantic, args.num_prompts, args.app_dir)
        mixed = [o for pair in zip(ood, sem) for o in pair][: len(id_p)]
        df, info = _run_tasks("gate", tk.gate_tasks(ungated, gated, id_p, mixed, args.seeds, args.frames,
                                                    first_seed=args.first_seed), ctx, store,
                              args, out)
        errors += len(info["errors"])
        _rollout_csv(df, out, "gate")
        t = analysis.summarize_arms(df)
        _save(t.reindex(columns=[*cols, "rej. semantic", "rej. generator", "rej. instability", "rej. kinematic",
                                 "fallback episodes", "steps"]),
              out, "gate", "Gate on/off: sessions ID -> OOD -> ID")
    if "latency" in todo:
        from ..eval.latency import run_latency

        lat = run_latency(plan.arms_of("latency"), ctx, runs=args.runs)
        _save(lat, out, "latency", f"Latency per generation step ({args.runs} runs)")
    if errors:
        print(f"flowguard evaluate: {errors} rollouts errored (see above); their rows are in the store "
              f"and are redone with --resume", file=sys.stderr)
    return 1 if errors else 0


def _print_tau_advice(tau) -> None:
    """One line: the pooled window tau* and its interval, what goes into [instability] tau_stab."""
    if not len(tau):
        return
    row = tau[(tau["unit"] == "window") & (tau["seed"] == "pooled")]
    if len(row) and row["tau_star"].notna().all():
        r = row.iloc[0]
        print(f"\ntau_stab for this model: {r['tau_star']:.4g} (95% CI {r['tau* 95% CI']}, {int(r['positives'])} "
              f"fall-preceding windows of {int(r['n'])}); set [instability] tau_stab in your Gate TOML")
    else:
        print("\ntau_stab: not identifiable here (no fall, or only falls): evaluate more or harder prompts")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="flowguard evaluate", description=__doc__.splitlines()[0])
    _arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
