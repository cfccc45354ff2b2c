"""Offscreen video of a closed-loop session: MuJoCo renders, Pillow overlays, imageio/Pillow writes.

The robot is drawn from its URDF *with* the visual meshes (the tracker's physics model has
none) and posed at each recorded qpos; the camera follows the pelvis. Rendering runs
after the session, from the recorded states, so it never eats the control loop's margin.

``MUJOCO_GL`` must name an offscreen backend (``egl``, else ``osmesa``) before mujoco is
first imported; :func:`check_gl` probes it in a subprocess with a timeout, so a machine
without one fails in seconds with :class:`~flowguard.sim.errors.RenderBackendError`
instead of hanging or crashing.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..errors import ConfigError, MissingDependencyError
from .errors import RenderBackendError
from .loop import SOURCE_HOLD, SimResult
from .overlay import draw_overlay, overlay_lines

GL_PROBE = (
    "import mujoco\n"
    "ctx = mujoco.GLContext(16, 16)\n"
    "ctx.make_current()\n"
    "ctx.free()\n"
)


def use_offscreen_gl() -> str:
    """Set ``MUJOCO_GL=egl`` unless the user chose a backend; returns the backend in use."""
    return os.environ.setdefault("MUJOCO_GL", "egl")


def check_gl(timeout_s: float = 30.0) -> None:
    """Create and free a 16x16 offscreen GL context in a subprocess (once per backend and process).

    Raises:
        RenderBackendError: the context could not be made (or the probe took longer than
            ``timeout_s``); the message names the backend and what to install.
    """
    backend = use_offscreen_gl()
    if backend in _GL_OK:
        return
    try:
        proc = subprocess.run([sys.executable, "-c", GL_PROBE], capture_output=True, text=True,
                              timeout=timeout_s, env=dict(os.environ))
    except subprocess.TimeoutExpired:
        raise RenderBackendError(f"no usable OpenGL backend: creating a MUJOCO_GL={backend} context took over "
                                 f"{timeout_s:.0f} s; set MUJOCO_GL=egl (libEGL) or osmesa (libOSMesa)") from None
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["exit code %d" % proc.returncode])[-1][:200]
        raise RenderBackendError(f"no usable OpenGL backend for offscreen rendering (MUJOCO_GL={backend}): {last}; "
                                 "install libEGL (or OSMesa and set MUJOCO_GL=osmesa), or run without --video")
    _GL_OK.add(backend)


_GL_OK: set = set()


def visual_model(urdf_path: Path, joint_names, width: int, height: int):
    """A render-only MuJoCo model of the URDF: visual meshes, free pelvis, floor, sky, light.

    Raises:
        ConfigError: the URDF's hinge joints are not ``joint_names`` in that order.
    """
    import mujoco

    from ..robot import package_dirs_for

    text = re.sub(r"<!--.*?-->", "", Path(urdf_path).read_text(encoding="utf-8"), flags=re.S)
    text = re.sub(r"<collision>.*?</collision>", "", text, flags=re.S)  # draw the visuals only

    def resolve(match):
        rel = match.group(1)
        for root in package_dirs_for(Path(urdf_path)):
            if (root / rel).exists():
                return f'filename="{root / rel}"'
        return match.group(0)

    text = re.sub(r'filename="package://([^"]+)"', resolve, text)
    text = re.sub(r"(<robot[^>]*>)", r'\1<mujoco><compiler discardvisual="false" strippath="false"/></mujoco>', text, count=1)
    spec = mujoco.MjSpec.from_string(text)
    spec.body(_root_link(text)).add_freejoint(name="root")
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.6, 0.75, 0.92], rgb2=[1, 1, 1], width=32, height=32)
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.85, 0.87, 0.9], rgb2=[0.7, 0.73, 0.76], width=64, height=64)
    mat = spec.add_material(name="grid", texrepeat=[10, 10], reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    for g in spec.geoms:
        g.rgba = [0.55, 0.58, 0.65, 1.0]
        g.contype = g.conaffinity = 0
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[30, 30, 0.05], material="grid",
                            contype=0, conaffinity=0)
    spec.worldbody.add_light(pos=[1, -1, 4], dir=[-0.2, 0.2, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             diffuse=[0.6, 0.6, 0.6], castshadow=False)
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.55, 0.55, 0.55]
    spec.visual.global_.offwidth = max(int(width), 16)
    spec.visual.global_.offheight = max(int(height), 16)
    model = spec.compile()
    names = [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    if list(names) != list(joint_names):
        raise ConfigError("the render model's joints are not the robot's joints in the same order; "
                          "render with the URDF the Gate's RobotSpec was built from")
    return model


def _root_link(urdf_text: str) -> str:
    links = re.findall(r'<link name="([^"]+)"', urdf_text)
    children = set(re.findall(r'<child link="([^"]+)"', urdf_text))
    return [name for name in links if name not in children][0]


class SessionRenderer:
    """Renders qpos frames of one model with a camera that follows the pelvis.

    Args:
        model: a ``mujoco.MjModel`` with a free joint first (``nq = 7 + n_joints``).
        size: (width, height) in pixels.
        distance, elevation, azimuth: the follow camera (m, deg, deg).
        smoothing: share of the way the camera moves to the pelvis per rendered frame.
    """

    def __init__(self, model, size: Tuple[int, int], *, distance: float = 3.0, elevation: float = -12.0,
                 azimuth: float = 150.0, smoothing: float = 0.3):
        import mujoco

        self.mujoco = mujoco
        self.model = model
        self.data = mujoco.MjData(model)
        width, height = size
        try:
            self.renderer = mujoco.Renderer(model, height=int(height), width=int(width))
        except Exception as exc:  # the GL context is made here
            raise RenderBackendError(
                f"could not create an offscreen renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: "
                f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}); set MUJOCO_GL=egl before mujoco is imported"
            ) from exc
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance, self.camera.elevation, self.camera.azimuth = distance, elevation, azimuth
        self.smoothing = float(smoothing)
        self._lookat: Optional[np.ndarray] = None

    def render(self, qpos: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 image of the robot at ``qpos`` (7 + n_joints,)."""
        mj = self.mujoco
        self.data.qpos[:] = qpos
        mj.mj_kinematics(self.model, self.data)
        target = np.array([qpos[0], qpos[1], 0.55])
        self._lookat = target if self._lookat is None else self._lookat + self.smoothing * (target - self._lookat)
        self.camera.lookat[:] = self._lookat
        self.renderer.update_scene(self.data, self.camera)
        self.renderer.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()


# ----------------------------------------------------------------------------- writers


class GifWriter:
    """Animated GIF through Pillow (every frame kept in memory: keep videos short and small)."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps, self.frames = Path(path), float(fps), []

    def append(self, frame: np.ndarray) -> None:
        from PIL import Image

        self.frames.append(Image.fromarray(frame).quantize(colors=64, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE))

    def close(self) -> None:
        if not self.frames:
            raise ConfigError("no frames to write")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frames[0].save(self.path, save_all=True, append_images=self.frames[1:], loop=0, optimize=True,
                            duration=int(round(1000.0 / self.fps)), disposal=1)


class Mp4Writer:
    """H.264 MP4 through imageio's ffmpeg plugin (``pip install 'flowguard[video]'``)."""

    def __init__(self, path: Path, fps: float):
        import imageio.v2 as imageio

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = imageio.get_writer(str(self.path), fps=float(fps), codec="libx264", quality=6,
                                          macro_block_size=8, pixelformat="yuv420p")

    def append(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)

    def close(self) -> None:
        self._writer.close()


def mp4_available() -> bool:
    try:
        import imageio  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def writer_for(path: Path, fps: float = 12.5):
    """A writer for ``path`` by its suffix (.gif, or .mp4 which falls back to .gif without imageio-ffmpeg).

    Returns:
        ``(writer class, the path that will be written)``.

    Raises:
        ConfigError: another suffix.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        return GifWriter, path
    if suffix == ".mp4":
        if mp4_available():
            return Mp4Writer, path
        print(f"note: imageio-ffmpeg is not installed (pip install 'flowguard[video]'); writing "
              f"{path.with_suffix('.gif')} instead", file=sys.stderr)
        return GifWriter, path.with_suffix(".gif")
    raise ConfigError(f"--video must end in .mp4 or .gif; got {path.name!r}")


def render_session(result: SimResult, path: Path, spec, *, fps: float = 12.5, size: Tuple[int, int] = (320, 240),
                   model=None, fallback_prompt: str = "stand", font_px: int = 11) -> Path:
    """Render ``result`` to ``path`` (MP4 or GIF) with the Gate overlay; returns the written path.

    Args:
        result: the session.
        path: output file (.mp4 or .gif).
        spec: the Gate's :class:`~flowguard.RobotSpec` (its URDF is drawn).
        fps: video frame rate (every ``round(sim fps / fps)``-th tick is drawn).
        size: (width, height) in pixels.
        model: a render model (default :func:`visual_model` of ``spec``'s URDF).
        fallback_prompt: the Gate's fallback command, for the overlay.
        font_px: overlay text size, px.
    """
    try:
        import PIL  # noqa: F401
    except ImportError as exc:  # pragma: no cover - Pillow comes with matplotlib
        raise MissingDependencyError("Pillow is needed for the video overlay: pip install 'flowguard[video]'") from exc
    writer_cls, out = writer_for(path, fps)
    use_offscreen_gl()
    if model is None:
        model = visual_model(spec.resolved_urdf() if hasattr(spec, "resolved_urdf") else spec.urdf_path,
                             spec.joint_names, *size)
    every = max(1, int(round((1.0 / result.period_s) / float(fps))))
    renderer = SessionRenderer(model, size)
    writer = writer_cls(out, (1.0 / result.period_s) / every)
    try:
        rejection = None
        last_item = -1
        for k in range(0, result.times.size, every):
            i = int(result.item[k])
            if i < 0:  # a hold: show the decision that played last
                i = last_item
            decision = result.played[i].decision if i >= 0 else None
            if decision is not None and i != last_item:
                if not decision.accepted:
                    rejection = decision
                elif not decision.awaiting:
                    rejection = None
                last_item = i
            text = overlay_lines(float(result.times[k]), decision, held=result.source[k] == SOURCE_HOLD,
                                 rejection=rejection if decision is not None and decision.accepted else None,
                                 fallback_prompt=fallback_prompt)
            writer.append(draw_overlay(renderer.render(result.robot_q[k]), text, font_px=font_px))
    finally:
        renderer.close()
        writer.close()
    return out
