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
* ``off1`` (optional): Stage 2 switched off, the floor every Stage 2 schedule stands on.

Prints per set-up a markdown table of per-stage latency and the total added by the Gate
(median and p99, ms) and the ratio gated / bare (medians).

* ``process2``: :class:`flowguard.instability_process.ProcessInstabilityMonitor`, the probes in a
  worker process holding its own copy of the field (built from ``examples.safeflow:load_pretrained``),
  ``--process-parts`` chunks shared between the worker and the caller.
* ``lookahead2`` / ``lookahead_thread2``: ``process2`` / ``concurrent2`` with the session's
  ``lookahead`` (:class:`flowguard.session.GuardedGenerator`): while the worker finishes step t's
  probes, the caller already generates and screens step t + 1 (same prompt, from the history step t
  leaves; dropped if step t is rejected or the prompt changes). The decisions are those of the
  plain session (tests/test_gate_lookahead.py). Its steps are measured in blocks (``--block``
  consecutive bare steps, then as many gated ones), so the worker never gets a bare step's time
  for free, and the first bare and first gated step of each block are not recorded (transitions:
  the step begun at the end of a gated block has its probes computed during the next bare block);
  the prompt changes every 25 steps, and each change costs one step without overlap.
* ``lookahead3``: ``lookahead2`` with Stage 3 in a worker process as well
  (:class:`flowguard.kinematic_process.KinematicWorker`, ``[kinematic] worker = "process"``): the
  segment and its braking stop are screened there while the caller generates the next step.

    python benchmarks/bench_gate.py [--generator reference|toy] [--steps 300] [--setups serial1,serial2,concurrent2,process2]
    python benchmarks/bench_gate.py --setups off1,lookahead2 --steps 300 --block 10 --pin --repeat 8
    python benchmarks/bench_gate.py --estimate [--steps 200]

``--repeat N`` measures the set-ups N times in a row (the same workers, the next steps) and ends with
the median of the runs' medians and how many runs are at or under 1.30x.

``--estimate`` measures, on one thread and by thread CPU time (which a busy machine inflates far
less than wall time), the parts of a step: the generator up to its Stage 2 hook, the generator
after it, Stage 3, all 16 probes in one batch and one chunk of 8; and prints the critical path
of a gated step on two dedicated cores (a model, not a measurement: no contention for memory
bandwidth, no thread hand-off cost).
"""

from __future__ import annotations

import argparse
import os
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
    "process2": (1, "process"),  # the caller + a Stage 2 worker process, one torch thread each
    "lookahead2": (1, "process"),  # process2 + the session begins the next step while the probes finish
    "lookahead_thread2": (1, True),  # concurrent2 + lookahead
    "lookahead3": (1, "process"),  # lookahead2 + Stage 3 in a worker process too
    "off1": (1, None),  # Stage 2 switched off: the floor of any Stage 2 schedule (Stage 1, Stage 3, the session)
}
LOOKAHEAD = {"lookahead2", "lookahead_thread2", "lookahead3"}
SCREEN_WORKER = {"lookahead3"}
LABELS = {
    "serial1": "1 thread: torch 1 thread, serial Stage 2",
    "serial2": "2 threads, serial: torch 2 intra-op threads, serial Stage 2",
    "concurrent2": "2 threads, concurrent: caller + Stage 2 worker, torch 1 thread each",
    "process2": "2 processes: caller + Stage 2 worker process (work sharing), torch 1 thread each",
    "lookahead2": "2 processes + lookahead: the next step's generation runs while the worker finishes this step's probes",
    "lookahead_thread2": "2 threads + lookahead: concurrent2 with the next step begun while the probes finish",
    "lookahead3": "2 processes + lookahead + Stage 3 in a worker process: the caller only generates",
    "off1": "Stage 2 off (1 thread): what Stage 1, Stage 3 and the session cost alone",
}


def monitor_like(monitor, *, concurrent, parts: int, method=None, field=None, num_probes=None):
    """A Stage 2 monitor with ``monitor``'s settings: concurrent, in a process or serial, optionally another method."""
    from flowguard.instability import InstabilityMonitor
    from flowguard.instability_async import ConcurrentInstabilityMonitor
    from flowguard.instability_process import ProcessInstabilityMonitor

    s = monitor.sensitivity
    kwargs = dict(tau_stab=monitor.tau_stab, probe_time=monitor.probe_time,
                  num_probes=num_probes or monitor.num_probes, method=method or s.method, seed=s.seed, delta=s.delta,
                  dtype=s.dtype)
    if concurrent == "process":
        kwargs.pop("dtype")
        return ProcessInstabilityMonitor(field, parts=parts, **kwargs)
    if concurrent:
        return ConcurrentInstabilityMonitor(parts=parts, **kwargs)
    return InstabilityMonitor(**kwargs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generator", choices=("reference", "toy"), default="reference")
    parser.add_argument("--variant", default="reflow")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--setups", default="serial1,serial2,concurrent2",
                        help=f"comma-separated, from {', '.join(SETUPS)}")
    parser.add_argument("--parts", type=int, default=1,
                        help="probe chunks of the concurrent monitor (1 suits a generator that probes before its forward)")
    parser.add_argument("--process-parts", type=int, default=1,
                        help="probe chunks of the process monitor (the worker claims from the first, the caller "
                             "takes the rest when the generator returns)")
    parser.add_argument("--num-probes", type=int, default=None,
                        help="M, probes per reading (default: the configured 16, the paper's setting)")
    parser.add_argument("--switch-interval", type=float, default=None,
                        help="sys.setswitchinterval for the run, s (Python's default 0.005; the threads of the "
                             "concurrent set-up hand the GIL back and forth at every torch op)")
    parser.add_argument("--method", default=None,
                        help="force Stage 2's method (e.g. forward-diff: half the evaluations, less accurate); "
                             "default: the configured one (auto)")
    parser.add_argument("--estimate", action="store_true", help="critical-path model from thread CPU times (see above)")
    parser.add_argument("--pin", action="store_true",
                        help="pin this process to CPU 0 and each Stage 2 worker process to CPU 1 (Linux)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="measure the set-ups this many times in a row (same workers, new steps and seeds) "
                             "and end with the median of the runs' per-block medians: one run's median moves with "
                             "the host's load, a claim about the ratio should rest on several")
    parser.add_argument("--block", type=int, default=1,
                        help="consecutive bare steps, then as many gated ones, per set-up (1: alternate step by "
                             "step); at least 10 when a lookahead set-up runs")
    args = parser.parse_args()
    if args.estimate:
        estimate(args)
        return
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    names = [s.strip() for s in args.setups.split(",") if s.strip()]
    unknown = [s for s in names if s not in SETUPS]
    if unknown:
        parser.error(f"unknown set-up(s) {unknown}; choose from {list(SETUPS)}")

    import torch

    if args.pin:
        os.sched_setaffinity(0, {0})
    from flowguard.commands.demo import default_gate
    from flowguard.config import load_generator
    from flowguard.instability_process import VelocityFieldSpec
    from flowguard.testing import ToyFlowGenerator

    runs = {}
    for name in names:
        threads, concurrent = SETUPS[name]
        torch.set_num_threads(threads)
        gate = default_gate(app_dir=ROOT)
        if concurrent is None:
            gate.instability = None
        elif concurrent or args.method or args.num_probes:
            field = VelocityFieldSpec("examples.safeflow:load_pretrained", {"variant": args.variant, "num_threads": 1},
                                      app_dir=str(ROOT))
            if args.generator == "toy":
                field = VelocityFieldSpec("flowguard.testing:ToyFlowGenerator", {"embedding_dim": gate.encoder.dim})
            parts = args.process_parts if concurrent == "process" else args.parts
            gate.instability = monitor_like(gate.instability, concurrent=concurrent, parts=parts,
                                            method=args.method, field=field, num_probes=args.num_probes)
        if args.generator == "reference":
            generator = load_generator({"factory": "examples.safeflow:load_pretrained",
                                        "kwargs": {"variant": args.variant, "num_threads": None}}, app_dir=ROOT)
            label = f"SafeFlow ({args.variant})"
        else:
            generator = ToyFlowGenerator(gate.kinematic.spec, embedding_dim=gate.encoder.dim)
            label = "ToyFlowGenerator"
        if name in SCREEN_WORKER:
            from flowguard.kinematic_process import KinematicWorker, ScreenSpec

            k = gate.kinematic
            gate.kinematic_worker = KinematicWorker(ScreenSpec(checks=k.checks, collision=k.collision, margin=k.margin))
        guarded = gate.wrap(generator, seed=0, lookahead=name in LOOKAHEAD)
        if guarded.screen_worker is not None:
            guarded.screen_worker.wait_ready()
            if args.pin:
                os.sched_setaffinity(guarded.screen_worker.pid, {1})
        if concurrent == "process":
            guarded.monitor.start()  # wait until the worker has built its field
            if args.pin:
                os.sched_setaffinity(guarded.monitor.worker_pid, {1})
        waits: list = []
        if guarded.monitor is not None:
            guarded.monitor.end_step = _timed(guarded.monitor.end_step, waits)
        runs[name] = dict(name=name, threads=threads, gate=gate, generator=generator, guarded=guarded, waits=waits,
                          cpu_bare=[], cpu_gated=[], block_ratios=[],
                          bare=[], gated=[], stages={s: [] for s in ("semantic", "generator", "instability", "kinematic")})
    prompts = ["walk forward", "squat down", "dance with the arms", "stand still"]
    any_gate = next(iter(runs.values()))["gate"]
    embeddings = {p: any_gate.encoder.encode([p])[0] for p in prompts}

    def measure_block(run, steps, record: bool) -> None:
        """``len(steps)`` bare steps, then the same number of gated ones (one each when block = 1)."""
        generator, guarded = run["generator"], run["guarded"]
        bare, cpu_bare = [], []
        for i in steps:
            prompt = prompts[(i // 25) % len(prompts)]
            history = guarded.state.history.tail(int(generator.history_frames))
            c0, t0 = time.process_time(), time.perf_counter()
            generator.sample(history, embeddings[prompt], seed=i)
            bare.append((time.perf_counter() - t0) * 1e3)
            cpu_bare.append((time.process_time() - c0) * 1e3)
        # A lookahead session leaves a begun step at the end of its block: the worker computes its
        # probes during the next bare block's first step (slowing it) and the next gated block's first
        # step finds them done. Both first steps of a block are transitions: not recorded.
        first = 1 if run["name"] in LOOKAHEAD and len(steps) > 2 else 0
        recorded = 0
        for k, i in enumerate(steps):
            prompt = prompts[(i // 25) % len(prompts)]
            c1, t1 = time.process_time(), time.perf_counter()
            d = guarded.step(prompt)
            c2, t2 = time.process_time(), time.perf_counter()
            if not record or k < first:
                continue
            recorded += 1
            run["bare"].append(bare[k])
            run["cpu_bare"].append(cpu_bare[k])
            run["cpu_gated"].append((c2 - c1) * 1e3)
            run["gated"].append((t2 - t1) * 1e3)
            for s in run["stages"]:
                if s in d.stages and d.stages[s].status not in ("disabled", "skipped"):
                    run["stages"][s].append(d.stages[s].latency_ms)
        if record and recorded > 1:  # a paired ratio per block: slow drifts of the host cancel
            run["block_ratios"].append(float(np.median(run["gated"][-recorded:]) / np.median(bare[first:])))

    warm = 20  # first calls pick the Stage 2 method, fill caches
    # The lookahead set-ups carry work from one gated step into the next: never measure them
    # alternating with bare steps (the worker would get a bare step's time for free).
    block = max(args.block, 10) if set(runs) & LOOKAHEAD else args.block
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")
    run_medians: dict = {name: [] for name in runs}
    for rep in range(args.repeat):
        if rep:  # a new run: the same workers, the next steps (prompts and seeds go on)
            for run in runs.values():
                for key in ("bare", "gated", "cpu_bare", "cpu_gated", "block_ratios", "waits"):
                    run[key].clear()
                for xs in run["stages"].values():
                    xs.clear()
        offset = rep * (args.steps + warm)
        measure = list(range(offset, offset + args.steps + warm))
        for start in range(0, len(measure), block):
            steps = measure[start:start + block]
            for run in runs.values():  # set-ups interleaved block by block
                torch.set_num_threads(run["threads"])
                early = [i for i in steps if i - offset < warm] if rep == 0 else []
                if early:
                    measure_block(run, early, False)
                    run["waits"].clear()
                if len(early) < len(steps):
                    measure_block(run, steps[len(early):], True)
        for name, run in runs.items():
            if run["block_ratios"]:
                run_medians[name].append(float(np.median(run["block_ratios"])))

    def row(text, xs, base=None):
        xs = np.asarray(xs)
        med, p99 = np.median(xs), np.percentile(xs, 99)
        ratio = f"{med / np.median(base):.2f}x" if base is not None else ""
        return f"| {text} | {med:.3f} | {p99:.3f} | {ratio} |"

    order = "step by step" if block == 1 else f"in blocks of {block} bare then {block} gated steps"
    print(f"Gate overhead, {label}, {args.steps} steps per set-up, set-ups interleaved {order}; "
          f"Stage 2 method {args.method or 'as configured'}, M = {args.num_probes or 'as configured'}, "
          f"{args.parts} chunk(s) when concurrent, {args.process_parts} in a process, "
          f"GIL switch interval {sys.getswitchinterval() * 1e3:.2f} ms\n")
    for name, run in runs.items():
        bare, gated = run["bare"], run["gated"]
        print(f"**{LABELS[name]}**\n")
        print("| component | median ms | p99 ms | ratio to bare |")
        print("|---|---|---|---|")
        print(row("bare generator step", bare))
        for s, xs in run["stages"].items():
            if xs:
                note = " (its own wall time, overlapping the rest)" if s == "instability" and SETUPS[name][1] else ""
                if s == "instability" and SETUPS[name][1] == "process":
                    note = " (from the probe to the reading, overlapping the rest)"
                print(row(f"  stage: {s}{note}", xs))
        if run["waits"]:
            print(row("  Stage 2 on the critical path: closing the probe (waiting for the reading)", run["waits"]))
        print(row("gated step (total)", gated, bare))
        if run["block_ratios"]:
            from flowguard.metrics import bootstrap_interval

            br = np.asarray(run["block_ratios"])
            lo, hi = np.percentile(br, [25, 75])
            ci = bootstrap_interval(np.median, br, n_resamples=2000)  # blocks resampled: is <= 1.3x shown?
            print(f"| gated / bare per block of {block} (median of {len(br)} blocks, IQR {lo:.2f}-{hi:.2f}, "
                  f"95 % bootstrap CI of the median {ci[0]:.2f}-{ci[1]:.2f}) | | | {np.median(br):.2f}x |")
        print(row("added by the Gate", np.asarray(gated) - np.asarray(bare)))
        # CPU time of this process (all its threads; a Stage 2 worker *process* is not in it): what
        # the generator's core spends per step, whatever the machine's load does to wall time
        print(row("this process's CPU per bare step", run["cpu_bare"]))
        print(row("this process's CPU per gated step", run["cpu_gated"], run["cpu_bare"]))
        if name in LOOKAHEAD:
            g = run["guarded"]
            print(f"\nlookahead: {g.lookahead_hits} steps begun during the step before, {g.lookahead_misses} dropped")
        if run["guarded"].screen_worker is not None:
            w = run["guarded"].screen_worker
            print(f"\nStage 3 verdicts from the worker process: {w.screened_there}; "
                  f"worker {'dead: ' + w.dead if w.dead else 'alive'}")
        chunks = getattr(run["guarded"].monitor, "chunks", None)
        if chunks:
            print(f"\nprobe chunks evaluated by the worker process: {chunks['worker']}, by the caller "
                  f"(the worker had not claimed them yet, or was busy): {chunks['here']}")
        print()
    if args.repeat > 1:
        print(f"**{args.repeat} runs** (the tables above: the last run). Per run, the median per-block gated / bare "
              "ratio:\n")
        print("| set-up | runs | median of the runs | range | runs at or under 1.30x |")
        print("|---|---|---|---|---|")
        for name, meds in run_medians.items():
            if meds:
                m = np.asarray(meds)
                print(f"| {name} | {', '.join(f'{x:.2f}' for x in m)} | {np.median(m):.2f}x | "
                      f"{m.min():.2f}-{m.max():.2f}x | {int((m <= 1.30 + 1e-12).sum())} of {len(m)} |")
        print()
    for run in runs.values():
        for part in (run["guarded"].monitor, run["guarded"].screen_worker):
            close = getattr(part, "close", None)
            if close is not None:
                close()


def _timed(fn, out: list):
    """``fn`` recording its wall time per call (ms) into ``out``."""
    def timed(*a, **kw):
        t0 = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            out.append((time.perf_counter() - t0) * 1e3)
    return timed


def estimate(args) -> None:
    """Critical path of a gated step on two dedicated cores, from one-thread CPU times."""
    import torch

    torch.set_num_threads(1)
    from flowguard.commands.demo import default_gate
    from flowguard.config import load_generator
    from flowguard.instability import DirectionalSensitivity

    gate = default_gate(app_dir=ROOT)
    generator = load_generator({"factory": "examples.safeflow:load_pretrained", "kwargs": {"variant": args.variant}},
                               app_dir=ROOT)
    guarded = gate.wrap(generator, seed=0)  # warm-up resolves Stage 2's method
    monitor = getattr(guarded, "monitor", None) or gate.instability
    calibration = monitor.sensitivity.calibration_
    method = calibration.method if calibration is not None else monitor.sensitivity.method
    full = DirectionalSensitivity(None, 16, method, seed=0)
    half = DirectionalSensitivity(None, 8, method, seed=1)
    emb = gate.encoder.encode(["walk forward"])[0]
    from flowguard import arraywire

    rows = {k: [] for k in ("pre", "post", "stage3", "probe16", "probe8", "message")}
    seen = {}

    def hook(fn, z, u, cond, v=None):
        seen.update(t=time.thread_time(), fn=fn, z=z, u=u, cond=cond, v=v)

    for i in range(args.steps + 10):
        history = guarded.state.history.tail(int(generator.history_frames))
        t0 = time.thread_time()
        seg = generator.sample(history, emb, probe=hook, seed=i)
        t1 = time.thread_time()
        gate.kinematic.check(seg.joint_pos, 0.02, prev=history.joint_pos[-2:], root_pos=seg.root_pos,
                             root_quat_wxyz=seg.root_quat_wxyz)
        t2 = time.thread_time()
        full._evaluate(seen["fn"], seen["z"], seen["u"], seen["cond"], None, seen["v"])
        t3 = time.thread_time()
        half._evaluate(seen["fn"], seen["z"], seen["u"], seen["cond"], None, seen["v"])
        t4 = time.thread_time()
        # what the process monitor adds to the generator's thread at the hook: encoding the step's inputs
        arraywire.decode(arraywire.encode({"kind": "probe"}, {"z": seen["z"], "u": seen["u"], "cond": seen["cond"],
                                                              "probes": [np.zeros((16, 64))]}))
        t5 = time.thread_time()
        if i >= 10:
            for k, x in zip(rows, (seen["t"] - t0, t1 - seen["t"], t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                rows[k].append(x * 1e3)
    m = {k: float(np.median(v)) for k, v in rows.items()}
    bare = m["pre"] + m["post"]
    serial = bare + m["probe16"] + m["stage3"]
    print(f"CPU-time parts of a step (median of {args.steps}, ms, one thread; pre = the generator up to its "
          f"Stage 2 hook, post = after it): "
          + ", ".join(f"{k} {v:.3f}" for k, v in m.items()))
    print("| model (two dedicated cores) | ms | ratio to bare |\n|---|---|---|")
    print(f"| bare step (pre + post) | {bare:.3f} | |")
    print(f"| gated, serial Stage 2 (+ probe16 + stage3) | {serial:.3f} | {serial / bare:.2f}x |")
    for parts, chunk in ((1, m["probe16"]), (2, m["probe8"])):
        total = concurrent_critical_path(m["pre"], m["post"], m["stage3"], chunk, parts)
        print(f"| gated, concurrent, {parts} chunk(s) of {16 // parts} probes | {total:.3f} | {total / bare:.2f}x |")
    # process monitor, 1 chunk: the inputs are encoded at the hook (on the generator's thread), the
    # worker decodes them, runs the probes and the reading comes back (its decode ~ a third of the message)
    total = concurrent_critical_path(m["pre"] + m["message"], m["post"], m["stage3"], m["probe16"] + m["message"], 1)
    print(f"| gated, worker process, 1 chunk of 16 probes (+ messages) | {total:.3f} | {total / bare:.2f}x |")
    total = concurrent_critical_path(m["pre"] + m["message"], m["post"], m["stage3"], m["probe8"] + m["message"], 1)
    print(f"| gated, worker process, M = 8 instead of 16 (not the paper's setting) | {total:.3f} | {total / bare:.2f}x |")
    # lookahead, steady state (the prompt holds, steps accepted): while the worker runs step t's
    # probes, the caller generates and screens step t + 1, so a step costs the longer of the two
    total = max(m["pre"] + m["message"] + m["post"] + m["stage3"], m["probe16"] + 2 * m["message"])
    print(f"| gated, worker process + lookahead (steady state: the caller's step or the worker's probes, "
          f"the longer) | {total:.3f} | {total / bare:.2f}x |")


def concurrent_critical_path(pre: float, post: float, stage3: float, chunk: float, parts: int) -> float:
    """Step time of ConcurrentInstabilityMonitor's schedule on two dedicated cores, ms.

    At the hook (``pre`` into the step) the worker starts the chunks one after another; the
    generator thread finishes its step (``post``) and Stage 3, then takes every chunk not yet
    started (work sharing) and waits for the rest.
    """
    worker_free, main_free = pre, pre + post + stage3
    for _ in range(parts):
        if worker_free <= main_free:
            worker_free += chunk  # the worker got to this chunk first
        else:
            main_free += chunk
    return max(worker_free, main_free)

if __name__ == "__main__":
    main()
