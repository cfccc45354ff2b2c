"""flowguard.eval.components: import strings with kwargs, as data."""

from __future__ import annotations

import pytest

from flowguard.errors import ConfigError
from flowguard.eval.components import Component


def test_parse_string_and_table_and_build_with_kwargs():
    c = Component.parse({"factory": "flowguard.testing:ToyFlowGenerator", "kwargs": {"instability": 2.0}}, "here")
    toy = c.build()
    assert toy.instability == 2.0 and toy.spec.n_joints == 29
    assert Component.parse("flowguard.testing:ToyFlowGenerator", "here").kwargs == {}
    assert "instability=2.0" in c.describe()


@pytest.mark.parametrize("bad", ["no_colon", {"kwargs": {}}, {"factory": "m:f", "extra": 1}, {"factory": "m:f", "kwargs": 3}, 7])
def test_malformed_components_are_config_errors(bad):
    with pytest.raises(ConfigError):
        Component.parse(bad, "plan.toml arm 'x'")


def test_unknown_kwarg_is_a_config_error_naming_the_component():
    with pytest.raises(ConfigError, match="ToyFlowGenerator.*variant"):
        Component.of("flowguard.testing:ToyFlowGenerator", {"variant": "reflow"}).build()


def test_non_json_kwargs_are_refused():
    with pytest.raises(ConfigError, match="JSON"):
        Component.of("m:f", {"x": object()})
