"""The built wheel works on its own, installed in a fresh venv outside the checkout.

The wheel is built from a copy of ``pyproject.toml``, ``README.md`` and ``flowguard/`` only (so it
cannot lean on anything else in the checkout) and installed with ``--no-deps`` into a new venv in a
temporary directory. Its third-party dependencies (numpy, scikit-learn, Pinocchio, ...) are borrowed
from the running environment through a ``.pth`` line *after* the venv's own site-packages: a full
dependency install costs minutes and a gigabyte, while what can break here is the wheel's own content
(package data, paths into the checkout). Every command runs with the temporary directory as the
working directory and without ``PYTHONPATH``, and the test checks that ``flowguard`` is imported from
the venv. Skipped, with the reason, only when no wheel can be built here (no setuptools).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PROMPTS = [f"{verb} {how}" for verb in ("walk", "run", "squat", "wave", "turn", "kick", "step", "bow")
           for how in ("forward", "slowly", "to the left", "to the right", "twice")] + ["stand"]  # the fallback command


def _run(cmd, cwd, env, timeout=300):
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{cmd} exited {out.returncode}:\n{out.stdout}\n{out.stderr}"
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    pytest.importorskip("setuptools", reason="building the wheel needs setuptools in this environment")
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    shutil.copytree(REPO / "flowguard", src / "flowguard", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
          "-w", str(root / "dist")], root, env)
    (wheel,) = (root / "dist").glob("flowguard-*.whl")
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], root, env)
    py = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)], root, env)
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], root, env).stdout.strip())
    # This environment's package folders (cmeel packages such as Pinocchio live in a nested one),
    # never the checkout itself.
    borrowed = [p for p in sys.path if ("site-packages" in p or "dist-packages" in p)
                and not Path(p).resolve().is_relative_to(REPO)]
    (site / "zz_borrowed_dependencies.pth").write_text("\n".join(dict.fromkeys(borrowed)) + "\n")
    work = root / "work"
    work.mkdir()
    rng = np.random.default_rng(0)
    np.savez(work / "table.npz", prompts=np.array(PROMPTS + ["do a backflip"]),
             embeddings=np.vstack([rng.normal(0, 1, (len(PROMPTS), 16)), np.full((1, 16), 25.0)]).astype(np.float32))
    (work / "id.txt").write_text("\n".join(PROMPTS) + "\n")
    (work / "test.txt").write_text("walk forward\ndo a backflip\n")
    bindir = py.parent
    return {"py": str(py), "cwd": work, "env": {**env, "PATH": f"{bindir}{os.pathsep}{env.get('PATH', '')}"},
            "flowguard": str(bindir / "flowguard"), "site": site}


def test_the_wheel_is_what_runs_and_carries_the_robot_data(installed):
    code = textwrap.dedent("""
        import json, sys
        from importlib.resources import files
        import flowguard
        from flowguard.robot import RobotSpec
        data = files("flowguard.robots.g1")
        spec = RobotSpec.g1()
        print(json.dumps({"file": flowguard.__file__, "data": str(data), "joints": spec.n_joints,
                          "spheres": len(spec.spheres.pairs), "path": sys.path}))
    """)
    out = json.loads(_run([installed["py"], "-c", code], installed["cwd"], installed["env"]).stdout)
    assert Path(out["file"]).resolve().is_relative_to(installed["site"].resolve())
    assert Path(out["data"]).resolve().is_relative_to(installed["site"].resolve())
    assert out["joints"] == 29 and out["spheres"] == 14
    assert not any(Path(p).resolve() == REPO for p in out["path"] if p)


def _calibrate_needs_out(installed) -> bool:
    # `flowguard calibrate --prompts FILE` without --out writes a default file (issue 13); until that lands
    # the flag is required, and this test passes it. Either way the command must succeed from the wheel.
    code = ("from flowguard.cli import build_parser; p = build_parser(); "
            "sub = next(a for a in p._actions if a.dest == 'command').choices['calibrate']; "
            "print(next(a for a in sub._actions if a.dest == 'out').required)")
    return _run([installed["py"], "-c", code], installed["cwd"], installed["env"]).stdout.strip() == "True"


def test_calibrate_score_screen_and_a_gate_around_the_toy_generator(installed):
    cwd, env, fg = installed["cwd"], installed["env"], installed["flowguard"]
    args = [fg, "calibrate", "--prompts", "id.txt", "--encoder", "precomputed", "--encoder-path", "table.npz"]
    if _calibrate_needs_out(installed):
        args += ["--out", "stage1_precomputed.npz"]
    out = _run(args, cwd, env)
    written = sorted(cwd.glob("*.npz"))
    cal = next(p for p in written if p.name != "table.npz")
    scored = _run([fg, "score", "--calibration", cal.name, "--prompts", "test.txt", "--encoder-path", "table.npz",
                   "--json"], cwd, env).stdout.strip().splitlines()
    verdicts = {r["prompt"]: r["accepted"] for r in map(json.loads, scored)}
    assert verdicts == {"walk forward": True, "do a backflip": False}, out.stdout
    (cwd / "gate.toml").write_text(textwrap.dedent(f"""
        [semantic]
        calibration = "{cal.name}"
        encoder = "precomputed"
        encoder_kwargs = {{ table = "{(cwd / 'table.npz').as_posix()}", name = "table" }}  # calibrate names it by the file
        [instability]
        tau_stab = 5.0
        method = "central-diff"
        num_probes = 4
    """))
    code = textwrap.dedent("""
        import json
        import numpy as np
        import flowguard
        from flowguard import KinematicScreen
        from flowguard.testing import ToyFlowGenerator
        screen = KinematicScreen.for_g1()
        spec = screen.spec
        ok = screen.check(np.tile(spec.nominal_q, (8, 1)), 0.02).ok
        bad = screen.check(np.tile(spec.q_max + 0.1, (8, 1)), 0.02).ok
        gate = flowguard.Gate.from_config("gate.toml")
        guarded = gate.wrap(ToyFlowGenerator(embedding_dim=16))
        decisions = guarded.run([(0.0, "walk forward"), (0.32, "do a backflip")], seconds=0.64)
        print(json.dumps({"ok": bool(ok), "bad": bool(bad),
                          "decisions": [[d.prompt, bool(d.accepted), d.stage or ""] for d in decisions]}))
    """)
    res = json.loads(_run([installed["py"], "-c", code], cwd, env).stdout.strip().splitlines()[-1])
    assert res["ok"] and not res["bad"]
    first = [d for d in res["decisions"] if d[0] == "walk forward"]
    flips = [d for d in res["decisions"] if d[0] == "do a backflip"]
    assert first and all(d[1] for d in first)
    assert flips and flips[0][1] is False and flips[0][2] == "semantic"
