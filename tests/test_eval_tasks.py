"""flowguard.eval.tasks: content-addressed task ids, prompt picking, the experiments' task lists."""

from __future__ import annotations

import pytest

from flowguard.errors import InputValidationError
from flowguard.eval.components import Component
from flowguard.eval.plan import Arm
from flowguard.eval.tasks import RolloutTask, executability_tasks, gate_tasks, pick_prompts, stage2_tasks, task

TOY = Component.of("flowguard.testing:ToyFlowGenerator")
A = Arm("toy", TOY)


def test_task_id_is_content_not_label():
    a = task(A, ((0.0, "walk"),), 0, 100, "ID")
    relabelled = task(Arm("another label", TOY), ((0.0, "walk"),), 0, 100, "OOD")
    assert a.task_id == relabelled.task_id
    others = [task(A, ((0.0, "walk"),), 1, 100, "ID"), task(Arm("toy", TOY, gated=True), ((0.0, "walk"),), 0, 100, "ID"),
              task(Arm("toy", Component.of(TOY.target, {"instability": 1.0})), ((0.0, "walk"),), 0, 100, "ID"),
              task(A, ((0.0, "run"),), 0, 100, "ID"), task(A, ((0.0, "walk"),), 0, 101, "ID")]
    assert len({o.task_id for o in others} | {a.task_id}) == 6
    assert RolloutTask.from_dict(a.to_dict()) == a


def test_kwargs_order_does_not_change_the_task():
    one = Component.of("m:f", {"a": 1, "b": 2})
    two = Component.of("m:f", {"b": 2, "a": 1})
    assert task(Arm("x", one), ((0.0, "walk"),), 0, 10, "ID").task_id == task(Arm("y", two), ((0.0, "walk"),), 0, 10, "ID").task_id


def test_pick_prompts_spreads_over_the_file_and_rejects_empty():
    assert pick_prompts([f"p{i}" for i in range(10)], 3) == ["p0", "p4", "p9"]  # linspace 0, 4.5, 9 rounded half-even
    assert pick_prompts(["a", " ", "b"], 5) == ["a", "b"]
    with pytest.raises(InputValidationError):
        pick_prompts([" "], 2)


def test_experiment_task_lists():
    gated = Arm("toy + Gate", TOY, gated=True)
    ex = executability_tasks([A, gated], ["walk", "wave"], 2, 50)
    assert len(ex) == 8 and {t.group for t in ex} == {"ID"}
    s2 = stage2_tasks(A, ["walk"], ["backflip", "cartwheel"], 2, 50)
    assert [t.group for t in s2].count("OOD") == 4 and not any(t.gated for t in s2)
    with pytest.raises(InputValidationError, match="ungated"):
        stage2_tasks(gated, ["walk"], ["flip"], 1, 50)
    g = gate_tasks(A, gated, ["walk", "wave"], ["flip", "levitate"], 1, 150)
    assert len(g) == 4 and [t.gated for t in g] == [False, True, False, True]
    assert g[0].schedule == ((0.0, "walk"), (1.0, "flip"), (2.0, "wave"))  # thirds of a 3 s session


def test_experiments_start_at_first_seed_and_refuse_bad_seeds(capsys):
    """``first_seed`` (``flowguard evaluate --first-seed``) moves every experiment's base seeds and nothing else."""
    from flowguard.cli import main
    from flowguard.eval.tasks import seed_range

    gated = Arm("toy + Gate", TOY, gated=True)
    assert list(seed_range(3, 100)) == [100, 101, 102] and list(seed_range(2)) == [0, 1]
    ex = executability_tasks([A], ["walk"], 3, 50, first_seed=100)
    assert [t.seed for t in ex] == [100, 101, 102]
    assert [t.seed for t in executability_tasks([A], ["walk"], 2, 50)] == [0, 1]  # the default: as before
    assert {t.seed for t in stage2_tasks(A, ["walk"], ["flip"], 2, 50, first_seed=7)} == {7, 8}
    g = gate_tasks(A, gated, ["walk"], ["flip"], 2, 150, first_seed=100)
    assert [t.seed for t in g] == [100, 100, 101, 101]
    moved = executability_tasks([A], ["walk"], 1, 50, first_seed=5)[0]
    same = executability_tasks([A], ["walk"], 6, 50)[5]
    assert moved.task_id == same.task_id  # a rollout is its content: seed 5 is seed 5 however it was asked for
    for bad in ((0, 0), (2, -1)):
        with pytest.raises(InputValidationError):
            seed_range(*bad)
    capsys.readouterr()
    assert main(["evaluate", "executability", "--first-seed", "-1", "--out", "/nonexistent/x"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
