"""The mixed teacher/student rollouts of `student_gap.py` (twelfth round's diagnosis)."""

from __future__ import annotations

import numpy as np
import pytest

from examples.safeflow import CHECKPOINT, load_pretrained
from examples.safeflow.rollout import stream
from examples.safeflow.student_gap import SCHEDULES, mixed_stream

pytestmark = pytest.mark.skipif(not CHECKPOINT.exists(), reason="the shipped checkpoint is missing")


@pytest.fixture(scope="module")
def pair():
    return load_pretrained("flow"), load_pretrained("reflow")


@pytest.mark.parametrize("name", ["student", "teacher"])
def test_a_one_model_schedule_is_that_models_own_streamed_rollout(pair, name):
    teacher, student = pair
    e = np.random.default_rng(0).normal(size=384)
    e /= np.linalg.norm(e)
    mixed, _ = mixed_stream(teacher, student, e, 3, seed=2, schedule=SCHEDULES[name])
    alone = stream(teacher if name == "teacher" else student, e, 24, seed=2)
    np.testing.assert_array_equal(mixed.joint_pos, alone.joint_pos)
    np.testing.assert_array_equal(mixed.root_pos, alone.root_pos)


def test_the_shadow_is_the_teachers_segment_from_the_same_state_and_noise(pair):
    teacher, student = pair
    e = np.random.default_rng(1).normal(size=384)
    e /= np.linalg.norm(e)
    seg, gaps = mixed_stream(teacher, student, e, 3, seed=0, schedule=SCHEDULES["teacher"], shadow=True)
    assert gaps.shape == (3, 2)
    np.testing.assert_array_equal(gaps[:, 0], gaps[:, 1])  # the executed segment is the teacher's own
    _, sg = mixed_stream(teacher, student, e, 3, seed=0, schedule=SCHEDULES["student"], shadow=True)
    assert not np.allclose(sg[:, 0], sg[:, 1])  # the student's segments are not the teacher's
