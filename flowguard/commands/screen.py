"""flowguard screen: kinematic and dynamic QA of motion files (the shared npz layout), per clip.

    flowguard screen ../shared/motions/*.npz --json
    flowguard screen clip.npz --checks balance,torque --report reports/screen

Each clip is screened at its own fps as one segment, after ground alignment (the floor is
the 5th percentile of the clip's lowest sole point, as ``../shared/motions/README.md`` asks;
``--no-ground-align`` keeps z as stored). Every file is loaded and validated before any is
screened; a bad file (unreadable, missing keys, wrong shapes, NaN, fps <= 0, non-unit
quaternions) ends the command with exit 2 and one line naming it.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

KEYS = ("fps", "root_pos", "root_quat_wxyz", "joint_pos")
QUAT_TOLERANCE = 1e-3


def add_parser(sub) -> None:
    from ..dynamics import DYNAMIC_CHECKS
    from ..kinematic import ALL_CHECKS

    p = sub.add_parser("screen", help="screen motion files for limits, collisions, balance, torque and ground contact",
                       description=__doc__.splitlines()[0])
    p.add_argument("paths", nargs="+", type=Path, help="npz clips or folders of them")
    p.add_argument("--checks", default=",".join(ALL_CHECKS + DYNAMIC_CHECKS),
                   help=f"comma-separated subset of {','.join(ALL_CHECKS + DYNAMIC_CHECKS)} (default: all)")
    p.add_argument("--json", action="store_true", help="one JSON object per file")
    p.add_argument("--report", type=Path, help="directory for screen.csv, screen.md and one PNG per clip")
    p.add_argument("--no-ground-align", action="store_true", help="keep root z as stored (floor at z = 0)")
    p.set_defaults(func=run)


def load_clip(path: Path) -> dict:
    """Read and validate one npz clip (``allow_pickle=False``).

    Raises:
        InputValidationError: the file is missing, unreadable or breaks the layout.
    """
    from ..errors import InputValidationError

    if not path.is_file():
        raise InputValidationError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in KEYS if k not in d.files]
            if missing:
                raise InputValidationError(f"{path}: missing key(s) {missing}; expected {list(KEYS)}")
            clip = {k: np.asarray(d[k], dtype=np.float64) for k in KEYS}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        if isinstance(exc, InputValidationError):
            raise
        raise InputValidationError(f"{path}: not a readable npz file ({type(exc).__name__}: {exc})") from exc
    jp, rp, rq, fps = clip["joint_pos"], clip["root_pos"], clip["root_quat_wxyz"], clip["fps"]
    if fps.shape != () or not (np.isfinite(fps) and fps > 0):
        raise InputValidationError(f"{path}: fps must be a positive scalar; got {fps!r}")
    T = jp.shape[0] if jp.ndim == 2 else -1
    if T < 1 or rp.shape != (T, 3) or rq.shape != (T, 4):
        raise InputValidationError(f"{path}: need joint_pos (T, n), root_pos (T, 3), root_quat_wxyz (T, 4) with T >= 1; "
                                   f"got {jp.shape}, {rp.shape}, {rq.shape}")
    if not (np.isfinite(jp).all() and np.isfinite(rp).all() and np.isfinite(rq).all()):
        raise InputValidationError(f"{path}: joint_pos, root_pos or root_quat_wxyz holds NaN or inf")
    norm = np.linalg.norm(rq, axis=1)
    if np.any(np.abs(norm - 1.0) > QUAT_TOLERANCE):
        raise InputValidationError(f"{path}: root_quat_wxyz is not unit (worst norm {norm[np.argmax(np.abs(norm - 1))]:.4f})")
    clip["fps"] = float(fps)
    clip["root_quat_wxyz"] = rq / norm[:, None]
    return clip


def parse_checks(text: str) -> tuple:
    from ..dynamics import DYNAMIC_CHECKS
    from ..errors import InputValidationError
    from ..kinematic import ALL_CHECKS

    checks = tuple(c.strip() for c in text.split(",") if c.strip())
    known = ALL_CHECKS + DYNAMIC_CHECKS
    bad = [c for c in checks if c not in known]
    if not checks or bad:
        raise InputValidationError(f"--checks: unknown {bad or 'empty list'}; choose from {','.join(known)}")
    return tuple(dict.fromkeys(checks))


def expand(paths) -> list:
    out = []
    for p in paths:
        out.extend(sorted(p.glob("*.npz")) if p.is_dir() else [p])
    return out


def screen_clip(screen, clip: dict, ground_align: bool) -> tuple:
    """``(ScreenReport, ground_offset_m)`` of one validated clip."""
    from ..dynamics.contacts import ground_offset

    rp = clip["root_pos"].copy()
    offset = 0.0
    if ground_align:
        offset = ground_offset(screen.spec, clip["joint_pos"], rp, clip["root_quat_wxyz"])
        rp[:, 2] -= offset
    report = screen.check(clip["joint_pos"], 1.0 / clip["fps"], root_pos=rp, root_quat_wxyz=clip["root_quat_wxyz"])
    return report, offset


def summary(path: Path, clip: dict, report, checks, offset: float) -> dict:
    share = {c: float(np.mean(report.kind_flags[c])) if c in report.kind_flags else float("nan") for c in checks}
    share["any"] = float(np.mean(report.frame_flags))
    return {"file": str(path), "frames": int(clip["joint_pos"].shape[0]), "fps": clip["fps"],
            "flagged_share": share, "ground_offset_m": round(offset, 5), "ok": bool(report.ok),
            "reason": report.reason[:300]}


def run(args) -> int:
    from ..errors import InputValidationError
    from ..kinematic import KinematicScreen

    checks = parse_checks(args.checks)
    paths = expand(args.paths)
    if not paths:
        raise InputValidationError("no npz files found in the given folders")
    clips = [load_clip(p) for p in paths]
    screen = KinematicScreen.for_g1(checks=checks)
    for clip in clips:
        if clip["joint_pos"].shape[1] != screen.spec.n_joints:
            raise InputValidationError(f"a clip has {clip['joint_pos'].shape[1]} joints; {screen.spec.name} has {screen.spec.n_joints}")
    rows = []
    for path, clip in zip(paths, clips):
        report, offset = screen_clip(screen, clip, not args.no_ground_align)
        row = summary(path, clip, report, checks, offset)
        rows.append(row)
        if args.json:
            print(json.dumps(row))
        else:
            shares = "  ".join(f"{c}={100 * v:.1f}%" for c, v in row["flagged_share"].items())
            print(f"{'OK  ' if row['ok'] else 'FLAG'}  {path.name}  {row['frames']} frames @ {row['fps']:g} fps  {shares}")
        if args.report is not None:
            from ..dynamics.report import plot_clip

            plot_clip(args.report / f"{path.stem}.png", path.stem, report, checks, clip["fps"])
    if args.report is not None:
        from ..dynamics.report import write_table

        write_table(args.report, rows, checks)
    return 0
