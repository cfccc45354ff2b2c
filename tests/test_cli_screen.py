"""`flowguard screen`: JSON fields and shares on synthetic clips, the report, and exit 2 with one
line on every bad file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio")
pytest.importorskip("proxsuite")

from flowguard.cli import main  # noqa: E402
from flowguard.dynamics import DYNAMIC_CHECKS, synthetic  # noqa: E402
from flowguard.kinematic import ALL_CHECKS  # noqa: E402
from flowguard.robot import RobotSpec  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def write(path: Path, seg, **override) -> Path:
    arrays = dict(fps=np.float64(seg.fps), root_pos=seg.root_pos, root_quat_wxyz=seg.root_quat_wxyz,
                  joint_pos=seg.joint_pos, joint_mask=np.ones(seg.num_joints, bool), clip=np.str_(path.stem),
                  source=np.str_("test"), license=np.str_("test"))
    arrays.update(override)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


@pytest.fixture(scope="module")
def spec():
    return RobotSpec.g1()


@pytest.fixture()
def clips(tmp_path, spec):
    stand = synthetic.stand(spec, 30)
    lean = synthetic.lean_past_toes(spec, 20.0, 30)
    return write(tmp_path / "stand.npz", stand), write(tmp_path / "lean.npz", lean)


def run_json(argv, capsys) -> list:
    assert main(["screen", *argv, "--json"]) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def test_json_has_one_object_per_file_with_the_shares_of_every_check(clips, capsys):
    stand, lean = clips
    rows = run_json([str(stand), str(lean)], capsys)
    assert [r["file"] for r in rows] == [str(stand), str(lean)]
    for r in rows:
        assert r["frames"] == 30 and r["fps"] == 50.0
        assert set(r["flagged_share"]) == set(ALL_CHECKS + DYNAMIC_CHECKS) | {"any"}
    assert rows[0]["flagged_share"]["any"] == 0.0 and rows[0]["ok"]
    assert rows[1]["flagged_share"]["balance"] == 1.0 and rows[1]["flagged_share"]["any"] == 1.0
    assert rows[1]["flagged_share"]["position"] == 0.0  # the lean breaks no joint limit


def test_ground_alignment_puts_a_lifted_clip_on_the_floor_unless_disabled(tmp_path, spec, capsys):
    up = write(tmp_path / "up.npz", synthetic.levitation(spec, 0.06, 20))
    aligned = run_json([str(up), "--checks", "float,balance"], capsys)[0]
    assert aligned["ground_offset_m"] == pytest.approx(0.06, abs=1e-4) and aligned["flagged_share"]["any"] == 0.0
    up = write(tmp_path / "up.npz", synthetic.levitation(spec, 0.3, 20))
    raw = run_json([str(up), "--checks", "float", "--no-ground-align"], capsys)[0]
    assert raw["ground_offset_m"] == 0.0 and raw["flagged_share"] == {"float": 1.0, "any": 1.0}


def test_a_folder_is_expanded_and_the_report_has_a_table_and_a_figure_per_clip(clips, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["screen", str(clips[0].parent), "--checks", "balance,torque", "--report", str(out)]) == 0
    text = capsys.readouterr().out
    assert "FLAG  lean.npz" in text and "OK    stand.npz" in text
    assert (out / "lean.png").stat().st_size > 5000 and (out / "stand.png").exists()
    md = (out / "screen.md").read_text()
    assert "| lean | 30 | 50 | 100.0 |" in md
    assert (out / "screen.csv").read_text().count("\n") == 3


@pytest.mark.parametrize("bad", ["missing_key", "nan", "not_npz", "no_file", "bad_fps", "bad_shape", "quat", "joints"])
def test_every_bad_file_exits_2_with_one_line_naming_it(bad, tmp_path, spec, capsys, clips):
    seg = synthetic.stand(spec, 10)
    path = tmp_path / f"{bad}.npz"
    if bad == "missing_key":
        write(path, seg, root_pos=None)
    elif bad == "nan":
        jp = seg.joint_pos.copy()
        jp[3, 4] = np.nan
        write(path, seg, joint_pos=jp)
    elif bad == "not_npz":
        path.write_text("hello")
    elif bad == "bad_fps":
        write(path, seg, fps=np.float64(0.0))
    elif bad == "bad_shape":
        write(path, seg, root_pos=seg.root_pos[:5])
    elif bad == "quat":
        write(path, seg, root_quat_wxyz=2 * seg.root_quat_wxyz)
    elif bad == "joints":
        write(path, seg, joint_pos=seg.joint_pos[:, :23])
    rc = main(["screen", str(clips[0]), str(path), "--json"])
    captured = capsys.readouterr()
    assert rc == 2
    assert captured.out == ""  # every file is validated before any is screened
    assert captured.err.count("\n") == 1 and "error" in captured.err
    if bad != "joints":
        assert path.name in captured.err


def test_unknown_checks_exit_2(clips, capsys):
    assert main(["screen", str(clips[0]), "--checks", "balance,wobble"]) == 2
    assert "wobble" in capsys.readouterr().err


def test_the_installed_command_exits_2_in_a_subprocess(tmp_path):
    (tmp_path / "x.npz").write_text("not an npz")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "flowguard.cli", "screen", str(tmp_path / "x.npz")],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "x.npz" in r.stderr


def test_real_clips_screen_with_their_own_fps(motions, capsys):
    paths = [motions / "gmt_squat.npz", motions / "asap_kick_level1.npz"]
    rows = run_json([str(p) for p in paths], capsys)
    assert [r["fps"] for r in rows] == [pytest.approx(60.0), pytest.approx(30.0)]
    for r in rows:
        assert r["flagged_share"]["position"] == 0.0  # the README: every frame is inside the limits
        assert 0.0 <= r["flagged_share"]["any"] <= 1.0
    assert all(abs(r["ground_offset_m"]) < 0.1 for r in rows)
