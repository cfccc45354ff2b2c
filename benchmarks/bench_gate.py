"""Gate overhead per streaming step: bare generator vs the same generator behind the Gate.

Both are measured in the same run, alternating, on the same prompts and seeds.
Prints a markdown table of per-stage latency and the total added by the Gate
(median and p99, ms) and the ratio gated / bare.

    python benchmarks/bench_gate.py [--generator reference|toy] [--steps 300]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generator", choices=("reference", "toy"), default="reference")
    parser.add_argument("--variant", default="reflow")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from flowguard.commands.demo import default_gate
    from flowguard.config import load_generator
    from flowguard.testing import ToyFlowGenerator

    gate = default_gate(app_dir=ROOT)
    if args.generator == "reference":
        generator = load_generator({"factory": "examples.safeflow:load_pretrained", "kwargs": {"variant": args.variant}}, app_dir=ROOT)
        name = f"SafeFlow ({args.variant})"
    else:
        generator = ToyFlowGenerator(gate.kinematic.spec, embedding_dim=gate.encoder.dim)
        name = "ToyFlowGenerator"
    guarded = gate.wrap(generator, seed=0)
    prompts = ["walk forward", "squat down", "dance with the arms", "stand still"]
    embeddings = {p: gate.encoder.encode([p])[0] for p in prompts}

    bare, gated, stages = [], [], {s: [] for s in ("semantic", "generator", "instability", "kinematic")}
    for i in range(args.steps + 20):
        prompt = prompts[(i // 25) % len(prompts)]
        history = guarded.state.history.tail(int(generator.history_frames))
        t0 = time.perf_counter()
        generator.sample(history, embeddings[prompt], seed=i)
        t1 = time.perf_counter()
        d = guarded.step(prompt)
        t2 = time.perf_counter()
        if i < 20:  # warm-up (first calls pick the Stage 2 method, fill caches)
            continue
        bare.append((t1 - t0) * 1e3)
        gated.append((t2 - t1) * 1e3)
        for s in stages:
            if s in d.stages and d.stages[s].status not in ("disabled", "skipped"):
                stages[s].append(d.stages[s].latency_ms)

    def row(label, xs, base=None):
        xs = np.asarray(xs)
        med, p99 = np.median(xs), np.percentile(xs, 99)
        ratio = f"{med / np.median(base):.2f}x" if base is not None else ""
        return f"| {label} | {med:.3f} | {p99:.3f} | {ratio} |"

    added = np.asarray(gated) - np.asarray(bare)
    print(f"Gate overhead, {name}, {args.steps} steps, torch threads {args.threads}\n")
    print("| component | median ms | p99 ms | ratio to bare |")
    print("|---|---|---|---|")
    print(row("bare generator step", bare))
    for s, xs in stages.items():
        if xs:
            print(row(f"  stage: {s}", xs))
    print(row("gated step (total)", gated, bare))
    print(row("added by the Gate", added))


if __name__ == "__main__":
    main()
