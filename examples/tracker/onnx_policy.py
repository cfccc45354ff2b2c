"""A user's RL tracking policy (ONNX, run by onnxruntime) in place of the QP tracker.

Two classes with the QP tracker's two interfaces, so the policy can replace it in every
experiment:

* :class:`OnnxPolicyTracker`: the streaming ``reset(q0)`` / ``step(frame) -> TrackerState``
  of :class:`examples.tracker.tracker.Tracker` (``flowguard demo --sim``, the ``[tracker]``
  table of ``examples/gate.toml``)::

      [tracker]
      factory = "examples.tracker.onnx_policy:OnnxPolicyTracker"
      kwargs = { policy = "my_tracker.onnx", action_scale = 0.25 }

* :class:`OnnxHarnessTracker`: the harness's ``reset(reference)`` / ``step()`` / ``result()``
  (:class:`flowguard.eval.tracker.Tracker`, like :class:`.closed_loop.MujocoTracker`)::

      flowguard evaluate ... --tracker examples.tracker.onnx_policy:OnnxHarnessTracker \\
          --tracker-kwargs '{"policy": "my_tracker.onnx"}'

**Contract** (the same MuJoCo G1 as the QP tracker, :mod:`.sim`; joints in
:func:`.sim.joint_names` order, i.e. the clips' column order):

* The policy runs at **50 Hz**, once per reference frame; the joint PD runs at **500 Hz**
  (10 physics steps per frame) with the BeyondMimic gains of
  :func:`.controller.low_level_gains` (10 Hz bandwidth), torques clipped at the URDF
  effort limits (unchanged from the QP tracker).
* Input: one float32 tensor ``(1, OBS_DIM)`` (a dynamic batch axis is accepted), the
  concatenation of :data:`OBS_LAYOUT`, in this order:

  ================== ==== ========================================================
  name               size meaning (units)
  ================== ==== ========================================================
  base_ang_vel        3   pelvis angular velocity in the pelvis frame (rad/s)
  projected_gravity   3   world gravity direction (unit) in the pelvis frame
  joint_pos_rel      29   joint positions minus the default pose (rad)
  joint_vel          29   joint velocities (rad/s)
  last_action        29   the previous action (zeros after reset)
  ref_joint_pos_rel  29   this frame's reference joint positions minus the default (rad)
  ref_joint_vel      29   reference joint velocity, backward difference at 50 Hz (rad/s)
  ref_root_pos_b      3   reference pelvis position minus the robot's, pelvis frame (m)
  ref_root_rot_b      6   first two columns of R_pelvis^T R_ref_pelvis, row-major (3, 2)
  ================== ==== ========================================================

  The default pose is :func:`.reference.nominal_joint_pos` (flowguard's G1 nominal pose).
  Reference frames are ground-aligned as for the QP tracker (the lowest sole of the first
  frame on the floor).
* Output: the first output, float32 ``(1, 29)``: joint position targets as offsets from
  the default pose in units of ``action_scale`` rad: ``q_des = default + action_scale * a``
  (velocity target 0).

A model whose input or output shape breaks this contract is a
:class:`flowguard.errors.ConfigError` when the tracker is built; a non-finite action at run
time is an :class:`flowguard.errors.InputValidationError`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flowguard.errors import ConfigError, InputValidationError, MissingDependencyError

from . import reference as refmod
from . import sim
from .controller import low_level_gains
from .tracker import FALL_HEIGHT, PHYSICS_PER_FRAME, ACT_CONTACT_HEIGHT, TrackerState

OBS_LAYOUT = (
    ("base_ang_vel", 3), ("projected_gravity", 3), ("joint_pos_rel", 29), ("joint_vel", 29),
    ("last_action", 29), ("ref_joint_pos_rel", 29), ("ref_joint_vel", 29),
    ("ref_root_pos_b", 3), ("ref_root_rot_b", 6),
)
OBS_DIM = sum(n for _, n in OBS_LAYOUT)  # 160
ACTION_DIM = sim.N_JOINTS
POLICY_HZ = 50.0


def obs_slices() -> dict[str, slice]:
    """Where each named part of :data:`OBS_LAYOUT` sits in the observation vector."""
    out, i = {}, 0
    for name, n in OBS_LAYOUT:
        out[name] = slice(i, i + n)
        i += n
    return out


def _static_dim(shape, axis: int):
    d = shape[axis] if len(shape) > axis else None
    return d if isinstance(d, int) else None  # symbolic (dynamic) dims are str or None


class OnnxPolicyTracker:
    """Streaming tracker driven by an ONNX policy: ``reset(q0)``, then ``step(frame)`` at 50 Hz.

    Args:
        policy: path of the ``.onnx`` model (contract in the module docstring).
        action_scale: rad per unit of action.
        default_pose: (29,) rad, the pose actions are offsets from (default: the G1 nominal pose).
    """

    def __init__(self, policy: str | Path, action_scale: float = 0.25, default_pose=None):
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise MissingDependencyError("OnnxPolicyTracker needs onnxruntime: pip install onnxruntime") from e
        import mujoco
        import pinocchio as pin

        path = Path(policy)
        if not path.is_file():
            raise ConfigError(f"ONNX policy {path} not found")
        try:
            self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
            raise ConfigError(f"ONNX policy {path} cannot be loaded: {type(e).__name__}: {e}") from e
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1:
            raise ConfigError(f"ONNX policy {path} must have exactly one input (the observation); it has {len(inputs)}")
        shp_in, shp_out = list(inputs[0].shape), list(outputs[0].shape)
        if len(shp_in) != 2 or _static_dim(shp_in, 1) != OBS_DIM:
            raise ConfigError(f"ONNX policy {path}: input shape must be (batch, {OBS_DIM}); got {shp_in}")
        if len(shp_out) != 2 or _static_dim(shp_out, 1) != ACTION_DIM:
            raise ConfigError(f"ONNX policy {path}: output shape must be (batch, {ACTION_DIM}); got {shp_out}")
        if not np.isfinite(action_scale) or action_scale <= 0:
            raise ConfigError(f"action_scale must be a positive number of rad; got {action_scale}")
        self.input_name = inputs[0].name
        self.output_name = outputs[0].name
        self.action_scale = float(action_scale)
        self.default_pose = np.asarray(refmod.nominal_joint_pos() if default_pose is None else default_pose, dtype=np.float64)
        if self.default_pose.shape != (ACTION_DIM,) or not np.all(np.isfinite(self.default_pose)):
            raise ConfigError(f"default_pose must be {ACTION_DIM} finite angles; got shape {self.default_pose.shape}")
        self.mujoco, self.pin = mujoco, pin
        self.mj_model = sim.build_mujoco()
        self.mj_data = mujoco.MjData(self.mj_model)
        self.pin_model = sim.build_pinocchio()
        self.pin_data = self.pin_model.createData()
        self.foot_ids = [self.pin_model.getFrameId(n) for n in sim.FOOT_FRAMES]
        self.kp, self.kd = low_level_gains()
        self.tau_lim = sim.effort_limits()
        self.z_offset = 0.0

    # -- the streaming interface of examples.tracker.tracker.Tracker ---------
    def reset(self, q0, ground_align: bool = True) -> TrackerState:
        """Place the robot at rest at ``q0`` ((36,) root_pos, root_quat_wxyz, joint_pos, or a frame dict)."""
        from .tracker import Tracker

        qpos = Tracker._frame_qpos(q0)
        self.z_offset = 0.0
        if ground_align:
            self.z_offset = -self._sole_min(qpos)
            qpos[2] += self.z_offset
        d = self.mj_data
        self.mujoco.mj_resetData(self.mj_model, d)
        d.qpos[:] = qpos
        self.mujoco.mj_forward(self.mj_model, d)
        self.frame = -1
        self.last_action = np.zeros(ACTION_DIM)
        self.prev_ref = None
        self.fallen = False
        return self._state(0.0)

    def step(self, ref_frame) -> TrackerState:
        """Run the policy on one 50 Hz reference frame, then 10 PD physics steps on its targets."""
        from .tracker import Tracker

        ref = Tracker._frame_qpos(ref_frame)
        ref[2] += self.z_offset
        obs = self.observation(ref)
        self.prev_ref = ref
        out = self.session.run([self.output_name], {self.input_name: obs[None].astype(np.float32)})[0]
        action = np.asarray(out, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise InputValidationError(f"the ONNX policy returned {np.shape(out)} / non-finite values; need {ACTION_DIM} finite numbers")
        self.last_action = action
        q_des = self.default_pose + self.action_scale * action
        m, d = self.mj_model, self.mj_data
        sat = 0
        for _ in range(PHYSICS_PER_FRAME):
            tau = self.kp * (q_des - d.qpos[7:]) - self.kd * d.qvel[6:]
            sat += int(np.sum(np.abs(tau) >= self.tau_lim))
            d.ctrl[:] = np.clip(tau, -self.tau_lim, self.tau_lim)
            self.mujoco.mj_step(m, d)
        self.frame += 1
        self.fallen = self.fallen or d.qpos[2] < FALL_HEIGHT or not np.all(np.isfinite(d.qpos))
        return self._state(sat / (PHYSICS_PER_FRAME * ACTION_DIM))

    def observation(self, ref_qpos: np.ndarray) -> np.ndarray:
        """(OBS_DIM,) float64 observation of the current state against one (36,) reference frame."""
        d = self.mj_data
        R = sim._quat_wxyz_to_mat(d.qpos[3:7])
        R_ref = sim._quat_wxyz_to_mat(ref_qpos[3:7] / np.linalg.norm(ref_qpos[3:7]))
        prev = self.prev_ref if self.prev_ref is not None else ref_qpos
        parts = {
            "base_ang_vel": d.qvel[3:6],  # MuJoCo's free-joint angular velocity is in the body frame
            "projected_gravity": R.T @ np.array([0.0, 0.0, -1.0]),
            "joint_pos_rel": d.qpos[7:] - self.default_pose,
            "joint_vel": d.qvel[6:],
            "last_action": self.last_action,
            "ref_joint_pos_rel": ref_qpos[7:] - self.default_pose,
            "ref_joint_vel": (ref_qpos[7:] - prev[7:]) * POLICY_HZ,
            "ref_root_pos_b": R.T @ (ref_qpos[:3] - d.qpos[:3]),
            "ref_root_rot_b": (R.T @ R_ref)[:, :2].reshape(-1),
        }
        return np.concatenate([np.asarray(parts[name], dtype=np.float64).reshape(n) for name, n in OBS_LAYOUT])

    # -- internals -----------------------------------------------------------
    def _sole_min(self, qpos) -> float:
        self.pin.framesForwardKinematics(self.pin_model, self.pin_data, sim.mj_to_pin_q(qpos))
        return float(min(self._sole_heights(self.pin_data)))

    def _sole_heights(self, data) -> list[float]:
        out = []
        for fid in self.foot_ids:
            M = data.oMf[fid]
            out.append(float(np.min((M.rotation @ sim.SOLE_POINTS.T)[2] + M.translation[2])))
        return out

    def _state(self, sat: float) -> TrackerState:
        d = self.mj_data
        self.pin.framesForwardKinematics(self.pin_model, self.pin_data, sim.mj_to_pin_q(d.qpos))
        contact = np.array(self._sole_heights(self.pin_data)) < ACT_CONTACT_HEIGHT
        return TrackerState(q=d.qpos.copy(), qvel=d.qvel.copy(), frame=self.frame, fallen=bool(self.fallen),
                            saturation=float(sat), qp_failures=0, contact=contact)


class OnnxHarnessTracker:
    """The harness's tracker (:class:`flowguard.eval.tracker.Tracker`) around :class:`OnnxPolicyTracker`.

    Same preprocessing as :class:`.closed_loop.MujocoTracker` (50 fps resampling, ground
    alignment, a fresh rollout per ``reset``, stop at the first fallen frame).

    Args:
        policy, action_scale, default_pose: as :class:`OnnxPolicyTracker`.
        ground_align: shift the reference so its feet touch the floor.
    """

    def __init__(self, policy: str, action_scale: float = 0.25, default_pose=None, ground_align: bool = True):
        from .closed_loop import MujocoTracker

        self._inner = MujocoTracker(ground_align=ground_align)
        policy_tracker = OnnxPolicyTracker(policy, action_scale, default_pose)  # validates the model now
        self._inner.make_tracker = lambda: policy_tracker

    def reset(self, reference) -> None:
        self._inner.reset(reference)

    def step(self) -> bool:
        return self._inner.step()

    def result(self):
        return self._inner.result()
