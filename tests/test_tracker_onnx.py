"""EXAMPLE test (examples/tracker/onnx_policy.py): an ONNX policy exported from torch drives the G1 in MuJoCo.

The policies are exported in the test itself (tmp_path) and run by onnxruntime.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("pinocchio")
pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")

from examples.tracker import reference as R  # noqa: E402
from examples.tracker import sim  # noqa: E402
from examples.tracker.onnx_policy import ACTION_DIM, OBS_DIM, OnnxHarnessTracker, OnnxPolicyTracker, obs_slices  # noqa: E402
from flowguard.errors import ConfigError  # noqa: E402
from flowguard.eval.tracker import Tracker as HarnessTracker  # noqa: E402
from flowguard.eval.tracker import run_tracker  # noqa: E402

JOINT = "left_elbow_joint"
OFFSET = 0.5  # rad


def _export(path, n_in=OBS_DIM, n_out=ACTION_DIM, bias=None):
    """A linear policy with zero weights: it outputs ``bias`` whatever it observes."""
    net = torch.nn.Linear(n_in, n_out)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.copy_(torch.as_tensor(np.zeros(n_out) if bias is None else bias, dtype=torch.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice (no onnxscript here)
        torch.onnx.export(net, (torch.zeros(1, n_in),), str(path), input_names=["obs"], output_names=["action"], dynamo=False)
    return path


def _nominal_frame():
    ref = R.nominal_reference(1.0)
    return np.concatenate([ref["root_pos"][0], ref["root_quat_wxyz"][0], ref["joint_pos"][0]])


def _elbow_after(policy_path, frames=25):
    tr = OnnxPolicyTracker(policy_path, action_scale=1.0)
    frame = _nominal_frame()
    tr.reset(frame)
    for _ in range(frames):
        st = tr.step(frame)
    j = sim.joint_names().index(JOINT)
    return float(st.q[7 + j] - tr.default_pose[j]), st


def test_the_policy_output_drives_the_motor(tmp_path):
    j = sim.joint_names().index(JOINT)
    bias = np.zeros(ACTION_DIM)
    bias[j] = OFFSET
    moved, st = _elbow_after(_export(tmp_path / "offset.onnx", bias=bias))
    still, _ = _elbow_after(_export(tmp_path / "zero.onnx"))
    # PD on the target: gravity on the forearm leaves ~0.09 rad of sag either way, so the
    # policy's offset shows as the difference between the two rollouts.
    assert moved - still == pytest.approx(OFFSET, abs=0.05)
    assert abs(still) < 0.15
    assert st.q.shape == (36,) and st.qvel.shape == (35,) and st.qp_failures == 0


def test_observation_follows_the_contract(tmp_path):
    tr = OnnxPolicyTracker(_export(tmp_path / "zero.onnx"))
    frame = _nominal_frame()
    tr.reset(frame)
    ref = frame.copy()
    ref[2] += tr.z_offset
    ref[7 + 3] += 0.2  # the reference bends the left knee 0.2 rad more
    ref[0] += 0.1  # and stands 10 cm ahead
    obs = tr.observation(ref)
    s = obs_slices()
    assert obs.shape == (OBS_DIM,)
    np.testing.assert_allclose(obs[s["projected_gravity"]], [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(obs[s["ref_joint_pos_rel"]] - obs[s["joint_pos_rel"]], np.eye(29)[3] * 0.2, atol=1e-9)
    np.testing.assert_allclose(obs[s["ref_root_pos_b"]], [0.1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(obs[s["ref_root_rot_b"]], np.eye(3)[:, :2].reshape(-1), atol=1e-9)
    np.testing.assert_allclose(obs[s["last_action"]], 0.0)


@pytest.mark.parametrize("n_in,n_out", [(10, ACTION_DIM), (OBS_DIM, 7)])
def test_a_wrong_shaped_model_is_a_config_error(tmp_path, n_in, n_out):
    with pytest.raises(ConfigError, match="shape"):
        OnnxPolicyTracker(_export(tmp_path / "bad.onnx", n_in=n_in, n_out=n_out))


def test_missing_or_broken_model_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        OnnxPolicyTracker(tmp_path / "none.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ConfigError, match="cannot be loaded"):
        OnnxPolicyTracker(tmp_path / "junk.onnx")


def test_harness_tracker_runs_the_policy(tmp_path):
    tr = OnnxHarnessTracker(str(_export(tmp_path / "zero.onnx")))
    assert isinstance(tr, HarnessTracker)
    ref = R.nominal_reference(0.2)
    out = run_tracker(tr, ref)
    assert out.executed["joint_pos"].shape == (10, 29) and out.saturation.shape == (10,)


def test_gate_toml_tracker_table_builds_the_policy_tracker(tmp_path):
    from flowguard.sim.tracking import Tracker as StreamingTracker
    from flowguard.sim.tracking import load_tracker

    path = _export(tmp_path / "zero.onnx")
    tr = load_tracker({"factory": "examples.tracker.onnx_policy:OnnxPolicyTracker", "kwargs": {"policy": str(path)}},
                      app_dir=Path(__file__).resolve().parents[1])
    assert isinstance(tr, StreamingTracker) and isinstance(tr, OnnxPolicyTracker)
    frame = _nominal_frame()
    tr.reset(frame)
    assert tr.step(frame).q.shape == (36,)
