"""Confidence intervals of examples/safeflow/intervals.py against closed forms and a brute-force oracle."""

import numpy as np
import pandas as pd
import pytest

from examples.safeflow.intervals import Z95, bootstrap, wilson


def test_wilson_closed_forms():
    z2 = Z95 ** 2
    assert wilson(0, 12) == (0.0, pytest.approx(z2 / (12 + z2)))      # all failures: [0, z^2 / (n + z^2)]
    assert wilson(12, 12) == (pytest.approx(12 / (12 + z2)), 1.0)
    lo, hi = wilson(50, 100)
    assert lo == pytest.approx(1 - hi) and lo == pytest.approx(0.4038, abs=1e-4)  # symmetric at p = 1/2
    assert np.isnan(wilson(0, 0)[0])


def test_wilson_covers_at_the_nominal_rate():
    rng = np.random.default_rng(0)
    n, p = 20, 0.1
    k = rng.binomial(n, p, size=4000)
    cover = np.mean([lo <= p <= hi for lo, hi in (wilson(int(x), n) for x in k)])
    assert 0.92 <= cover <= 0.99


def test_bootstrap_resamples_whole_rollouts():
    # two rollouts, one all positive and high-scoring: a resample holding only one of them has a
    # single class, so the AUC is undefined there and only whole-rollout resamples enter
    df = pd.DataFrame({"task_id": ["a"] * 5 + ["b"] * 5, "s": np.r_[np.ones(5), np.zeros(5)],
                       "y": [True] * 5 + [False] * 5})
    mean_s = lambda s, y: float(s.mean())  # noqa: E731
    est, lo, hi = bootstrap(df, "s", "y", mean_s, n=400)
    assert est == 0.5 and lo == 0.0 and hi == 1.0   # rollout means are 0 or 1: resample means in {0, .5, 1}


def test_two_way_bootstrap_is_exact_on_a_constant_grid_and_nan_on_an_incomplete_one():
    from examples.safeflow.intervals import two_way_bootstrap

    assert two_way_bootstrap(np.ones((5, 3))) == (1.0, 1.0)
    g = np.zeros((5, 3))
    g[0, 0] = np.nan
    assert all(np.isnan(two_way_bootstrap(g)))


def test_two_way_bootstrap_widens_when_the_seed_decides_the_outcome():
    """40 rollouts at 50 %: Wilson says [35, 65] %. If the seed alone decides (every prompt passes
    on seeds 0-1, fails on 2-3), the data hold four draws, and resampling seeds must show it; if the
    outcomes are independent, the interval stays near Wilson's."""
    from examples.safeflow.intervals import two_way_bootstrap, wilson

    by_seed = np.tile([1.0, 1.0, 0.0, 0.0], (10, 1))
    lo, hi = two_way_bootstrap(by_seed, n=4000)
    assert lo <= 0.25 and hi >= 0.75
    rng = np.random.default_rng(1)
    indep = (rng.random((200, 4)) < 0.5).astype(float)
    wlo, whi = wilson(int(indep.sum()), indep.size)
    lo, hi = two_way_bootstrap(indep, n=1000)
    assert 0.5 < (hi - lo) / (whi - wlo) < 2.0
