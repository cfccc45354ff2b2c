"""A small self-contained flow-matching generator, for tests and the fallback demo.

:class:`ToyFlowGenerator` implements :class:`flowguard.protocols.MotionGenerator`
with a numpy velocity field whose Jacobian is known in closed form::

    v(z, u | c) = (m(c) - z) + k * tanh(W z)

``m(c)`` is a fixed random projection of the text embedding (the "motion"
that the prompt asks for), ``k`` an instability gain. With ``k = 0`` the
Jacobian is ``-I`` and every directional sensitivity is exactly -1, so R = 0;
raising ``k`` makes the field anisotropic and R grows. The latent is a joint
offset from the nominal pose; the decoder moves the robot towards it within a
share of the joint speed limits. It also offers fault injection (``fault=``)
so the Gate's fail-closed paths can be exercised without a trained model.
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np

from .protocols import Segment

FAULTS = (
    None, "raise", "nan_joints", "wrong_joints", "limit", "velocity_raise",
    "velocity_nan", "slow", "no_probe", "wrong_frames",
)


class ToyFlowGenerator:
    """A numpy rectified-flow toy over joint offsets (see module docstring).

    Args:
        spec: the :class:`~flowguard.RobotSpec` whose joints it drives (default: the
            shipped G1, so an import string alone builds it:
            ``flowguard.testing:ToyFlowGenerator``).
        embedding_dim: width of the text embeddings it is conditioned on.
        instability: the gain ``k`` of the anisotropic term.
        nfe: Euler steps per sample.
        amplitude: scale of the joint offsets, rad.
        speed_fraction: share of the joint speed limits the decoder may use.
        fault: one of :data:`FAULTS`, to break the protocol on purpose.
        seed: seed of the fixed random weights.
    """

    history_frames = 2
    future_frames = 8
    fps = 50.0

    def __init__(self, spec=None, embedding_dim: int = 384, *, instability: float = 0.0, nfe: int = 4,
                 amplitude: float = 0.25, speed_fraction: float = 0.3, fault: Optional[str] = None,
                 slow_s: float = 0.2, seed: int = 0):
        if fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}, got {fault!r}")
        if spec is None:
            from .robots import get_robot

            spec = get_robot("g1")
        rng = np.random.default_rng(seed)
        self.spec = spec
        self.joint_names = list(spec.joint_names)
        self.embedding_dim = int(embedding_dim)
        self.latent_dim = len(self.joint_names)
        self.instability = float(instability)
        self.nfe = int(nfe)
        self.amplitude = float(amplitude)
        self.speed_fraction = float(speed_fraction)
        self.fault = fault
        self.slow_s = float(slow_s)
        self.calls = 0
        self._integrating = False
        self._P = rng.standard_normal((self.latent_dim, self.embedding_dim)) / np.sqrt(self.embedding_dim)
        self._W = rng.standard_normal((self.latent_dim, self.latent_dim)) / np.sqrt(self.latent_dim)
        q_min, q_max = np.asarray(spec.q_min), np.asarray(spec.q_max)
        nominal = np.asarray(spec.nominal_q)
        # Room to move in each direction, so that targets stay strictly inside the limits.
        self._room = 0.8 * np.minimum(q_max - nominal, nominal - q_min)

    # -- the flow -------------------------------------------------------------------------------
    def target(self, embedding: np.ndarray) -> np.ndarray:
        """m(c): (latent_dim,) the latent the prompt's flow converges to."""
        return np.tanh(self._P @ np.asarray(embedding, dtype=np.float64) * 3.0)

    def velocity(self, z, u, cond):
        """v(z, u | c) for z (B, latent_dim); ``cond`` is (B, latent_dim) targets m(c)."""
        if self.fault == "velocity_raise" and not self._integrating:
            # Only calls from outside the generator's own ODE step (Stage 2's probes) fail.
            raise RuntimeError("injected fault: velocity field raised")
        z = np.asarray(z, dtype=np.float64)
        v = (np.asarray(cond) - z) + self.instability * np.tanh(z @ self._W.T)
        if self.fault == "velocity_nan":
            v = v * np.nan
        return v

    def exact_jacobian(self, z: np.ndarray) -> np.ndarray:
        """dv/dz at one latent z (latent_dim,), for reference checks."""
        sech2 = 1.0 - np.tanh(self._W @ z) ** 2
        return -np.eye(self.latent_dim) + self.instability * sech2[:, None] * self._W

    # -- the protocol -------------------------------------------------------------------------------
    def initial_history(self) -> Segment:
        return Segment.hold(self.spec.nominal_q, [0.0, 0.0, float(self.spec.nominal_root_pos[2])],
                            [1.0, 0.0, 0.0, 0.0], self.history_frames, self.fps)

    def sample(self, history: Segment, embedding: np.ndarray, *, probe=None, seed: Optional[int] = None) -> Segment:
        self.calls += 1
        if self.fault == "raise":
            raise RuntimeError("injected fault: generator raised")
        if self.fault == "slow":
            time.sleep(self.slow_s)
        rng = np.random.default_rng(seed)
        cond = self.target(embedding)[None, :]
        z = rng.standard_normal((1, self.latent_dim))
        for k in range(self.nfe):
            u = k / self.nfe
            self._integrating = True
            try:
                v = ToyFlowGenerator.velocity(self, z, u, cond)
            finally:
                self._integrating = False
            if probe is not None and self.fault != "no_probe":
                probe(self.velocity, z, u, cond, v=v)
            z = z + v / self.nfe
        return self._decode(history, z[0])

    def _decode(self, history: Segment, z: np.ndarray) -> Segment:
        nominal = np.asarray(self.spec.nominal_q)
        goal = nominal + np.clip(self.amplitude * z, -self._room, self._room)
        q = np.asarray(history.joint_pos[-1], dtype=np.float64)
        step_max = self.speed_fraction * np.asarray(self.spec.v_max) / self.fps
        frames = []
        for _ in range(self.future_frames):
            q = q + np.clip(0.25 * (goal - q), -step_max, step_max)
            frames.append(q.copy())
        joint_pos = np.stack(frames)
        n = self.future_frames
        if self.fault == "nan_joints":
            joint_pos[3, 5] = np.nan
        elif self.fault == "wrong_joints":
            joint_pos = joint_pos[:, :-6]
        elif self.fault == "limit":
            # 1e-3 rad past the upper limit of joint 3 in every frame: a pure position violation
            # when the history already sits just inside that limit.
            joint_pos[:, 3] = float(self.spec.q_max[3]) + 1e-3
        elif self.fault == "wrong_frames":
            joint_pos, n = joint_pos[:-1], n - 1
        root_pos = np.repeat(np.asarray(history.root_pos[-1])[None], n, 0)
        root_quat = np.repeat(np.asarray(history.root_quat_wxyz[-1])[None], n, 0)
        return Segment(joint_pos, root_pos, root_quat, self.fps)
