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


# --- paired comparison of two fidelity runs ----------------------------------------------------

def _runs(verdicts: dict) -> pd.DataFrame:
    """A fidelity CSV's columns from {(prompt, seed): signature}."""
    return pd.DataFrame([{"variant": "reflow", "prompt": p, "seed": s, "action": p.split()[0], "signature": v}
                         for (p, s), v in verdicts.items()])


def test_paired_difference_is_exact_when_every_prompt_moves_alike():
    from examples.safeflow.intervals import paired_difference

    prompts = ["squat down", "squat low", "kick high", "walk on"]
    a = _runs({(p, s): 1 for p in prompts for s in range(3)})
    b = _runs({(p, s): int(s > 0) for p in prompts for s in range(3)})  # each prompt loses its seed 0 in b
    r = paired_difference(a, b, n=500)
    assert r["n"] == 12 and r["gained"] == 4 and r["lost"] == 0
    assert r["diff"] == pytest.approx(1 / 3) and r["a"] == 1.0 and r["b"] == pytest.approx(2 / 3)
    # every prompt's difference is 1/3, so any resample of prompts has mean 1/3
    assert r["ci"] == pytest.approx((1 / 3, 1 / 3))
    assert r["per_action"]["squat"] == pytest.approx((1.0, 2 / 3))
    same = paired_difference(a, a, n=200)
    assert same["diff"] == 0 and same["ci"] == (0.0, 0.0) and same["gained"] == same["lost"] == 0


def test_paired_difference_resamples_prompts_and_matches_only_shared_rollouts():
    from examples.safeflow.intervals import paired_difference

    prompts = [f"walk {i}" for i in range(10)]
    a = _runs({**{(p, s): 1 for p in prompts for s in range(4)}, ("walk extra", 0): 1})  # the extra row is unmatched
    b = _runs({(p, s): int(p != "walk 0") for p in prompts for s in range(4)})  # one prompt lost on all its seeds
    r = paired_difference(a, b, n=2000)
    assert r["n"] == 40 and r["diff"] == pytest.approx(0.1) and r["lost"] == 0 and r["gained"] == 4
    lo, hi = r["ci"]
    # a resample leaves the lost prompt out with probability 0.9 ** 10 = 0.35: the lower bound is 0, exactly;
    # resampling rollouts instead would put it near 0.1 - 1.96 * sqrt(0.09 / 40) = 0.007 > 0
    assert lo == 0.0 and 0.2 <= hi <= 0.4
    with pytest.raises(ValueError):
        paired_difference(a, _runs({("run", 0): 1}))


def test_fidelity_eval_paired_prints_the_difference_and_exits_2_on_a_missing_csv(tmp_path, capsys):
    from examples.safeflow.fidelity_eval import main

    prompts = ["squat down", "kick high"]
    _runs({(p, s): 1 for p in prompts for s in range(2)}).to_csv(tmp_path / "a.csv", index=False)
    _runs({(p, s): int(s == 1) for p in prompts for s in range(2)}).to_csv(tmp_path / "b.csv", index=False)
    assert main(["--paired", str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]) == 0
    out = capsys.readouterr().out
    assert "A - B +50.0 points" in out and "2 gained, 0 lost" in out
    assert main(["--paired", str(tmp_path / "a.csv"), str(tmp_path / "none.csv")]) == 2
    pd.DataFrame({"x": [1]}).to_csv(tmp_path / "c.csv", index=False)
    assert main(["--paired", str(tmp_path / "a.csv"), str(tmp_path / "c.csv")]) == 2
    assert main(["--set", "dev"]) == 2  # generating needs --out
    (tmp_path / "empty.csv").write_text("")
    assert main(["--paired", str(tmp_path / "empty.csv"), str(tmp_path / "a.csv")]) == 2
    # several pairs pooled, matched within each pair (the same prompt and seed in both pairs stay two rollouts)
    _runs({(p, s): int(p == "kick high") for p in prompts for s in range(2)}).to_csv(tmp_path / "a2.csv", index=False)
    capsys.readouterr()
    assert main(["--paired", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), str(tmp_path / "a2.csv"),
                 str(tmp_path / "b.csv")]) == 0
    out = capsys.readouterr().out  # pair 1: +2 (both s0); pair 2: +1 (kick s0), -1 (squat s1): net +2 of 8
    assert "8 shared rollouts" in out and "A - B +25.0 points" in out and "3 gained, 1 lost" in out
    assert main(["--paired", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), str(tmp_path / "a2.csv")]) == 2
