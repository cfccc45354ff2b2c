"""flowguard.eval.runner: executors, resume after an interruption, duplicates run once."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pyarrow")

from flowguard.errors import ConfigError  # noqa: E402
from flowguard.eval.components import Component  # noqa: E402
from flowguard.eval.context import RunContext  # noqa: E402
from flowguard.eval.plan import Arm  # noqa: E402
from flowguard.eval.runner import choose_executor, execute  # noqa: E402
from flowguard.eval.store import RolloutStore  # noqa: E402
from flowguard.eval.tasks import RolloutTask, task  # noqa: E402

HERE = str(Path(__file__).resolve().parent)
CTX = RunContext(tracker="eval_fakes:FallingTracker", gate="eval_fakes:make_gate", encoder="eval_fakes:make_encoder",
                 app_dir=HERE, num_probes=4, method="central-diff")
ARM = Arm("toy", Component.of("flowguard.testing:ToyFlowGenerator"))


def _tasks(n):
    return [task(ARM, ((0.0, "walk"),), s, 50, "ID") for s in range(n)]


def _row(t, ctx):
    return {"task_id": RolloutTask.from_dict(t).task_id, "error": "", "value": float(t["seed"])}


def test_interrupted_run_resumes_without_redoing_tasks(tmp_path):
    tasks = _tasks(5)
    store = RolloutStore(tmp_path / "data")
    calls = []

    def interrupted(t, ctx):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the run dies after two finished rollouts
        calls.append(t["seed"])
        return _row(t, ctx)

    with pytest.raises(KeyboardInterrupt):
        execute(tasks, CTX, store, worker=interrupted, progress=False)
    assert store.done_ids() == {t.task_id for t in tasks[:2]}
    assert not list((tmp_path / "data").glob("*.tmp"))
    with pytest.raises(ConfigError, match="--resume"):
        execute(tasks, CTX, store, worker=_row, progress=False)
    redone = []
    info = execute(tasks, CTX, store, resume=True, progress=False, worker=lambda t, c: redone.append(t["seed"]) or _row(t, c))
    assert sorted(redone) == [2, 3, 4] and info["ran"] == 3 and info["skipped"] == 2
    assert list(store.read([t.task_id for t in tasks])["value"]) == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_failed_rollouts_are_reported_and_redone_on_resume(tmp_path):
    tasks = _tasks(3)
    store = RolloutStore(tmp_path)
    flaky = lambda t, c: {**_row(t, c), "error": "RuntimeError: boom" if t["seed"] == 1 else ""}  # noqa: E731
    info = execute(tasks, CTX, store, worker=flaky, progress=False)
    assert len(info["errors"]) == 1 and "boom" in info["errors"][0] and len(store.done_ids()) == 2
    again = []
    execute(tasks, CTX, store, resume=True, progress=False, worker=lambda t, c: again.append(t["seed"]) or _row(t, c))
    assert again == [1] and len(store.done_ids()) == 3


def test_a_store_refuses_rollouts_of_a_different_system(tmp_path):
    from dataclasses import replace

    tasks = _tasks(2)
    store = RolloutStore(tmp_path)
    execute(tasks[:1], CTX, store, worker=_row, progress=False)
    with pytest.raises(ConfigError, match="different settings"):
        execute(tasks, replace(CTX, num_probes=8), store, resume=True, worker=_row, progress=False)
    info = execute(tasks, CTX, store, resume=True, worker=_row, progress=False)  # the same system resumes
    assert info["ran"] == 1 and info["skipped"] == 1


def test_duplicate_tasks_run_once(tmp_path):
    a = task(ARM, ((0.0, "walk"),), 0, 50, "ID")
    b = task(Arm("B", ARM.generator), ((0.0, "walk"),), 0, 50, "OOD")
    seen = []
    info = execute([a, b], CTX, RolloutStore(tmp_path), worker=lambda t, c: seen.append(1) or _row(t, c), progress=False)
    assert seen == [1] and info["ran"] == 1


def test_executor_choice():
    assert choose_executor("auto", 1, None) == "serial"
    assert choose_executor("serial", 4, None) == "serial"
    with pytest.raises(ConfigError):
        choose_executor("threads", 2, None)
