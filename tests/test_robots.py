"""Tests of flowguard.robots: the robot data ships inside the package and a registry names robots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import flowguard
from flowguard.errors import RobotModelError
from flowguard.robot import RobotSpec
from flowguard.robots import get_robot, register_robot, robot_names, shipped_data


def test_g1_data_is_read_from_inside_the_package_not_the_checkout(monkeypatch):
    monkeypatch.delenv("FLOWGUARD_G1_LIMITS", raising=False)
    folder = shipped_data("g1")
    package_root = Path(flowguard.__file__).resolve().parent
    assert Path(str(folder)).resolve().is_relative_to(package_root)
    for name in ("g1_29dof.toml", "collision_spheres.toml", "allowed_collision_pairs.toml"):
        assert (folder / name).is_file(), name
    spec = RobotSpec.g1()
    assert spec.n_joints == 29 and spec.spheres is not None and len(spec.allowed_pairs) > 0


def test_get_robot_g1_equals_robotspec_g1_and_is_loaded_once():
    a, b = get_robot("g1"), get_robot("g1")
    assert a is b
    np.testing.assert_array_equal(a.q_max, RobotSpec.g1().q_max)
    assert "g1" in robot_names()


def test_unknown_robot_is_a_typed_error_naming_the_known_ones():
    with pytest.raises(RobotModelError, match="known: .*g1"):
        get_robot("no_such_robot")
    with pytest.raises(RobotModelError, match="shipped"):
        shipped_data("no_such_robot")


def test_registered_robot_is_built_by_its_factory():
    g1 = RobotSpec.g1()
    calls = []

    def factory():
        calls.append(1)
        return g1

    register_robot("test_bot", factory)
    assert get_robot("test_bot") is g1 and get_robot("test_bot") is g1
    assert calls == [1] and "test_bot" in robot_names()
