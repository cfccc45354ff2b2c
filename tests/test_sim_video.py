"""The session video: overlay text, writers on a tiny scene, and a clear error without GL."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from flowguard.decision import Decision, StageResult
from flowguard.errors import ConfigError
from flowguard.protocols import Segment
from flowguard.sim.errors import RenderBackendError
from flowguard.sim.overlay import GREEN, RED, draw_overlay, overlay_lines
from flowguard.sim.video import mp4_available

TINY = """
<mujoco>
  <worldbody>
    <geom type="plane" size="2 2 0.1" rgba="0.8 0.8 0.8 1"/>
    <body name="pelvis" pos="0 0 0.5">
      <freejoint/>
      <geom type="box" size="0.1 0.1 0.1" rgba="0.9 0.1 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def _decision(accepted, stage=None, prompt="double backflip", command=None, awaiting=False):
    seg = Segment.hold(np.zeros(3), np.zeros(3), [1.0, 0, 0, 0], 8, 50.0)
    stages = {"semantic": StageResult("semantic", "pass" if accepted else "reject", 1233.5 if not accepted else 61.5, 906.0)}
    if accepted:
        stages["instability"] = StageResult("instability", "pass", 0.0247, 0.096)
    return Decision(step=3, time_s=6.0, prompt=prompt, command=command or prompt, accepted=accepted, stage=stage,
                    reason="" if accepted else "out of distribution", stages=stages, executed=seg,
                    fallback=not accepted, awaiting=awaiting)


def test_overlay_lines_name_the_prompt_command_stage_and_scores():
    rejected = _decision(False, "semantic")
    text = overlay_lines(6.02, rejected)
    assert text.colour == RED
    assert text.lines[0] == "t  6.02 s  prompt: 'double backflip'"
    assert text.lines[1] == "ran: fallback 'stand' (to the nominal pose)"
    assert text.lines[2] == "Gate: REJECTED by semantic stage"
    assert text.lines[3].startswith("d2 1234 > 906")
    # While the Gate waits for a new command it runs "stand" and keeps the rejection on screen.
    waiting = _decision(True, prompt="double backflip", command="stand", awaiting=True)
    text = overlay_lines(6.5, waiting, rejection=rejected)
    assert "ran: 'stand'" in text.lines[1] and "waiting for a new command" in text.lines[1]
    assert text.lines[2] == "Gate: REJECTED by semantic stage"
    ok = overlay_lines(1.0, _decision(True, prompt="walk forward"))
    assert ok.colour == GREEN and ok.lines[2] == "Gate: ACCEPTED (all 3 stages)"
    assert ok.lines[3] == "d2 61.5 <= 906   R 0.0247 <= 0.096"
    assert "HOLD" in overlay_lines(1.0, _decision(True), held=True).lines[1]


def test_draw_overlay_paints_only_the_top_band():
    frame = np.full((120, 200, 3), 255, np.uint8)
    out = draw_overlay(frame, overlay_lines(1.0, _decision(False, "semantic")), font_px=10)
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert (out[:40] != 255).any()  # text band
    np.testing.assert_array_equal(out[60:], frame[60:])  # the scene below is untouched
    assert tuple(out[10, 1]) == RED  # the verdict bar


def _gl_or_skip():
    from flowguard.sim.video import check_gl

    try:
        check_gl(timeout_s=20)
    except RenderBackendError as exc:
        pytest.skip(f"no offscreen OpenGL here: {exc}")


def test_writers_on_a_tiny_scene(tmp_path):
    _gl_or_skip()
    suffixes = [".gif"] + ([".mp4"] if mp4_available() else [])
    # A subprocess: MUJOCO_GL must be set before mujoco is first imported, and this process may have imported it.
    code = f"""
import sys, numpy as np, mujoco
from flowguard.sim.video import SessionRenderer, writer_for
model = mujoco.MjModel.from_xml_string('''{TINY}''')
r = SessionRenderer(model, (64, 48), distance=1.5, smoothing=1.0)
for target in sys.argv[1:]:
    cls, path = writer_for(target)
    w = cls(path, 10.0)
    for x in (0.0, 0.3, 0.6):
        img = r.render(np.array([x, 0, 0.5, 1, 0, 0, 0]))
        assert img.shape == (48, 64, 3)
        w.append(img)
    w.close()
r.close()
"""
    paths = [tmp_path / f"tiny{s}" for s in suffixes]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run([sys.executable, "-c", code, *map(str, paths)], capture_output=True, text=True, env=env,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import imageio.v3 as iio

    for path in paths:
        frames = iio.imread(path, index=None)
        assert frames.shape[0] == 3 and frames.shape[1:3] == (48, 64), path.name
        red = (frames[..., 0].astype(int) - frames[..., 1]) > 80  # the red box is in every frame
        assert red.any(axis=(1, 2)).all(), path.name
        assert not np.array_equal(frames[0], frames[2]), path.name  # and the scene moves under the camera


def test_no_gl_backend_is_a_one_line_typed_error(monkeypatch):
    from flowguard.sim.video import check_gl

    monkeypatch.setenv("MUJOCO_GL", "osmesa-missing")  # mujoco refuses unknown backends at import
    with pytest.raises(RenderBackendError, match="no usable OpenGL backend") as info:
        check_gl(timeout_s=20)
    assert "\n" not in str(info.value)


def test_video_suffix_is_checked():
    from flowguard.sim.video import GifWriter, writer_for

    with pytest.raises(ConfigError, match=".mp4 or .gif"):
        writer_for("demo.avi")
    assert writer_for("demo.gif")[0] is GifWriter


def test_cli_without_gl_exits_2_with_one_line_before_the_session(tmp_path, monkeypatch, capsys):
    from flowguard.cli import main

    monkeypatch.setenv("MUJOCO_GL", "osmesa-missing")
    rc = main(["demo", "--toy", "--video", str(tmp_path / "demo.gif"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "no usable OpenGL backend" in err
    assert not (tmp_path / "out" / "sim.json").exists()
