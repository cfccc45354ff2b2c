"""Calibration metrics on hand-built cases (OOD = positive, higher = riskier)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from flowguard import metrics
from flowguard.errors import InputValidationError


def test_auroc_sign_perfect_separation_is_one():
    assert metrics.auroc([0.1, 0.2, 0.3], [5.0, 6.0]) == 1.0
    assert metrics.auroc([5.0, 6.0], [0.1, 0.2, 0.3]) == 0.0  # flipped sign shows as 0, not 0.5


def test_auroc_hand_computed_pairs():
    # Pairs (id, ood) with ood > id: (1,2),(1,4),(3,4) of 4 pairs; (3,2) loses -> 3/4.
    assert metrics.auroc([1.0, 3.0], [2.0, 4.0]) == pytest.approx(0.75)
    assert metrics.auroc([1.0, 2.0], [2.0, 2.0]) == pytest.approx(0.75)  # ties count 1/2


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=30),
       st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=30))
def test_auroc_equals_pairwise_probability(a, b):
    a, b = np.array(a), np.array(b)
    ref = np.mean((b[None, :] > a[:, None]) + 0.5 * (b[None, :] == a[:, None]))
    assert metrics.auroc(a, b) == pytest.approx(ref, abs=1e-12)


def test_fpr_at_accept_counts_ood_below_id_quantile():
    id_scores = np.arange(1, 101, dtype=float)  # tau_95 = 95
    ood = np.array([10.0, 94.0, 95.0, 96.0, 200.0])
    assert metrics.threshold_at_accept(id_scores, 0.95) == 95.0
    assert metrics.fpr_at_accept(id_scores, ood, 0.95) == pytest.approx(3 / 5)
    assert metrics.accept_rate([1.0, np.inf, np.nan], 10.0) == pytest.approx(1 / 3)


def test_f1_optimal_threshold_alignment():
    scores = np.array([0.1, 0.2, 0.3, 0.8, 0.9])
    labels = np.array([0, 0, 0, 1, 1])
    tau, f1 = metrics.f1_optimal_threshold(scores, labels)
    assert tau == 0.8 and f1 == 1.0  # reject at score >= 0.8 catches both, no false alarm


def test_f1_optimal_threshold_guards_zero_precision_recall():
    # Best point is the lowest threshold (reject all): P = 1/3, R = 1 -> F1 = 0.5.
    tau, f1 = metrics.f1_optimal_threshold([0.9, 0.5, 0.1], [0, 0, 1])
    assert tau == 0.1 and f1 == pytest.approx(0.5)
    with pytest.raises(InputValidationError):
        metrics.f1_optimal_threshold([0.1, 0.2], [1, 1])


def test_tau_tradeoff_table():
    t = metrics.tau_tradeoff_table({"id": [1, 2, 3, 4], "ood": [3, 9]}, {"tau_a": 2.0, "tau_b": 3.0})
    assert t.loc["id", "tau_a"] == 0.5 and t.loc["id", "tau_b"] == 0.75
    assert t.loc["ood", "tau_a"] == 0.0 and t.loc["ood", "tau_b"] == 0.5
    assert t.loc["ood", "n"] == 2


def test_shared_quintiles_use_pooled_edges():
    vals = {"a": np.arange(0, 10.0), "b": np.arange(10, 20.0)}
    target = {"a": np.ones(10), "b": 2 * np.ones(10)}
    df = metrics.shared_quintiles(vals, target)
    a, b = df[df.group == "a"], df[df.group == "b"]
    assert a["count"].tolist() == [4, 4, 2, 0, 0]  # edges at 0, 3.8, 7.6, 11.4, 15.2, 19
    assert b["count"].tolist() == [0, 0, 2, 4, 4]
    assert (a["lo"].values == b["lo"].values).all()
    assert np.isnan(a["mean"].iloc[4]) and b["mean"].iloc[4] == 2.0
    assert df["count"].sum() == 20


def test_metric_input_validation():
    with pytest.raises(InputValidationError, match="scores_ood"):
        metrics.auroc([1.0], [])
    with pytest.raises(InputValidationError, match="NaN"):
        metrics.auroc([1.0, np.nan], [2.0])
    with pytest.raises(InputValidationError, match="target_by_group"):
        metrics.shared_quintiles({"a": [1.0, 2.0]}, {"a": [1.0]})


# --- intervals ------------------------------------------------------------------------------------
def test_wilson_interval_matches_the_closed_form_and_stays_in_bounds():
    from flowguard.metrics import wilson_interval

    # Brown, Cai & DasGupta (2001) style check by hand: k = 3, n = 4, z = 1.959964
    z = 1.959963984540054
    p, n = 0.75, 4
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert wilson_interval(3, 4) == pytest.approx((centre - half, centre + half), abs=1e-12)
    lo, hi = wilson_interval(0, 24)
    assert lo == pytest.approx(0.0, abs=1e-12) and 0.13 < hi < 0.15  # zero falls in 24 is not "0 % for sure"
    assert wilson_interval(24, 24)[1] == 1.0 and wilson_interval(24, 24)[0] > 0.85
    assert wilson_interval(5, 10, confidence=0.99)[0] < wilson_interval(5, 10)[0]
    assert all(np.isnan(wilson_interval(0, 0)))
    with pytest.raises(InputValidationError):
        wilson_interval(5, 4)


def test_bootstrap_interval_covers_the_mean_and_resamples_whole_groups():
    from flowguard.metrics import bootstrap_interval

    rng = np.random.default_rng(1)
    x = rng.normal(10.0, 1.0, 400)
    lo, hi = bootstrap_interval(np.mean, x, n_resamples=500)
    se = x.std() / np.sqrt(x.size)
    assert lo < x.mean() < hi and hi - lo == pytest.approx(2 * 1.96 * se, rel=0.2)
    assert bootstrap_interval(np.mean, x, n_resamples=200, seed=3) == bootstrap_interval(np.mean, x, n_resamples=200, seed=3)
    # 4 groups of 100 identical rows: the group bootstrap sees 4 observations, not 400
    y = np.repeat([0.0, 1.0, 2.0, 3.0], 100)
    g = np.repeat([0, 1, 2, 3], 100)
    wide = bootstrap_interval(np.mean, y, groups=g, n_resamples=500)
    narrow = bootstrap_interval(np.mean, y, n_resamples=500)
    assert (wide[1] - wide[0]) > 5 * (narrow[1] - narrow[0])
    # a statistic undefined in most resamples gives no interval
    assert all(np.isnan(bootstrap_interval(lambda a: np.nan, x, n_resamples=50)))
    with pytest.raises(InputValidationError):
        bootstrap_interval(np.mean, x, x[:3])
