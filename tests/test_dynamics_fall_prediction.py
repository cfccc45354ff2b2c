"""Windows, labels and the clustered bootstrap AUC of flowguard.dynamics.fall_prediction."""

from __future__ import annotations

import numpy as np
import pytest

from flowguard.dynamics.fall_prediction import bootstrap_auc, window_labels, window_scores
from flowguard.errors import InputValidationError


@pytest.mark.parametrize("fall", [None, 137, 40, 5])
def test_windows_and_labels_agree_with_the_stage2_window_table(fall):
    from flowguard.eval.analysis import window_table

    T = 300
    valid = T if fall is None else fall
    ref = window_table(np.zeros(38), np.zeros(valid), fall, step_frames=8)
    starts, labels = window_labels(T, fall)
    assert list(starts) == list(ref["start"]) and list(labels) == list(ref["fall_soon"])


def test_window_scores_are_shares_or_maxima():
    flags = np.zeros(30, bool)
    flags[[3, 4, 25]] = True
    vals = np.arange(30.0)
    vals[12] = np.nan
    starts, _ = window_labels(30, None)
    sc = window_scores({"f": flags, "v": vals}, starts, reduce={"v": "max"})
    assert np.allclose(sc["f"], [0.2, 0.0, 0.1]) and np.allclose(sc["v"], [9, 19, 29])
    with pytest.raises(InputValidationError):
        window_scores({"f": flags[:15]}, starts)


def test_bootstrap_auc_of_a_perfect_and_a_useless_score():
    rng = np.random.default_rng(1)
    groups = np.repeat(np.arange(20), 10)
    y = np.zeros(200, bool)
    y[groups % 4 == 0] = True
    perfect = bootstrap_auc(y + 0.1 * rng.random(200), y, groups, n_boot=200)
    assert perfect["auc"] == 1.0 and perfect["lo"] == pytest.approx(1.0) and perfect["positives"] == 50 and perfect["groups"] == 20
    noise = bootstrap_auc(rng.random(200), y, groups, n_boot=300)
    assert noise["lo"] < 0.5 < noise["hi"] and noise["hi"] - noise["lo"] > 0.1
    flipped = bootstrap_auc(-y.astype(float), y, groups, n_boot=50)
    assert flipped["auc"] == 0.0  # the sign convention: higher = riskier
    assert np.isnan(bootstrap_auc(np.ones(5), np.zeros(5, bool), np.arange(5))["auc"])
    inf = bootstrap_auc(np.where(y, np.inf, 0.0), y, groups, n_boot=20)
    assert inf["auc"] == 1.0
