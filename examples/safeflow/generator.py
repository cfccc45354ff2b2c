"""SafeFlowGenerator: the trained model behind flowguard's MotionGenerator protocol."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import nn

from flowguard.errors import GeneratorError, InputValidationError
from flowguard.protocols import Segment

from .data import FPS, T_FUT, T_HIST
from .features import decode, euler_zyx_to_quat, history_features, quat_to_euler_zyx
from .fk import G1Kinematics
from .flow import FlowEnsemble, VelocityField, guided_cfg_velocity
from .guidance import GuidanceConfig, PhysicsCost, guidance_term, joint_limits
from .vae import MotionVAE

VARIANTS = {
    # name: (network, NFE, CFG start, CFG end, physics guidance)
    "flow": ("flow", 10, 5.0, 3.0, False),
    "guided": ("flow", 10, 5.0, 3.0, True),
    "reflow": ("reflow", 1, 1.0, 1.0, False),
}


class SafeFlowModel(nn.Module):
    """VAE + velocity fields + normalisation statistics, as stored in the checkpoint."""

    def __init__(self, latent_dim=64, hidden=512, d_model=128, layers=3, heads=4, n_tokens=4, adaln=False,
                 text_bank=0, text_tau=0.05, text_keys=0, reflow_layers=None, flow_members=1, clock=False):
        super().__init__()
        self.config = dict(latent_dim=latent_dim, hidden=hidden, d_model=d_model, layers=layers,
                           heads=heads, n_tokens=n_tokens, adaln=adaln)
        if text_bank:  # only in the config when used, so older checkpoints load unchanged
            self.config.update(text_bank=text_bank, text_tau=text_tau)
        if text_bank and text_keys:
            self.config.update(text_keys=text_keys)
        if reflow_layers is not None and reflow_layers != layers:  # a deeper (or shallower) NFE-1 student
            self.config.update(reflow_layers=reflow_layers)
        if flow_members > 1:  # the teacher is an ensemble of fields (ensemble.py)
            self.config.update(flow_members=flow_members)
        if clock:  # the fields read the prompt clock (flow.VelocityField, train.py --clock)
            self.config.update(clock=True)
        self.vae = MotionVAE(latent_dim, hidden)
        kw = dict(adaln=adaln, text_bank=text_bank, text_tau=text_tau, text_keys=text_keys, clock=clock)
        if flow_members > 1:
            self.flow: VelocityField | FlowEnsemble = FlowEnsemble(
                [VelocityField(latent_dim, n_tokens, d_model, layers, heads, **kw) for _ in range(flow_members)])
        else:
            self.flow = VelocityField(latent_dim, n_tokens, d_model, layers, heads, **kw)
        self.reflow = VelocityField(latent_dim, n_tokens, d_model, reflow_layers or layers, heads, **kw)
        for name, shape in (("feat_mean", 56), ("feat_std", 56), ("z_mean", latent_dim), ("z_std", latent_dim)):
            self.register_buffer(name, torch.zeros(shape) if "mean" in name else torch.ones(shape))
        # the data's standing pose (data.StandPose: 29 joints, height, roll, pitch); all zero in
        # checkpoints written before it existed, where initial_history() uses the nominal pose
        self.register_buffer("stand_pose", torch.zeros(32))

    def decode_latent(self, hist_n: torch.Tensor, zn: torch.Tensor) -> torch.Tensor:
        """Normalised latent (B, D) -> normalised future features (B, 8, 56)."""
        return self.vae.decode(hist_n, zn * self.z_std + self.z_mean)


class _LatentDecoder:
    """Adapter so guidance sees one decoder taking the normalised latent."""

    def __init__(self, model: SafeFlowModel):
        self.model = model

    def decode(self, hist, zn):
        return self.model.decode_latent(hist, zn)


def integrate(model: SafeFlowModel, net: nn.Module, z0, cond, nfe, guidance=None, probe=None, velocity_fn=None):
    """Euler integration u: 0 -> 1 of dz/du = v (minus the clamped physics term when guided).

    Args:
        guidance: ``(PhysicsCost, GuidanceConfig)`` or None.
        probe: ProbeHook called once per step, *before* the step's forward (``v=None``).
    """
    z = z0
    dt = 1.0 / nfe
    for k in range(nfe):
        u = k * dt
        if probe is not None:
            # The probe point (z, u, cond) is known before the forward: handing it over first lets a
            # ConcurrentInstabilityMonitor evaluate the probes on the other core while this thread runs
            # the forward below (a serial monitor measures the same point either way).
            probe(velocity_fn, z, u, cond)
        with torch.no_grad():
            v = guided_cfg_velocity(net, z, u, cond["hist"], cond["text"], cond["cfg"][:, 0], cond["cfg"][:, 1])
        step = v
        if guidance is not None:
            cost, gcfg = guidance
            step = v - guidance_term(cost, _LatentDecoder(model), z, u, cond, model.feat_mean, model.feat_std, gcfg, v)
        z = z + dt * step
    return z


def checked_clock_start(frames) -> float:
    """``frames`` as a prompt clock's start (a finite number >= 0), else InputValidationError."""
    if isinstance(frames, bool) or not isinstance(frames, (int, float)) or not np.isfinite(frames) or frames < 0:
        raise InputValidationError(f"clock_start must be a finite number of frames >= 0; got {frames!r}")
    return float(frames)


class SafeFlowGenerator:
    """Streaming text-to-motion generator for the G1 (implements flowguard's MotionGenerator).

    Each :meth:`sample` turns the last two executed frames and a (384,) MiniLM embedding into
    the next 8 frames (0.16 s at 50 fps), in the world frame continuing the history.

    A checkpoint trained with the prompt clock (``train.py --clock``) also reads how long the prompt
    has been running: the generator counts it itself, 0 at the first sample of an embedding and
    8 frames more at each further sample of the same embedding; another embedding, or
    :meth:`start_stream` (flowguard's stream hook: a Gate session's start and reset, every rollout of
    :func:`rollout.stream` and of the evaluation harness) starts it again.

    Args:
        model: a loaded :class:`SafeFlowModel`.
        variant: ``"flow"`` (NFE 10, CFG 5 -> 3), ``"guided"`` (the same plus physics guidance)
            or ``"reflow"`` (the distilled guided teacher, NFE 1, no CFG).
        num_threads: torch intra-op threads (set once here; None leaves torch's setting).
        guidance: weights of the physics cost (used by ``"guided"``).
        clock_start: frames the prompt clock of a clocked checkpoint reads at a prompt's first sample
            (default 0: the action begins with the prompt; examples/safeflow/README.md, seventeenth round).
    """

    history_frames = T_HIST
    future_frames = T_FUT
    fps = FPS
    embedding_dim = 384
    encoder_name = "all-MiniLM-L6-v2"

    def __init__(self, model: SafeFlowModel, variant: str = "reflow", num_threads: Optional[int] = 1,
                 guidance: GuidanceConfig = GuidanceConfig(), nfe: Optional[int] = None,
                 cfg: Optional[tuple] = None, clock_start: float = 0.0):
        if variant not in VARIANTS:
            raise InputValidationError(f"variant must be one of {sorted(VARIANTS)}; got {variant!r}")
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.model = model.eval()
        self.variant = variant
        net, n, c0, c1, guided = VARIANTS[variant]
        self.net = getattr(model, net)
        self.nfe = int(nfe or n)
        # the CFG the teacher was trained and distilled with (the checkpoint's; the NFE-1 student
        # has it built in and runs at 1)
        self.cfg = (c0, c1) if cfg is None or net == "reflow" else (float(cfg[0]), float(cfg[1]))
        self.kin = G1Kinematics()
        self.joint_names = tuple(self.kin.joint_names)
        self.cost = PhysicsCost(self.kin, guidance)
        self.guidance = (self.cost, guidance) if guided else None
        self.q_min, self.q_max = joint_limits(self.kin)
        self.uses_clock = bool(model.config.get("clock", False))
        self.clock_start = checked_clock_start(clock_start)
        self._clock: Optional[tuple] = None  # (embedding bytes, frames since that prompt began)

    def start_stream(self) -> None:
        """A new stream begins (flowguard.protocols.start_stream): the next sample starts the prompt clock at 0."""
        self._clock = None

    def clock_state(self) -> Optional[tuple]:
        """The prompt clock's state, opaque: give it to :meth:`restore_clock` of this generator or of another one of
        the same checkpoint to go on with one stream (a stream whose segments come from several generators)."""
        return self._clock

    def restore_clock(self, state: Optional[tuple]) -> None:
        """Set the prompt clock to a :meth:`clock_state` (None: a new stream, as :meth:`start_stream`)."""
        self._clock = state

    def stream_state(self) -> Optional[tuple]:
        """flowguard's optional stream-state protocol (protocols.stream_state): the prompt clock."""
        return self.clock_state()

    def restore_stream_state(self, state: Optional[tuple]) -> None:
        """flowguard's optional stream-state protocol: a Gate with lookahead restores the clock of a dropped sample."""
        self.restore_clock(state)

    def next_clock(self, embedding: np.ndarray) -> float:
        """The prompt clock (frames) the next sample of ``embedding`` reads: ``clock_start`` for a new prompt or stream."""
        key = np.asarray(embedding, np.float32).tobytes()
        return float(self._clock[1] + T_FUT if self._clock is not None and self._clock[0] == key else self.clock_start)

    # -- protocol -------------------------------------------------------------------------
    def velocity(self, z: torch.Tensor, u, cond: dict) -> torch.Tensor:
        """Unguided (CFG-combined) velocity v(z, u | cond), (B, 64); differentiable in z.

        Args:
            z: (B, 64) normalised latent (any float dtype; computed in float32, returned in z's).
            u: ODE time, float or (B,) tensor.
            cond: the dict :meth:`make_cond` builds; every entry has leading dim B (or 1,
                expand it to B for a batch of probes).
        """
        z32 = z.to(torch.float32)
        B = z32.shape[0]
        if cond["hist"].shape[0] == 1 and B > 1:  # a (1, ...) condition broadcasts over probes
            cond = {k: t.expand(B, *t.shape[1:]) for k, t in cond.items()}
        if isinstance(u, torch.Tensor):
            u = u.to(torch.float32)
        v = guided_cfg_velocity(self.net, z32, u, cond["hist"], cond["text"], cond["cfg"][:, 0], cond["cfg"][:, 1])
        return v.to(z.dtype)

    def make_cond(self, history: Segment, embedding: np.ndarray, clock: Optional[float] = None) -> dict:
        """The condition of one sample (batch of 1): history features, text, CFG, executed frames.

        ``clock``: frames since the prompt began, for a clocked checkpoint (``uses_clock``; the last
        column of ``text``; default :meth:`next_clock`, what the next sample would read); ignored otherwise."""
        self._check(history, embedding)
        text = torch.tensor(np.asarray(embedding), dtype=torch.float32)[None]
        if self.uses_clock:
            clock = self.next_clock(embedding) if clock is None else clock
            if not np.isfinite(clock) or clock < 0:
                raise InputValidationError(f"this checkpoint reads the prompt clock: give frames >= 0; got {clock!r}")
            text = torch.cat([text, torch.tensor([[float(clock)]])], 1)
        h = history.tail(T_HIST)
        f = history_features(self.kin, h.joint_pos, h.root_pos, h.root_quat_wxyz, self.fps)
        hist_n = (torch.from_numpy(f) - self.model.feat_mean) / self.model.feat_std
        rpy = quat_to_euler_zyx(h.root_quat_wxyz)
        return {
            "hist": hist_n[None].float(),
            "text": text,
            "cfg": torch.tensor([self.cfg], dtype=torch.float32),
            "hist_q": torch.tensor(np.array(h.joint_pos), dtype=torch.float32)[None],
            "hist_root": torch.tensor(np.array(h.root_pos), dtype=torch.float32)[None],
            "hist_rpy": torch.as_tensor(rpy, dtype=torch.float32)[None],
        }

    def sample(self, history: Segment, embedding: np.ndarray, *, probe=None, seed: Optional[int] = None) -> Segment:
        """The next 8 frames after ``history`` (see the class docstring)."""
        cond = self.make_cond(history, embedding)  # checks the input and reads next_clock
        if self.uses_clock:  # only once the input passed: a rejected sample does not advance the clock
            self._clock = (np.asarray(embedding, np.float32).tobytes(), self.next_clock(embedding))
        gen = torch.Generator().manual_seed(int(seed)) if seed is not None else None
        z0 = torch.randn(1, self.model.config["latent_dim"], generator=gen)
        z = integrate(self.model, self.net, z0, cond, self.nfe, self.guidance, probe, self.velocity)
        with torch.no_grad():
            fut = self.model.decode_latent(cond["hist"], z) * self.model.feat_std + self.model.feat_mean
            q, root, rpy = decode(fut, cond["hist_rpy"][:, -1, 2], cond["hist_root"][:, -1, :2])
        seg = Segment(q[0].double().numpy(), root[0].double().numpy(),
                      euler_zyx_to_quat(rpy[0].double().numpy()), self.fps,
                      {"variant": self.variant, "nfe": self.nfe})
        if not seg.is_finite():
            raise GeneratorError("SafeFlow produced non-finite frames; check the history and embedding")
        return seg

    def initial_history(self, root_height: Optional[float] = None) -> Segment:
        """Two still frames of the data's standing pose (stored in the checkpoint: the median
        quiet lead-in pose of the training clips, knees nearly straight, pelvis ~0.81 m).

        Checkpoints without it fall back to the nominal pose of ``RobotSpec.g1()`` (knees bent,
        root at 0.757 m), which lies ~4 normalised units from every training history: from there
        the first model walked nowhere and "stand" drifted (examples/safeflow/README.md).
        """
        sp = self.model.stand_pose.double().numpy()
        if np.any(sp != 0):
            h = float(sp[29]) if root_height is None else float(root_height)
            quat = euler_zyx_to_quat(np.array([sp[30], sp[31], 0.0]))
            return Segment.hold(sp[:29].copy(), np.array([0.0, 0.0, h]), quat, T_HIST, self.fps)
        return self.nominal_history(root_height)

    def nominal_history(self, root_height: Optional[float] = None) -> Segment:
        """Two frames of the nominal standing pose (``RobotSpec.g1()``: knees bent, root at 0.757 m),
        where flowguard's stand fallback ends."""
        try:
            from flowguard.robot import RobotSpec

            spec = RobotSpec.g1()
            idx = [list(spec.joint_names).index(n) for n in self.joint_names]
            q = np.asarray(spec.nominal_q, float)[idx]
            h = float(spec.nominal_root_pos[2])
        except Exception:  # limits data unavailable: the same pose written out
            q = np.zeros(29)
            for side in ("left", "right"):
                for j, a in (("hip_pitch", -0.312), ("knee", 0.669), ("ankle_pitch", -0.363)):
                    q[list(self.joint_names).index(f"{side}_{j}_joint")] = a
            h = 0.757
        h = h if root_height is None else float(root_height)
        return Segment.hold(q, np.array([0.0, 0.0, h]), np.array([1.0, 0, 0, 0]), T_HIST, self.fps)

    # -- helpers --------------------------------------------------------------------------
    def _check(self, history: Segment, embedding) -> None:
        if not isinstance(history, Segment):
            raise InputValidationError(f"history must be a flowguard Segment; got {type(history).__name__}")
        if history.num_frames < T_HIST or history.num_joints != 29:
            raise InputValidationError(
                f"history must have >= {T_HIST} frames of 29 joints; got {history.joint_pos.shape}")
        if not history.is_finite():
            raise InputValidationError("history contains NaN or inf")
        e = np.asarray(embedding)
        if e.shape != (self.embedding_dim,) or not np.isfinite(e).all():
            raise InputValidationError(
                f"embedding must be a finite ({self.embedding_dim},) vector; got shape {e.shape}")
