"""``flowguard demo``: a scripted, gated streaming session on embedded defaults.

The reference SafeFlow generator of ``examples/`` (shipped checkpoint) runs
behind the full Gate; one line is printed per step, and the decision log and a
PNG timeline are written to ``--out``. Without the examples checkout (or with
``--toy``) the self-contained :class:`flowguard.testing.ToyFlowGenerator` runs
instead, so the command always works.
"""

from __future__ import annotations

import sys
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]

DEFAULT_SCRIPT = (
    (0.0, "walk forward"),
    (3.0, "squat down"),
    (6.0, "double backflip"),
    (8.0, "crochet a sweater"),
    (10.0, "dance with the arms"),
    (12.0, "stand still"),
)
DEFAULT_SECONDS = 14.0

REFERENCE_CONFIG = PROJECT_ROOT / "examples" / "gate.toml"
"""The Gate around the reference model (its tau_stab is fitted to that model)."""

# Used when the examples/ checkout is absent: the toy model runs behind the paper's settings
# (every value not given here is a default of flowguard.defaults).
DEFAULT_CONFIG = {
    "semantic": {"calibration": "calibration/stage1_minilm.npz"},
    "generator": {"factory": "examples.safeflow:load_pretrained", "kwargs": {"variant": "reflow"}},
}


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run a scripted gated streaming session on the reference model")
    p.add_argument("--out", default="flowguard-demo", help="output directory (decisions.jsonl, timeline.png)")
    p.add_argument("--config", default=None,
                   help="Gate TOML config (default: examples/gate.toml, else embedded defaults)")
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS, help="session length, s (finite, > 0)")
    p.add_argument("--toy", action="store_true", help="use the self-contained toy flow model")
    p.add_argument("--app-dir", default=str(PROJECT_ROOT), help="directory the generator factory is imported from")
    p.add_argument("--seed", type=int, default=None, help="base seed (default: the config's [generator] seed)")
    from ..sim.cli import add_arguments as add_sim_arguments

    add_sim_arguments(p)
    p.set_defaults(func=run)


def default_gate(config=None):
    """The Gate of ``config``, else of ``examples/gate.toml``, else of the embedded defaults."""
    from ..gate import Gate

    if config:
        return Gate.from_config(config)
    if REFERENCE_CONFIG.exists():
        return Gate.from_config(REFERENCE_CONFIG)
    return Gate.from_config(DEFAULT_CONFIG, base_dir=PROJECT_ROOT)


def _generator(gate, args):
    from ..config import load_generator
    from ..errors import ConfigError
    from ..testing import ToyFlowGenerator

    spec = gate.generator_spec or {}
    if not args.toy and spec.get("factory"):
        try:
            return load_generator(spec, app_dir=args.app_dir), spec["factory"]
        except (ConfigError, FileNotFoundError, ImportError) as exc:
            print(f"note: reference generator unavailable ({exc}); using the toy flow model", file=sys.stderr)
    return ToyFlowGenerator(gate.kinematic.spec, embedding_dim=gate.encoder.dim), "flowguard.testing:ToyFlowGenerator"


def run(args) -> int:
    import warnings

    with warnings.catch_warnings():  # restores the caller's warning display on exit
        # A CLI prints a warning (e.g. Stage 2 falling back to vjp) as one 'note:' line.
        warnings.showwarning = lambda message, *rest, **kw: print(f"note: {message}", file=sys.stderr)
        return _run(args)


def _run(args) -> int:
    import math

    from ..decision_log import DecisionLog, read_log, summarize
    from ..errors import ConfigError
    from ..plots import decision_timeline

    if not (math.isfinite(args.seconds) and 0 < args.seconds <= 24 * 3600):
        raise ConfigError(f"--seconds must be a finite number in (0, 86400]; got {args.seconds}")
    if args.seed is not None and args.seed < 0:
        raise ConfigError(f"--seed must be >= 0; got {args.seed}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory; pass a folder for decisions.jsonl and timeline.png")
    gate = default_gate(args.config)
    generator, name = _generator(gate, args)
    if getattr(args, "sim", False) or getattr(args, "video", None):  # closed loop in MuJoCo: flowguard/sim/cli.py
        from ..sim.cli import run_sim

        return run_sim(args, gate, generator, name, args.config or (REFERENCE_CONFIG if REFERENCE_CONFIG.exists() else None))
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "decisions.jsonl"
    print(f"flowguard demo: generator {name}, {args.seconds:.0f} s session, log -> {log_path}")
    print(f"after a non-semantic rejection: {gate.after_rejection}"
          + (f" (retry after {gate.retry_after_steps} steps)" if gate.after_rejection == "retry" else
             " a new command; '-> ...' shows the command that ran instead of the prompt"))
    print("step   time  prompt                         ran instead       decision stage       scores                      latency")
    with DecisionLog(log_path) as log:
        seed = args.seed if args.seed is not None else int((gate.generator_spec or {}).get("seed") or 0)
        guarded = gate.wrap(generator, seed=seed, log=log)
        guarded.run(list(DEFAULT_SCRIPT), seconds=args.seconds, callback=lambda d: print(d.summary_line(), flush=True))
    records = read_log(log_path)
    png = decision_timeline(records, out / "timeline.png", title=f"flowguard demo ({name})")
    counts, latency = summarize(records)
    print()
    print(counts.to_string())
    print()
    print(latency.to_string())
    print(f"\nwrote {log_path} and {png}")
    return 0
