"""``flowguard demo``: a scripted, gated streaming session on embedded defaults.

The generator named in ``APP_DIR/examples/gate.toml`` (in the repository: the
reference model and its shipped checkpoint) runs behind the full Gate; one line is
printed per step, and the decision log and a PNG timeline are written to ``--out``.
``APP_DIR`` is the working directory unless ``--app-dir`` says otherwise: nothing
is looked up next to the installed package. Without that file (a wheel install run
elsewhere), or with ``--toy``, the self-contained
:class:`flowguard.testing.ToyFlowGenerator` runs behind the embedded defaults
instead, and the command says so in one line.
"""

from __future__ import annotations

import sys
from pathlib import Path

DEFAULT_SCRIPT = (
    (0.0, "walk forward"),
    (3.0, "squat down"),
    (6.0, "double backflip"),
    (8.0, "crochet a sweater"),
    (10.0, "dance with the arms"),
    (12.0, "stand still"),
)
DEFAULT_SECONDS = 14.0

REFERENCE_CONFIG = Path("examples") / "gate.toml"
"""The Gate around the application's generator, relative to ``--app-dir`` (in the
repository: the reference model, with the tau_stab fitted to it)."""

# Used when APP_DIR/examples/gate.toml is absent: the toy model behind the library's defaults
# (no [generator]: the toy flow model runs; every other value comes from flowguard.defaults).
# The calibration path is relative to APP_DIR.
DEFAULT_CONFIG: dict[str, dict] = {"semantic": {"calibration": "calibration/stage1_minilm.npz"}}


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run a scripted gated streaming session on the reference model")
    p.add_argument("--out", default="flowguard-demo", help="output directory (decisions.jsonl, timeline.png)")
    p.add_argument("--config", default=None,
                   help="Gate TOML config (default: APP_DIR/examples/gate.toml, else embedded defaults)")
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS, help="session length, s (finite, > 0)")
    p.add_argument("--toy", action="store_true", help="use the self-contained toy flow model")
    p.add_argument("--app-dir", default=".",
                   help="directory holding examples/ and calibration/, and the generator factory's import root "
                        "(default: the working directory)")
    p.add_argument("--seed", type=int, default=None, help="base seed (default: the config's [generator] seed)")
    p.set_defaults(func=run)


def default_gate(config=None, app_dir: str | Path = "."):
    """The Gate of ``config``, else of ``APP_DIR/examples/gate.toml``, else of the embedded defaults.

    The embedded defaults need ``APP_DIR/calibration/stage1_minilm.npz`` for Stage 1;
    without it Stage 1 is switched off and one ``note:`` line says so.
    """
    import copy

    from ..gate import Gate

    if config:
        return Gate.from_config(config)
    app = Path(app_dir)
    if (app / REFERENCE_CONFIG).exists():
        return Gate.from_config(app / REFERENCE_CONFIG)
    cfg = copy.deepcopy(DEFAULT_CONFIG)
    note = f"note: no {app / REFERENCE_CONFIG}: the toy flow model runs behind the default Gate"
    if not (app / cfg["semantic"]["calibration"]).is_file():
        cfg["semantic"] = {"enabled": False}
        note += f" with Stage 1 off (no {app / DEFAULT_CONFIG['semantic']['calibration']}; make one with flowguard calibrate)"
    print(note, file=sys.stderr)
    return Gate.from_config(cfg, base_dir=app)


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
    gate = default_gate(args.config, args.app_dir)
    generator, name = _generator(gate, args)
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
