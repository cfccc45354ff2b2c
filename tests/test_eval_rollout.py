"""flowguard.eval.rollout: the closed loop, serially, on the toy generator and a fake tracker."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("pinocchio")

from eval_fakes import FALL_AT  # noqa: E402
from flowguard.eval import analysis  # noqa: E402
from flowguard.eval.components import Component  # noqa: E402
from flowguard.eval.context import RunContext  # noqa: E402
from flowguard.eval.plan import Arm  # noqa: E402
from flowguard.eval.rollout import generator_of, initial_history, run_rollout  # noqa: E402
from flowguard.eval.runner import execute  # noqa: E402
from flowguard.eval.store import RolloutStore  # noqa: E402
from flowguard.eval.tasks import executability_tasks, gate_tasks, task  # noqa: E402

HERE = str(Path(__file__).resolve().parent)
TOY = Component.of("flowguard.testing:ToyFlowGenerator", {"instability": 1.0})
CTX = RunContext(tracker="eval_fakes:FallingTracker", gate="eval_fakes:make_gate", encoder="eval_fakes:make_encoder",
                 generators=((TOY.target, TOY.kwargs_json),), app_dir=HERE, num_probes=4, method="central-diff")


def test_serial_executor_closed_loop(tmp_path):
    ungated, gated = Arm("toy", TOY), Arm("toy + Gate", TOY, gated=True)
    tasks = executability_tasks([ungated, gated], ["walk forward", "wave"], 1, 60) + \
        gate_tasks(ungated, gated, ["walk forward"], ["levitate"], 1, 60)
    store = RolloutStore(tmp_path)
    info = execute(tasks, CTX, store, progress=False)
    assert info["executor"] == "serial" and not info["errors"], info["errors"]
    df = store.read([t.task_id for t in tasks])
    assert len(df) == len({t.task_id for t in tasks})
    assert (df["fall_frame"] == FALL_AT).all() and not df["success"].any()
    assert all(len(f) == FALL_AT for f in df["frame_mpjpe_mm"])  # valid frames only
    assert np.allclose(np.concatenate(df["frame_mpjpe_mm"].to_list()), 0.0, atol=1e-9)  # perfect track
    free = df[~df["gated"]]
    assert all(len(r) == 8 for r in free["step_R"])  # 60 frames = 8 steps of 8
    assert all(sum(f) >= 60 for f in df["step_frames"])  # a Gate's fallback steps may be longer
    assert np.isfinite(np.concatenate(free["step_R"].to_list())).all()
    df["arm"] = df["task_id"].map({t.task_id: t.arm for t in tasks})
    assert set(analysis.summarize_arms(df)["arm"]) == {"toy", "toy + Gate"}
    assert execute(tasks, CTX, store, resume=True, progress=False)["ran"] == 0  # resuming a finished run does nothing


def test_same_seed_gives_the_same_rollout():
    t = task(Arm("toy", TOY), ((0.0, "walk forward"),), 3, 40, "ID").to_dict()
    a, b = run_rollout(t, CTX.to_dict()), run_rollout(t, CTX.to_dict())
    assert a["error"] == "" and a["step_R"] == b["step_R"] and a["frame_mpjpe_mm"] == b["frame_mpjpe_mm"]
    other = run_rollout({**t, "seed": 4}, CTX.to_dict())
    assert other["step_R"] != a["step_R"]


def test_rollout_failure_is_a_row_not_an_exception():
    t = task(Arm("toy", TOY), ((0.0, "walk"),), 0, 16, "ID").to_dict()
    row = run_rollout(t, replace(CTX, tracker="eval_fakes:no_such_tracker").to_dict())
    assert "no_such_tracker" in row["error"]
    row = run_rollout(t, replace(CTX, tracker="eval_fakes:NotATracker").to_dict())
    assert "reset" in row["error"] and "ConfigError" in row["error"]
    bad_kwargs = task(Arm("toy", Component.of(TOY.target, {"variant": "reflow"})), ((0.0, "walk"),), 0, 16, "ID")
    assert "variant" in run_rollout(bad_kwargs.to_dict(), CTX.to_dict())["error"]


def test_a_generator_without_initial_history_starts_from_the_robot_nominal_pose():
    from flowguard.robots import get_robot

    gen = generator_of(Component.of("eval_fakes:NoHistoryToy"), HERE)
    h = initial_history(gen, "g1")
    spec = get_robot("g1")
    assert h.num_frames == 3 and np.allclose(h.joint_pos, spec.nominal_q)
    assert np.allclose(h.root_pos[:, 2], spec.nominal_root_pos[2])
    row = run_rollout(task(Arm("nh", Component.of("eval_fakes:NoHistoryToy")), ((0.0, "walk"),), 0, 24, "ID").to_dict(),
                      CTX.to_dict())
    assert row["error"] == "" and row["n_steps"] == 3


def test_every_ungated_rollout_begins_a_stream_of_the_shared_generator():
    """The harness shares one generator among a process's rollouts: each begins with ``start_stream()``,
    so a stateful generator (one that counts time since its prompt began) does not carry one rollout into
    the next."""
    counting = Component.of("eval_fakes:StreamCountingToy")
    gen = generator_of(counting, HERE)
    before = len(gen.started_after)
    t = task(Arm("counting toy", counting), ((0.0, "walk forward"),), 0, 24, "ID").to_dict()
    for _ in range(2):
        assert run_rollout(t, CTX.to_dict())["error"] == ""
    assert len(gen.started_after) == before + 2
    assert gen.started_after[-1] - gen.started_after[-2] == 3  # 24 frames = 3 samples between the two starts
