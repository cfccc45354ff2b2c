"""flowguard.eval.plan: arms as data, schema-checked."""

from __future__ import annotations

from pathlib import Path

import pytest

from flowguard.errors import ConfigError
from flowguard.eval.components import Component
from flowguard.eval.plan import load_plan, single_generator_plan

REPO = Path(__file__).resolve().parents[1]

GOOD = '''
robot = "g1"
gate = "gate.toml"
tracker = { factory = "pkg:Tracker", kwargs = { qp_every = 2 } }
[[arm]]
name = "m"
generator = "pkg:load"
[[arm]]
name = "m + Gate"
generator = { factory = "pkg:load" }
gated = true
[experiments]
stage2 = "m"
gate = ["m", "m + Gate"]
'''


def test_a_plan_file_gives_arms_tracker_and_gate_relative_to_itself(tmp_path):
    (tmp_path / "plan.toml").write_text(GOOD)
    plan = load_plan(tmp_path / "plan.toml")
    assert [a.name for a in plan.arms_of("gate")] == ["m", "m + Gate"] and plan.arms["m + Gate"].gated
    assert plan.tracker == Component.of("pkg:Tracker", {"qp_every": 2})
    assert Path(plan.gate) == (tmp_path / "gate.toml").resolve()
    assert plan.generators == (Component.of("pkg:load"),)  # one generator behind both arms
    with pytest.raises(ConfigError, match="executability"):
        plan.arms_of("executability")


@pytest.mark.parametrize("edit, match", [
    (lambda s: "unknown_key = 1\n" + s, "unknown keys"),
    (lambda s: s + "\nlatencyy = [\"m\"]\n", "unknown experiments"),
    (lambda s: s.replace('stage2 = "m"', 'stage2 = "m + Gate"'), "one ungated arm"),
    (lambda s: s.replace('gate = ["m", "m + Gate"]', 'gate = ["m + Gate", "m"]'), "ungated then a gated"),
    (lambda s: s.replace('stage2 = "m"', 'stage2 = "nobody"'), "no \\[\\[arm\\]\\] defines"),
    (lambda s: s.replace("gated = true", 'gated = "yes"'), "gated must be a bool"),
    (lambda s: s.replace('name = "m + Gate"', 'name = "m"'), "two arms"),
    (lambda s: s + "\n[experiments.extra]\n", "unknown experiments|arm name"),
    (lambda s: s.replace("[[arm]]", "[[arm]]\nseed = 1", 1), "unknown keys"),
    (lambda s: "robot = [", "not valid TOML"),
])
def test_malformed_plans_are_config_errors(tmp_path, edit, match):
    (tmp_path / "plan.toml").write_text(edit(GOOD))
    with pytest.raises(ConfigError, match=match):
        load_plan(tmp_path / "plan.toml")


def test_single_generator_plan_has_a_bare_and_a_gated_arm():
    plan = single_generator_plan(Component.of("flowguard.testing:ToyFlowGenerator"))
    assert [a.gated for a in plan.arms_of("executability")] == [False, True]
    assert plan.arms_of("stage2")[0].name == "model" and plan.tracker is None


def test_the_reference_application_plan_loads():
    plan = load_plan(REPO / "examples" / "arms.toml")
    assert len(plan.arms_of("executability")) == 4 and Path(plan.gate).is_file()
    assert plan.tracker.target == "examples.tracker.closed_loop:MujocoTracker"
