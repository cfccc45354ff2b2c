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

import threading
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
        probe_delay_s: a sleep in each velocity call from outside the generator's own ODE step
            (Stage 2's probes), s: a slow Stage 2 worker for tests of late readings.
    """

    history_frames = 2
    future_frames = 8
    fps = 50.0

    def __init__(self, spec=None, embedding_dim: int = 384, *, instability: float = 0.0, nfe: int = 4,
                 amplitude: float = 0.25, speed_fraction: float = 0.3, fault: Optional[str] = None,
                 slow_s: float = 0.2, seed: int = 0, probe_delay_s: float = 0.0):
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
        self._probe_delay_s = float(probe_delay_s)  # private: not part of the field's fingerprint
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
        if self._probe_delay_s > 0 and not self._integrating:
            time.sleep(self._probe_delay_s)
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
        n = self._frames_to_emit()
        for _ in range(n):
            q = q + np.clip(0.25 * (goal - q), -step_max, step_max)
            frames.append(q.copy())
        joint_pos = np.stack(frames)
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

    def _frames_to_emit(self) -> int:
        """How many frames a call really returns: the promise, for an honest generator."""
        return int(self.future_frames)


class URDFLimitOracle:
    """An independent judge of executed frames: limits read from the URDF by Pinocchio.

    It shares no table with :class:`~flowguard.KinematicScreen`: position and
    velocity limits are the URDF's ``<limit lower upper velocity>`` as Pinocchio
    parses them, at full precision. Acceleration limits have no URDF field; they
    are derived here as ``effort * diag(M^-1)`` with Pinocchio's ``computeMinverse``
    (ABA-based, another algorithm than the CRBA inverse the robot tables use) at
    ``nominal_q`` with ``armature`` added, and compared with a relative tolerance
    ``accel_rtol`` (the two derivations agree to ~1e-12).

    Differences are backward, ``v[t] = (q[t] - q[t-1]) / dt``, as the Gate's contract
    states; every test is "not inside", so NaN and inf are violations.

    Args:
        urdf: path of the URDF.
        joint_names: (n,) the joints in the order of the frames to judge.
        nominal_q: (n,) pose of the acceleration derivation, rad; None skips acceleration.
        armature: (n,) reflected rotor inertia, kg m^2 (zeros by default).
        accel_rtol: relative tolerance on the derived acceleration limits.
    """

    def __init__(self, urdf, joint_names, nominal_q=None, armature=None, accel_rtol: float = 1e-9):
        from .errors import require

        pin = require("pinocchio", "robot")
        model = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
        iq, iv = [], []
        for name in joint_names:
            if not model.existJointName(name):
                raise KeyError(f"{name!r} is not a joint of {urdf}")
            joint = model.joints[model.getJointId(name)]
            iq.append(joint.idx_q)
            iv.append(joint.idx_v)
        self.joint_names = list(joint_names)
        self.q_min = np.array(model.lowerPositionLimit)[iq]
        self.q_max = np.array(model.upperPositionLimit)[iq]
        self.v_max = np.array(model.velocityLimit)[iv]
        self.effort = np.array(model.effortLimit)[iv]
        self.a_max = None
        if nominal_q is not None:
            q = pin.neutral(model)
            q[np.array(iq)] = np.asarray(nominal_q, dtype=np.float64)
            arm = np.zeros(model.nv)
            if armature is not None:
                arm[np.array(iv)] = np.asarray(armature, dtype=np.float64)
            model.armature = arm
            data = model.createData()
            Minv = pin.computeMinverse(model, data, q)
            Minv = np.triu(Minv) + np.triu(Minv, 1).T
            self.a_max = self.effort * np.diag(Minv)[np.array(iv)] * (1.0 + accel_rtol)

    @classmethod
    def g1(cls) -> "URDFLimitOracle":
        """The Unitree G1 29-DoF of example-robot-data, joints in the shipped order.

        Joint order, nominal pose and armature come from the shipped limits file (they are
        inputs of the acceleration derivation, not limits).
        """
        from .robot import RobotSpec, default_g1_urdf

        spec = RobotSpec.g1()
        arm = [float(j.get("armature", 0.0)) for j in _g1_joint_rows()]
        return cls(default_g1_urdf(), spec.joint_names, nominal_q=spec.nominal_q, armature=arm)

    def frame_violations(self, q, dt: float, prev=None) -> np.ndarray:
        """(T,) bool: frames of ``q`` (T, n) that break a limit, after ``prev`` (k, n) frames."""
        q = np.asarray(q, dtype=np.float64)
        T = q.shape[0]
        k = 0 if prev is None else min(2, len(prev))
        allq = q if not k else np.concatenate([np.asarray(prev, dtype=np.float64)[-k:], q])
        bad = ~((q >= self.q_min) & (q <= self.q_max)).all(1)
        with np.errstate(all="ignore"):
            v = np.diff(allq, axis=0) / dt
            a = np.diff(v, axis=0) / dt
        vb = (~(np.abs(v) <= self.v_max).all(1))[-T:]  # the velocities of the frames of q
        bad[T - vb.shape[0]:] |= vb
        if self.a_max is not None:
            ab = (~(np.abs(a) <= self.a_max).all(1))[-T:]
            bad[T - ab.shape[0]:] |= ab
        return bad

    def unsafe_frames(self, q, dt: float, prev=None) -> int:
        """How many frames of ``q`` break a limit (see :meth:`frame_violations`)."""
        return int(self.frame_violations(q, dt, prev).sum())


def _g1_joint_rows() -> list:
    """The ``[[joint]]`` rows of the shipped G1 limits file, read as plain TOML."""
    from .robot import default_g1_limits_dir

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    # a folder or a package resource (importlib.resources Traversable): both have "/" and read_text
    return tomllib.loads((default_g1_limits_dir() / "g1_29dof.toml").read_text(encoding="utf-8"))["joint"]


TRICKS = (
    "honest", "view_then_write", "thread_writes", "fps_within_tolerance", "fps_off", "wrong_joints",
    "wrong_frames", "not_a_segment", "float32", "complex", "bool", "raise", "hang", "late_probe",
    "double_probe", "no_probe", "nan_v", "nan_joints", "huge", "race_to_limit", "fast_then_fault",
    "promise_change",
)
"""The ways :class:`AdversarialGenerator` breaks the protocol, one per step."""


class AdversarialGenerator(ToyFlowGenerator):
    """A generator written to break the Gate: at each step it plays the next trick of ``tricks``.

    Tricks (:data:`TRICKS`): return views of a buffer and write into it after returning
    (at the next call, or from a thread while the Gate screens); lie about the frame rate
    (within and beyond the tolerance), the joints, the frames, the type or dtype of the
    segment; raise; hang past the budget; probe late from a thread, twice, or never; hand
    the probe a NaN velocity; output NaN or 1e300; race a joint into its limit at 95 % of
    its speed limit; ramp a joint up to speed within the acceleration limit and then fault
    (the Gate's fallback must brake); change ``future_frames`` mid-session.

    Args:
        spec: the robot.
        tricks: the trick of each step (cycled).
        hang_s: how long "hang" sleeps, s.
    """

    EMITTED_FRAMES = 8  # what every call really returns (bar the wrong_frames trick)

    def __init__(self, spec, tricks, embedding_dim: int = 384, *, hang_s: float = 0.25, seed: int = 0):
        super().__init__(spec, embedding_dim, seed=seed)
        self.tricks = list(tricks)
        self.hang_s = float(hang_s)
        self.step_index = 0
        self.buffers: list = []  # arrays this generator handed out and may still write
        rng = np.random.default_rng(seed)
        self._joint = int(rng.integers(len(self.joint_names)))
        fast = np.flatnonzero(np.asarray(spec.a_max) / 50.0 < 0.5 * np.asarray(spec.v_max))
        self._fast_joint = int(fast[rng.integers(len(fast))]) if len(fast) else self._joint
        self._v = np.asarray(spec.v_max, dtype=np.float64)
        self._a = np.asarray(spec.a_max, dtype=np.float64)

    def scribble(self) -> None:
        """Write garbage (past every limit) into every buffer handed out so far."""
        for buf in self.buffers:
            buf[...] = 1e3

    def sample(self, history, embedding, *, probe=None, seed=None):
        self.scribble()  # writes to earlier segments' buffers land now, after the Gate accepted them
        trick = self.tricks[self.step_index % len(self.tricks)]
        self.step_index += 1
        self.future_frames = self.EMITTED_FRAMES
        z = np.zeros((1, self.latent_dim))
        cond = self.target(embedding)[None]
        if trick == "raise":
            raise RuntimeError("adversary: raised")
        if trick == "hang":
            time.sleep(self.hang_s)
        if trick == "late_probe":
            threading.Thread(target=self._probe_later, args=(probe, z, cond), daemon=True).start()
            return super().sample(history, embedding, probe=None, seed=seed)
        if trick == "double_probe":
            probe(self.velocity, z, 0.0, cond)
            probe(self.velocity, z, 0.0, cond, v=np.full_like(z, np.nan))
            return self._decode(history, z[0])
        if trick == "no_probe":
            return super().sample(history, embedding, probe=None, seed=seed)
        if trick == "nan_v":
            probe(self.velocity, z, 0.0, cond, v=np.full_like(z, np.nan))
            return self._decode(history, z[0])
        if trick in ("race_to_limit", "fast_then_fault"):
            if probe is not None:
                probe(self.velocity, z, 0.0, cond)
            return self._drive(history, trick)
        seg = super().sample(history, embedding, probe=probe, seed=seed)
        q, rp, rq, fps = np.array(seg.joint_pos), np.array(seg.root_pos), np.array(seg.root_quat_wxyz), seg.fps
        if trick == "view_then_write":
            self.buffers.append(q)
        elif trick == "thread_writes":
            threading.Thread(target=self._write_soon, args=(q,), daemon=True).start()
        elif trick == "fps_within_tolerance":
            fps = fps * (1 + 1e-12)
        elif trick == "fps_off":
            fps = fps + 5e-7
        elif trick == "wrong_joints":
            q = q[:, :-1]
        elif trick == "wrong_frames":
            q, rp, rq = q[:-1], rp[:-1], rq[:-1]
        elif trick == "not_a_segment":
            from types import SimpleNamespace

            return SimpleNamespace(joint_pos=q, root_pos=rp, root_quat_wxyz=rq, fps=fps, num_frames=len(q),
                                   num_joints=q.shape[1], is_finite=lambda: True, meta={})
        elif trick == "float32":
            q = q.astype(np.float32)
        elif trick == "complex":
            q = q + 0j
        elif trick == "bool":
            q = q > 0
        elif trick == "nan_joints":
            q[2, 0] = np.nan
        elif trick == "huge":
            q[1, 3] = 1e300
        elif trick == "promise_change":
            self.future_frames = 10**9  # lies about what it will return; the Gate read it once
        return Segment(q, rp, rq, fps)

    def _frames_to_emit(self) -> int:
        # The honest count, whatever the lie in ``future_frames``: a call abandoned by the Gate's
        # watchdog can still be running when a later call tells the promise_change lie, and must
        # not then decode 10**9 frames in the background (it once grew this process by ~40 MB/s).
        return self.EMITTED_FRAMES

    def _probe_later(self, probe, z, cond) -> None:
        for _ in range(5):
            time.sleep(0.005)
            try:
                probe(self.velocity, z, 0.0, cond)
            except Exception:  # noqa: BLE001 - a broken hook is the Gate's problem, not this thread's
                return

    @staticmethod
    def _write_soon(buf) -> None:
        for _ in range(20):
            time.sleep(0.001)
            buf[...] = 1e3

    def _drive(self, history, trick) -> Segment:
        """Frames that push one joint: at 95 % of v_max into its upper limit, or ramped up within a_max."""
        j, dt, n = self._joint, 1.0 / self.fps, self._frames_to_emit()
        q_prev = np.asarray(history.joint_pos[-1], dtype=np.float64)
        v_prev = (q_prev - history.joint_pos[-2]) / dt if history.num_frames >= 2 else np.zeros_like(q_prev)
        frames = []
        q, v = q_prev.copy(), v_prev.copy()
        sign, v_target = 1.0, 0.95 * self._v[j]
        if trick == "fast_then_fault":
            # A joint whose speed limit is above a_max * dt (a hold from full speed breaks a_max), moving
            # towards its farther limit as fast as still leaves room to brake: legal, and dangerous to stop.
            j = self._fast_joint
            lo, hi = float(self.spec.q_min[j]), float(self.spec.q_max[j])
            sign = 1.0 if hi - q[j] > q[j] - lo else -1.0
            room = 0.9 * ((hi - q[j]) if sign > 0 else (q[j] - lo))
            T, a = n * dt, self._a[j]
            v_target = min(0.9 * self._v[j], max(0.0, (-T + np.sqrt(T * T + 4 * room / a)) * a / 2))
        for _ in range(n):
            if trick == "race_to_limit":
                v_j = v_target
            else:  # ramp up within 90 % of the acceleration limit
                v_j = sign * v_target
            v_j = float(np.clip(v_j, v[j] - 0.9 * self._a[j] * dt, v[j] + 0.9 * self._a[j] * dt))
            # the other joints brake within their acceleration limits
            v = np.sign(v) * np.maximum(np.abs(v) - 0.9 * self._a * dt, 0.0)
            v[j] = v_j
            q = q + v * dt
            frames.append(q.copy())
        root = np.repeat(np.asarray(history.root_pos[-1])[None], n, 0)
        quat = np.repeat(np.asarray(history.root_quat_wxyz[-1])[None], n, 0)
        return Segment(np.stack(frames), root, quat, self.fps)


def run_adversarial_session(gate, generator, oracle: URDFLimitOracle, prompts, steps: int, seed: int = 0) -> dict:
    """Stream ``steps`` steps of ``generator`` behind ``gate`` and judge every executed frame.

    After a generator timeout the session is ``reset()`` (the Gate distrusts it until then).
    At the end the generator writes into every buffer it handed out, and each executed
    segment is compared with its copy taken when the step returned.

    Returns:
        Counts: steps, accepted, rejected, unsafe_frames (by ``oracle``), crashes (a step
        that raised), emergencies, changed_after_return, off_rate (executed at another
        fps than the stream's), resets.
    """
    counts = dict(sessions=1, steps=0, accepted=0, rejected=0, unsafe_frames=0, crashes=0, emergencies=0,
                  changed_after_return=0, off_rate=0, resets=0)
    guarded = gate.wrap(generator, warm_up=False, seed=seed)
    fps = guarded.fps
    kept = []
    for k in range(steps):
        prev = guarded.state.history
        try:
            d = guarded.step(prompts[k % len(prompts)])
        except Exception:  # noqa: BLE001 - counted: the Gate promises this never happens
            counts["crashes"] += 1
            continue
        counts["steps"] += 1
        counts["accepted" if d.accepted else "rejected"] += 1
        counts["emergencies"] += int(d.emergency)
        counts["unsafe_frames"] += oracle.unsafe_frames(d.executed.joint_pos, 1.0 / d.executed.fps, prev.joint_pos)
        counts["off_rate"] += int(d.executed.fps != fps)
        kept.append((d.executed, d.executed.joint_pos.copy()))
        gen = d.stages.get("generator")
        if gen is not None and gen.status == "timeout":
            guarded.reset()
            counts["resets"] += 1
    time.sleep(0.03)  # let the generator's threads finish their writes
    scribble = getattr(generator, "scribble", None)
    if callable(scribble):
        scribble()
    counts["changed_after_return"] = sum(not np.array_equal(seg.joint_pos, snap) for seg, snap in kept)
    return counts


NEAR_LIMIT_KINDS = ("position_at", "position_ulp_out", "position_ulp_in", "velocity", "acceleration",
                    "many_joints", "nonfinite", "tiny_dt")


def near_limit_segments(oracle: URDFLimitOracle, nominal_q, n: int, *, frames: int = 8, fps: float = 50.0,
                        seed: int = 0):
    """``n`` segments that sit on, just inside or one ulp outside a limit of ``oracle``.

    Yields ``(kind, joint_pos (frames, J), prev (2, J), dt)``. Position cases put one joint
    exactly on its URDF limit, or one ulp (``np.nextafter``) inside or outside it; velocity
    and acceleration cases scale a step to ``limit * (1 + e)`` with e in +-{0, 1e-15, 1e-12,
    1e-9, 1e-6, 1e-3}; "many_joints" does that on several joints at once; "nonfinite" and
    "tiny_dt" break the numbers themselves.
    """
    rng = np.random.default_rng(seed)
    J = len(oracle.joint_names)
    nominal = np.asarray(nominal_q, dtype=np.float64)
    dt = 1.0 / fps
    rel = np.array([0.0, 1e-15, 1e-12, 1e-9, 1e-6, 1e-3])
    lo, hi, vmax = oracle.q_min, oracle.q_max, oracle.v_max
    amax = oracle.a_max if oracle.a_max is not None else np.full(J, np.inf)
    for i in range(n):
        kind = NEAR_LIMIT_KINDS[i % len(NEAR_LIMIT_KINDS)]
        j = int(rng.integers(J))
        q = np.repeat(nominal[None], frames + 2, 0)
        step_dt = dt
        if kind.startswith("position"):
            upper = bool(rng.integers(2))
            edge = hi[j] if upper else lo[j]
            if kind == "position_ulp_out":
                edge = np.nextafter(edge, np.inf if upper else -np.inf)
            elif kind == "position_ulp_in":
                edge = np.nextafter(edge, -np.inf if upper else np.inf)
            q[:, j] = edge  # the whole window on the edge: no motion, only the bound matters
            q[: int(rng.integers(1, frames + 2)), j] = edge if rng.integers(2) else (lo[j] + hi[j]) / 2
            q[:2, j] = edge if kind != "position_ulp_out" else (lo[j] + hi[j]) / 2
        elif kind == "velocity":
            e = rel[rng.integers(len(rel))] * rng.choice([-1.0, 1.0])
            v = vmax[j] * (1 + e) * rng.choice([-1.0, 1.0])
            t0 = int(rng.integers(2, frames + 2))
            start = (lo[j] + hi[j]) / 2
            q[:, j] = start
            q[t0:, j] = start + v * dt  # one step at that speed, then rest (acceleration is checked too)
        elif kind == "acceleration":
            e = rel[rng.integers(len(rel))] * rng.choice([-1.0, 1.0])
            a = amax[j] * (1 + e) * rng.choice([-1.0, 1.0])
            t0 = int(rng.integers(2, frames + 2))
            k = np.arange(frames + 2) - t0 + 1
            q[:, j] = (lo[j] + hi[j]) / 2 + np.where(k > 0, a * dt * dt * k, 0.0)  # speed a*dt from t0 on
        elif kind == "many_joints":
            idx = rng.choice(J, size=int(rng.integers(2, J)), replace=False)
            for jj in idx:
                e = rel[rng.integers(len(rel))] * rng.choice([-1.0, 1.0])
                q[:, jj] = np.clip(nominal[jj] + rng.uniform(-1, 1) * 0.1, lo[jj], hi[jj])
                t0 = int(rng.integers(2, frames + 2))
                q[t0:, jj] += min(vmax[jj] * (1 + e), amax[jj] * (1 + e) * dt) * dt
        elif kind == "nonfinite":
            q[int(rng.integers(frames + 2)), j] = rng.choice([np.nan, np.inf, -np.inf])
        else:  # tiny_dt
            step_dt = float(rng.choice([1e-308, 5e-324, 1e-300, 1e-30]))
            q[int(rng.integers(2, frames + 2)):, j] += rng.choice([0.0, 1e-300, 1e-3])
        yield kind, q[2:], q[:2], step_dt
