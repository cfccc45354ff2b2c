"""``flowguard demo --sim``: the scripted session in closed loop with the tracker in MuJoCo.

Kept out of :mod:`flowguard.commands.demo`, which only adds the flags and calls
:func:`run_sim`.
"""

from __future__ import annotations

import sys
from pathlib import Path


def add_arguments(p) -> None:
    """The ``--sim`` flags of ``flowguard demo``."""
    g = p.add_argument_group("closed loop (--sim)")
    g.add_argument("--sim", action="store_true",
                   help="track the executed reference in MuJoCo, generation running ahead of a 50 Hz loop")
    g.add_argument("--video", default=None, metavar="PATH",
                   help="render the closed-loop session offscreen to PATH (.mp4 or .gif; implies --sim)")
    g.add_argument("--realtime", action="store_true",
                   help="with --sim: pace the loop on the wall clock (default: simulated time, margin measured)")
    g.add_argument("--buffer", type=int, default=3, help="with --sim: approved segments buffered ahead (default 3)")
    g.add_argument("--producer", choices=("process", "thread"), default="process",
                   help="with --sim: step the Gate in its own process (default: it builds its own Gate from the "
                        "config, so the 50 Hz loop never waits for its GIL) or in a thread of this one (dry runs)")
    g.add_argument("--video-fps", type=float, default=12.5, help="with --video: frames per second of the video")
    g.add_argument("--video-size", default="320x240", help="with --video: WIDTHxHEIGHT in pixels")


def tracker_spec(config) -> dict:
    """The ``[tracker]`` table of the Gate config (the default tracker when there is none)."""
    from ..config import load_config
    from .tracking import DEFAULT_TRACKER

    if config is None:
        return dict(DEFAULT_TRACKER)
    spec = load_config(config).get("tracker") or {}
    return dict(spec) if spec.get("factory") else dict(DEFAULT_TRACKER)


def run_sim(args, gate, generator, name: str, config) -> int:
    """Run the closed-loop demo and write ``OUT/sim.json``, the decision log and the video."""
    from ..errors import ConfigError
    from . import report
    from .session import simulate
    from .tracking import load_tracker

    size = _size(args.video_size)
    if args.video:
        from .video import check_gl, use_offscreen_gl, writer_for

        use_offscreen_gl()  # before the tracker imports mujoco: the backend is fixed at import
        writer_for(Path(args.video))  # an unsupported suffix fails before the session
        check_gl()  # fails in seconds with a typed error, before the session runs
    spec = tracker_spec(config)
    tracker = load_tracker(spec, app_dir=args.app_dir)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from ..commands.demo import DEFAULT_SCRIPT

    seed = args.seed if args.seed is not None else int((gate.generator_spec or {}).get("seed") or 0)
    guarded = gate.wrap(generator, seed=seed)
    if args.buffer < 1:
        raise ConfigError(f"--buffer must be >= 1; got {args.buffer}")
    clock = "wall clock" if args.realtime else "simulated time"
    process = None
    if getattr(args, "producer", "process") == "process":
        from .producer_process import GuardedFactory

        app_dir = str(Path(args.app_dir).resolve())
        process = GuardedFactory("flowguard.sim.producer_process:guarded_from_config",
                                 {"config": None if config is None else str(Path(config).resolve()), "app_dir": app_dir,
                                  "seed": seed, "toy": bool(getattr(args, "toy", False))}, app_dir=app_dir)
    print(f"flowguard demo --sim: generator {name}, tracker {spec['factory']}, {args.seconds:.0f} s at "
          f"{generator.fps:.0f} Hz on {clock}, buffer {args.buffer} segments, Gate in a "
          f"{'process' if process else 'thread'} -> {out}")
    print("step   time  prompt                         ran instead       decision stage       scores                      latency")
    result = simulate(
        guarded, tracker, DEFAULT_SCRIPT, args.seconds, realtime=args.realtime, capacity=args.buffer,
        on_decision=lambda item: print(item.decision.summary_line(), flush=True), process=process,
    )
    data = report.write(result, out, info={"generator": name, "tracker": spec["factory"], "buffer_segments": args.buffer,
                                           "producer": "process" if process else "thread"})
    m = data["margin_ms"]
    print(f"\nsuccess={data['success']} min_pelvis_height={data['min_pelvis_height']:.3f} m "
          f"deadline_misses={data['deadline_misses']} stale={data['stale_segments_discarded']} "
          f"margin p50={m['p50']:.1f} ms p1={m['p1']:.1f} ms min={m['min']:.1f} ms of {m['budget']:.0f} ms "
          f"buffer slack min={data['buffer_slack_ms']['min']:.0f} ms")
    if result.producer_error:
        print(f"generator {'process' if process else 'thread'} failed: {result.producer_error}", file=sys.stderr)
    if args.video:
        from .video import render_session

        path = render_session(result, Path(args.video), gate.kinematic.spec, fps=args.video_fps, size=size,
                              fallback_prompt=gate.fallback.prompt)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    print(f"wrote {out / 'sim.json'}, {out / 'decisions.jsonl'} and {out / 'sim_frames.npz'}")
    return 0 if result.success else 1


def _size(text: str):
    from ..errors import ConfigError

    try:
        w, h = (int(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise ConfigError(f"--video-size must look like 320x240; got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise ConfigError(f"--video-size must be between 16 and 4096 pixels per side; got {text!r}")
    return w, h
