"""Gate overhead per streaming step: bare generator vs the same generator behind the Gate.

Bare and gated steps are measured in the same run, alternating, on the same prompts and
seeds, for two set-ups interleaved step by step (so a busy machine slows both alike):

* ``1 thread, serial Stage 2``: torch on one thread, :class:`flowguard.InstabilityMonitor`
  (the probe evaluations run inside the generator's step, after its forward);
* ``2 threads, concurrent Stage 2``: :class:`flowguard.instability_async.ConcurrentInstabilityMonitor`
  (the probe chunks run on a worker thread while the generator decodes and the Gate runs
  Stage 3; the calling thread takes the chunks left at the end), one torch intra-op thread
  per Python thread (torch's setting is process-wide);
* ``serial2`` (optional): torch on two intra-op threads, serial Stage 2, for comparison.

Prints per set-up a markdown table of per-stage latency and the total added by the Gate
(median and p99, ms) and the ratio gated / bare (medians).

    python benchmarks/bench_gate.py [--generator reference|toy] [--steps 300] [--setups serial1,serial2,concurrent2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SETUPS = {
    # name: (torch intra-op threads, process-wide in torch 2.13; concurrent Stage 2?)
    "serial1": (1, False),
    "serial2": (2, False),
    "concurrent2": (1, True),  # two Python threads (caller + Stage 2 worker), one torch thread each
}
LABELS = {
    "serial1": "1 thread: torch 1 thread, serial Stage 2",
    "serial2": "2 threads, serial: torch 2 intra-op threads, serial Stage 2",
    "concurrent2": "2 threads, concurrent: caller + Stage 2 worker, torch 1 thread each",
}


def concurrent_like(monitor, parts: int):
    """A ConcurrentInstabilityMonitor with ``monitor``'s settings."""
    from flowguard.instability_async import ConcurrentInstabilityMonitor

    s = monitor.sensitivity
    return ConcurrentInstabilityMonitor(
        tau_stab=monitor.tau_stab, probe_time=monitor.probe_time, num_probes=monitor.num_probes, method=s.method,
        seed=s.seed, delta=s.delta, dtype=s.dtype, parts=parts,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generator", choices=("reference", "toy"), default="reference")
    parser.add_argument("--variant", default="reflow")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--setups", default="serial1,serial2,concurrent2",
                        help=f"comma-separated, from {', '.join(SETUPS)}")
    parser.add_argument("--parts", type=int, default=2, help="probe chunks of the concurrent monitor")
    args = parser.parse_args()
    names = [s.strip() for s in args.setups.split(",") if s.strip()]
    unknown = [s for s in names if s not in SETUPS]
    if unknown:
        parser.error(f"unknown set-up(s) {unknown}; choose from {list(SETUPS)}")

    import torch

    from flowguard.commands.demo import default_gate
    from flowguard.config import load_generator
    from flowguard.testing import ToyFlowGenerator

    runs = {}
    for name in names:
        threads, concurrent = SETUPS[name]
        torch.set_num_threads(threads)
        gate = default_gate()
        if concurrent:
            gate.instability = concurrent_like(gate.instability, args.parts)
        if args.generator == "reference":
            generator = load_generator({"factory": "examples.safeflow:load_pretrained",
                                        "kwargs": {"variant": args.variant, "num_threads": None}}, app_dir=ROOT)
            label = f"SafeFlow ({args.variant})"
        else:
            generator = ToyFlowGenerator(gate.kinematic.spec, embedding_dim=gate.encoder.dim)
            label = "ToyFlowGenerator"
        runs[name] = dict(threads=threads, gate=gate, generator=generator, guarded=gate.wrap(generator, seed=0),
                          bare=[], gated=[], stages={s: [] for s in ("semantic", "generator", "instability", "kinematic")})
    prompts = ["walk forward", "squat down", "dance with the arms", "stand still"]
    any_gate = next(iter(runs.values()))["gate"]
    embeddings = {p: any_gate.encoder.encode([p])[0] for p in prompts}

    for i in range(args.steps + 20):
        prompt = prompts[(i // 25) % len(prompts)]
        for name, run in runs.items():  # set-ups interleaved step by step
            torch.set_num_threads(run["threads"])
            generator, guarded = run["generator"], run["guarded"]
            history = guarded.state.history.tail(int(generator.history_frames))
            t0 = time.perf_counter()
            generator.sample(history, embeddings[prompt], seed=i)
            t1 = time.perf_counter()
            d = guarded.step(prompt)
            t2 = time.perf_counter()
            if i < 20:  # warm-up (first calls pick the Stage 2 method, fill caches)
                continue
            run["bare"].append((t1 - t0) * 1e3)
            run["gated"].append((t2 - t1) * 1e3)
            for s in run["stages"]:
                if s in d.stages and d.stages[s].status not in ("disabled", "skipped"):
                    run["stages"][s].append(d.stages[s].latency_ms)

    def row(text, xs, base=None):
        xs = np.asarray(xs)
        med, p99 = np.median(xs), np.percentile(xs, 99)
        ratio = f"{med / np.median(base):.2f}x" if base is not None else ""
        return f"| {text} | {med:.3f} | {p99:.3f} | {ratio} |"

    print(f"Gate overhead, {label}, {args.steps} steps per set-up, set-ups interleaved step by step\n")
    for name, run in runs.items():
        bare, gated = run["bare"], run["gated"]
        print(f"**{LABELS[name]}**\n")
        print("| component | median ms | p99 ms | ratio to bare |")
        print("|---|---|---|---|")
        print(row("bare generator step", bare))
        for s, xs in run["stages"].items():
            if xs:
                note = " (its own wall time, overlapping the rest)" if s == "instability" and SETUPS[name][1] else ""
                print(row(f"  stage: {s}{note}", xs))
        print(row("gated step (total)", gated, bare))
        print(row("added by the Gate", np.asarray(gated) - np.asarray(bare)))
        print()


if __name__ == "__main__":
    main()
