"""A/B of the closed loop's GIL switch interval: `flowguard demo --sim` (virtual time) twice a side.

Each run patches ``ControlLoop``'s default ``gil_switch_interval_s`` (None = Python's 5 ms, or the
0.5 ms of ``flowguard.defaults.SIM_GIL_SWITCH_INTERVAL_S``) in a fresh process and prints the control
tick's compute time, the margin to 20 ms and the deadline misses from its ``sim.json``.

    MUJOCO_GL=egl python benchmarks/bench_sim_gil.py [--out /tmp/bench_sim_gil] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUN = """
import sys
import flowguard.sim.loop as loop
loop.ControlLoop.__init__.__kwdefaults__["gil_switch_interval_s"] = {value}
from flowguard.cli import main
sys.exit(main(["demo", "--sim", "--app-dir", {root!r}, "--out", {out!r}]))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="/tmp/bench_sim_gil")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    print("| switch interval | run | tick p50 ms | tick p90 ms | tick p99 ms | ticks over 20 ms | deadline misses |")
    print("|---|---|---|---|---|---|---|")
    for r in range(args.repeats):
        for name, value in (("5 ms (Python)", "None"), ("0.5 ms (flowguard)", "0.0005")):
            out = Path(args.out) / f"{value}_{r}"
            subprocess.run([sys.executable, "-c", RUN.format(value=value, root=str(ROOT), out=str(out))],
                           capture_output=True, check=True, cwd=ROOT)
            sim = json.loads((out / "sim.json").read_text())
            tick, margin = sim["control_tick_ms"], sim["margin_ms"]
            print(f"| {name} | {r} | {tick['p50']:.1f} | {tick['p90']:.1f} | {tick['p99']:.1f} | "
                  f"{margin['ticks_over_budget']} | {sim['deadline_misses']} |")


if __name__ == "__main__":
    main()
