"""Experiment runners: task ids and resume, R-vs-MPJPE windowing, fall AUC/F1, the serial closed loop."""

from __future__ import annotations

import hashlib
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("pyarrow")

from flowguard import experiments as ex  # noqa: E402
from flowguard.errors import ConfigError  # noqa: E402

HERE = str(Path(__file__).resolve().parent)


# --- fakes reached by import strings (module "test_experiments" resolves from this folder) ----
class HashEncoder:
    """Deterministic 384-d unit embeddings from a prompt's hash (no model download)."""

    name, dim = "hash", 384

    def encode(self, prompts):
        out = []
        for p in prompts:
            seed = int(hashlib.sha1(p.encode()).hexdigest()[:8], 16)
            v = np.random.default_rng(seed).standard_normal(self.dim)
            out.append(v / np.linalg.norm(v))
        return np.asarray(out, dtype=np.float32)


def make_encoder():
    return HashEncoder()


def make_toy(variant="reflow"):
    from flowguard.robot import RobotSpec
    from flowguard.testing import ToyFlowGenerator

    return ToyFlowGenerator(RobotSpec.g1(), embedding_dim=384, instability={"reflow": 0.0, "flow": 3.0}.get(variant, 1.0))


def make_gate():
    from flowguard import Gate, InstabilityMonitor, KinematicScreen

    return Gate(semantic=None, instability=InstabilityMonitor(tau_stab=5.0, method="central-diff", num_probes=4, seed=0),
                kinematic=KinematicScreen.for_g1(), encoder=HashEncoder())


FALL_AT = 45


def fake_track(reference):
    """Perfect tracking, then the pelvis drops below 0.3 m at frame FALL_AT (the rollout stops there)."""
    from types import SimpleNamespace

    from flowguard.evaluation import tracking_metrics

    T = reference["joint_pos"].shape[0]
    n = min(T, FALL_AT + 1)
    executed = {k: np.array(reference[k][:n], dtype=float) for k in ("joint_pos", "root_pos", "root_quat_wxyz")}
    if n == FALL_AT + 1:
        executed["root_pos"][FALL_AT, 2] = 0.2
    return SimpleNamespace(metrics=tracking_metrics(executed, reference), executed=executed, reference=reference)


CTX = ex.RunContext(generator="test_experiments:make_toy", tracker="test_experiments:fake_track",
                    gate="test_experiments:make_gate", encoder="test_experiments:make_encoder", app_dir=HERE,
                    num_probes=4, method="central-diff")


# --- task ids and resume ------------------------------------------------------------------------
def test_task_id_is_content_not_label():
    a = ex.RolloutTask("Flow", "flow", False, ((0.0, "walk"),), 0, 100, "ID")
    assert a.task_id == ex.RolloutTask("another label", "flow", False, ((0.0, "walk"),), 0, 100, "OOD").task_id
    for other in (ex.RolloutTask("Flow", "flow", False, ((0.0, "walk"),), 1, 100, "ID"),
                  ex.RolloutTask("Flow", "flow", True, ((0.0, "walk"),), 0, 100, "ID"),
                  ex.RolloutTask("Flow", "guided", False, ((0.0, "walk"),), 0, 100, "ID"),
                  ex.RolloutTask("Flow", "flow", False, ((0.0, "run"),), 0, 100, "ID")):
        assert other.task_id != a.task_id
    assert ex.RolloutTask.from_dict(a.to_dict()) == a


def _row(task, ctx):
    return {"task_id": ex.RolloutTask.from_dict(task).task_id, "error": "", "value": float(task["seed"])}


def test_interrupted_run_resumes_without_redoing_tasks(tmp_path):
    tasks = [ex.RolloutTask("Flow", "flow", False, ((0.0, "walk"),), s, 50, "ID") for s in range(5)]
    store = ex.RolloutStore(tmp_path / "data")
    calls = []

    def interrupted(task, ctx):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the run dies after two finished rollouts
        calls.append(task["seed"])
        return _row(task, ctx)

    with pytest.raises(KeyboardInterrupt):
        ex.execute(tasks, CTX, store, worker=interrupted, progress=False)
    assert store.done_ids() == {t.task_id for t in tasks[:2]}
    assert not list((tmp_path / "data").glob("*.tmp"))
    with pytest.raises(ConfigError, match="--resume"):
        ex.execute(tasks, CTX, store, worker=_row, progress=False)
    redone = []
    info = ex.execute(tasks, CTX, store, resume=True, progress=False,
                      worker=lambda t, c: redone.append(t["seed"]) or _row(t, c))
    assert sorted(redone) == [2, 3, 4] and info["ran"] == 3 and info["skipped"] == 2
    df = store.read([t.task_id for t in tasks])
    assert list(df["value"]) == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_failed_rollouts_are_recorded_and_redone_on_resume(tmp_path):
    tasks = [ex.RolloutTask("Flow", "flow", False, ((0.0, "walk"),), s, 50, "ID") for s in range(3)]
    store = ex.RolloutStore(tmp_path)
    flaky = lambda t, c: {**_row(t, c), "error": "RuntimeError: boom" if t["seed"] == 1 else ""}  # noqa: E731
    info = ex.execute(tasks, CTX, store, worker=flaky, progress=False)
    assert len(info["errors"]) == 1 and len(store.done_ids()) == 2
    again = []
    ex.execute(tasks, CTX, store, resume=True, progress=False, worker=lambda t, c: again.append(t["seed"]) or _row(t, c))
    assert again == [1] and len(store.done_ids()) == 3


def test_fingerprint_follows_the_files_behind_the_import_strings_and_the_gate(tmp_path):
    pkg = tmp_path / "fakepkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("def track(ref):\n    return ref\n")
    (pkg / "weights.bin").write_bytes(b"\x00" * 16)
    (tmp_path / "cal.npz").write_bytes(b"calibration v1")
    (tmp_path / "gate.toml").write_text('[semantic]\ncalibration = "cal.npz"\n')
    ctx = ex.RunContext(generator="fakepkg:track", tracker="fakepkg:track", gate="gate.toml",
                        encoder="minilm", app_dir=str(tmp_path))
    fp = ctx.fingerprint()
    assert fp == ctx.fingerprint() and set(fp) == {"settings", "generator", "tracker", "gate"}
    (pkg / "README.md").write_text("notes")  # docs and result tables are not inputs
    (pkg / "results.csv").write_text("a,b\n1,2\n")
    assert ctx.fingerprint() == fp
    (pkg / "weights.bin").write_bytes(b"\x01" * 16)  # a new checkpoint next to the code
    fp2 = ctx.fingerprint()
    assert fp2["tracker"] != fp["tracker"] and fp2["gate"] == fp["gate"] and fp2["settings"] == fp["settings"]
    (tmp_path / "cal.npz").write_bytes(b"calibration v2")  # a file the Gate TOML names
    fp3 = ctx.fingerprint()
    assert fp3["gate"] != fp2["gate"]
    (tmp_path / "gate.toml").write_text('# a comment\n[semantic]\ncalibration = "cal.npz"\n')
    assert ctx.fingerprint()["gate"] == fp3["gate"]  # comments are not settings
    (tmp_path / "gate.toml").write_text('[semantic]\ncalibration = "cal.npz"\n[instability]\ntau_stab = 0.1\n')
    assert ctx.fingerprint()["gate"] != fp3["gate"]
    other = ex.RunContext(**{**asdict(ctx), "num_probes": 8})
    assert other.fingerprint()["settings"] != fp["settings"]


def test_a_store_refuses_rollouts_of_a_different_system(tmp_path):
    tasks = [ex.RolloutTask("Flow", "flow", False, ((0.0, "walk"),), s, 50, "ID") for s in range(2)]
    store = ex.RolloutStore(tmp_path)
    ex.execute(tasks[:1], CTX, store, worker=_row, progress=False)
    changed = ex.RunContext(**{**asdict(CTX), "num_probes": 8})
    with pytest.raises(ConfigError, match="different settings"):
        ex.execute(tasks, changed, store, resume=True, worker=_row, progress=False)
    info = ex.execute(tasks, CTX, store, resume=True, worker=_row, progress=False)  # the same system resumes
    assert info["ran"] == 1 and info["skipped"] == 1
    (tmp_path / "context.json").write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        ex.execute(tasks, CTX, store, resume=True, worker=_row, progress=False)


def test_duplicate_tasks_run_once(tmp_path):
    t = ex.RolloutTask("A", "flow", False, ((0.0, "walk"),), 0, 50, "ID")
    seen = []
    info = ex.execute([t, ex.RolloutTask("B", "flow", False, ((0.0, "walk"),), 0, 50, "OOD")], CTX,
                      ex.RolloutStore(tmp_path), worker=lambda a, c: seen.append(1) or _row(a, c), progress=False)
    assert seen == [1] and info["ran"] == 1


def test_executor_choice():
    assert ex.choose_executor("auto", 1, None) == "serial"
    assert ex.choose_executor("serial", 4, None) == "serial"
    with pytest.raises(ConfigError):
        ex.choose_executor("threads", 2, None)


# --- windowing ---------------------------------------------------------------------------------------
def test_window_R_is_max_of_overlapping_steps_and_mpjpe_the_window_mean():
    step_R = np.array([0.5, 2.0, 0.1, 7.0, 0.2])  # steps cover frames [0,8), [8,16), [16,24), [24,32), [32,40)
    step_g = -np.arange(5.0)
    err = np.arange(40.0)  # frame t has error t mm
    w = ex.window_table(step_R, err, None, step_g=step_g)
    # windows [0,10) -> steps 0,1; [10,20) -> 1,2; [20,30) -> 2,3; [30,40) -> 3,4
    assert list(w["R"]) == [2.0, 2.0, 7.0, 7.0]
    assert list(w["g_mean"]) == [0.0, -1.0, -2.0, -3.0]
    assert np.allclose(w["mpjpe_mm"], [4.5, 14.5, 24.5, 34.5])
    assert not w["fall_soon"].any()


def test_windows_stop_before_the_fall_and_label_the_horizon():
    step_R = np.ones(20)
    err = np.zeros(57)  # 57 valid frames: the robot fell at frame 57
    w = ex.window_table(step_R, err, 57, horizon=20)
    assert list(w["start"]) == [0, 10, 20, 30, 40]  # the window [50, 60) holds the fall: dropped
    # fall_soon: the fall is < 20 frames after the window's end (ends 10..50 -> 47, 37, 27, 17, 7 frames before)
    assert list(w["fall_soon"]) == [False, False, False, True, True]


def test_windows_need_the_steps_that_made_them():
    w = ex.window_table(np.ones(2), np.zeros(40), None)  # steps cover only 16 frames
    assert list(w["start"]) == [0]


def test_windows_with_uneven_steps():
    # a gated rollout: 8-frame steps, a 25-frame fallback, 8-frame steps
    w = ex.window_table([1.0, 9.0, 2.0, 3.0], np.zeros(49), None, step_frames=[8, 25, 8, 8])
    # frames: step0 [0,8), step1 [8,33), step2 [33,41), step3 [41,49)
    assert list(w["R"]) == [9.0, 9.0, 9.0, 9.0]  # [30,40) still overlaps step1
    w = ex.window_table([1.0, 9.0, 2.0, 3.0, 4.0], np.zeros(60), None, step_frames=[8, 25, 8, 8, 8])
    assert list(w["R"]) == [9.0, 9.0, 9.0, 9.0, 4.0]  # [40,50) overlaps steps 2-4


# --- AUC and F1 --------------------------------------------------------------------------------------
def test_fall_auc_and_f1_on_a_synthetic_case():
    rng = np.random.default_rng(0)
    safe = rng.uniform(0.0, 4.0, 200)
    risky = rng.uniform(6.0, 10.0, 50)
    s, y = np.r_[safe, risky], np.r_[np.zeros(200, bool), np.ones(50, bool)]
    assert ex.fall_auc(s, y) == pytest.approx(1.0)
    assert ex.fall_auc(-s, y) == pytest.approx(0.0)  # a flipped sign shows, not a coin flip
    tau, f1 = ex.f1_tau(s, y)
    assert f1 == pytest.approx(1.0) and tau == pytest.approx(risky.min())
    assert np.isnan(ex.fall_auc(s, np.zeros_like(y)))  # one class only
    # R = inf (a non-finite field) counts as the riskiest score, not as missing
    assert ex.fall_auc([0.1, 0.2, np.inf], [False, False, True]) == pytest.approx(1.0)


def test_stage2_analysis_on_hand_built_rollouts():
    rows = []
    for seed in range(2):
        for group, r, fall in (("ID", 0.5, -1), ("OOD", 8.0, 35)):
            n = 40 if fall < 0 else fall
            rows.append({"task_id": f"{group}{seed}", "arm": "x", "group": group, "seed": seed, "error": "",
                         "fall_frame": fall, "fell": fall >= 0, "step_R": [r] * 5, "step_g_mean": [r / 2] * 5, "step_frames": [8] * 5,
                         "frame_mpjpe_mm": [10.0 * r] * n})
    res = ex.stage2_analysis(pd.DataFrame(rows), horizon=50)
    q = res["quintiles"]
    assert set(q["group"]) == {"ID", "OOD"} and q["count"].sum() == len(res["windows"]) == 2 * (4 + 3)
    roll = res["auc"][(res["auc"]["unit"] == "rollout") & (res["auc"]["group"] == "all") & (res["auc"]["score"] == "max_R")]
    assert roll["AUC"].item() == pytest.approx(1.0)
    tau = res["tau"][res["tau"]["unit"] == "window"].set_index("seed")["tau_star"]
    assert tau["0"] == tau["1"] == tau["pooled"] == pytest.approx(8.0)
    assert tau["spread (std over seeds)"] == pytest.approx(0.0)


# --- the serial closed loop on a toy generator and a fake tracker ---------------------------------------
def test_serial_executor_closed_loop(tmp_path):
    tasks = (ex.executability_tasks(["walk forward", "wave"], 1, 60, arms=["Flow", "+Guid.&Reflow", "+Guid.&Reflow + Gate"])
             + ex.gate_tasks(["walk forward"], ["levitate"], 1, 60))
    store = ex.RolloutStore(tmp_path)
    info = ex.execute(tasks, CTX, store, progress=False)
    assert info["executor"] == "serial" and not info["errors"], info["errors"]
    df = store.read([t.task_id for t in tasks])
    assert len(df) == len({t.task_id for t in tasks})
    assert (df["fall_frame"] == FALL_AT).all() and not df["success"].any()
    assert all(len(f) == FALL_AT for f in df["frame_mpjpe_mm"])  # valid frames only
    assert np.allclose(np.concatenate(df["frame_mpjpe_mm"].to_list()), 0.0, atol=1e-9)  # perfect track
    ungated = df[~df["gated"]]
    assert all(len(r) == 8 for r in ungated["step_R"])  # 60 frames = 8 steps of 8
    assert all(sum(f) >= 60 for f in df["step_frames"])  # a Gate's fallback steps may be longer
    assert np.isfinite(np.concatenate(ungated["step_R"].to_list())).all()
    table = ex.summarize_arms(df)
    assert set(table["arm"]) == {"Flow", "+Guid.&Reflow", "+Guid.&Reflow + Gate"}
    # resuming the finished run does nothing
    assert ex.execute(tasks, CTX, store, resume=True, progress=False)["ran"] == 0


def test_rollout_failure_is_a_row_not_an_exception():
    ctx = asdict(CTX) | {"tracker": "test_experiments:no_such_tracker"}
    row = ex.run_rollout(ex.executability_tasks(["walk"], 1, 16, arms=["Flow"])[0].to_dict(), ctx)
    assert "no_such_tracker" in row["error"]
