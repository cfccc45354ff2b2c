"""Stage 1: MahalanobisScorer math, calibration bias, validation, file format."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import stats

from flowguard.errors import (
    CalibrationFileError,
    ChecksumMismatchError,
    EncoderMismatchError,
    InputValidationError,
    NotFittedError,
)
from flowguard.semantic import MahalanobisScorer


def _spd(rng, d):
    A = rng.normal(size=(d, d))
    return A @ A.T / d + 0.5 * np.eye(d)


def _binomial_tol(p, n, k=4.0):
    return k * np.sqrt(p * (1 - p) / n)


# ---------------------------------------------------------------- the math
def test_score_matches_float64_reference():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 12)) @ rng.normal(size=(12, 12))
    s = MahalanobisScorer(shrinkage=0.2).fit(X)
    Y = rng.normal(size=(50, 12)) * 3
    diff = Y - X.mean(0)
    ref = np.einsum("ij,ij->i", diff, np.linalg.solve(s.covariance_, diff.T).T)
    np.testing.assert_allclose(s.score(Y), ref, rtol=1e-9)
    np.testing.assert_allclose(s.whitening_ @ s.whitening_.T, np.linalg.inv(s.covariance_), rtol=1e-8, atol=1e-10)


def test_gaussian_d2_is_chi2_and_accept_share_matches_quantile():
    """Known covariance: d^2 ~ chi2(D), so a share p of fresh samples lies below chi2.ppf(p, D)."""
    rng = np.random.default_rng(1)
    D, N, M = 8, 40_000, 5_000
    cov = _spd(rng, D)
    L = np.linalg.cholesky(cov)
    mean = rng.normal(size=D)
    s = MahalanobisScorer(shrinkage=0.0).fit(mean + rng.normal(size=(N, D)) @ L.T)
    d2 = s.score(mean + rng.normal(size=(M, D)) @ L.T)
    for p in (0.5, 0.9, 0.95):
        share = np.mean(d2 <= stats.chi2.ppf(p, D))
        # Binomial sampling error plus a little for the fitted (not true) covariance.
        assert abs(share - p) < _binomial_tol(p, M) + 0.005, (p, share)
    assert stats.kstest(d2, stats.chi2(D).cdf).pvalue > 1e-4


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_unshrunk_d2_is_affine_invariant(seed):
    rng = np.random.default_rng(seed)
    X, Y = rng.normal(size=(60, 5)), rng.normal(size=(10, 5))
    A = rng.normal(size=(5, 5)) + 3 * np.eye(5)
    b = rng.normal(size=5)
    base = MahalanobisScorer(0.0).fit(X).score(Y)
    moved = MahalanobisScorer(0.0).fit(X @ A + b).score(Y @ A + b)
    np.testing.assert_allclose(moved, base, rtol=1e-6)


@pytest.mark.parametrize("D, shrinkage", [(384, "ledoit-wolf"), (384, "oas"), (384, 0.3), (512, "ledoit-wolf")])
def test_fewer_prompts_than_dimensions(D, shrinkage):
    rng = np.random.default_rng(D)
    X = rng.normal(size=(40, D)).astype(np.float32)
    s = MahalanobisScorer(shrinkage).fit(X).calibrate(n_splits=4, n_repeats=2)
    d2 = s.score(rng.normal(size=(5, D)))
    assert np.isfinite(d2).all() and (d2 > 0).all()
    assert np.isfinite(s.threshold_) and 0.0 < s.shrinkage_ <= 1.0


def test_unshrunk_singular_covariance_is_refused():
    X = np.random.default_rng(0).normal(size=(20, 64))
    with pytest.raises(InputValidationError, match="singular"):
        MahalanobisScorer(0.0).fit(X)


# -------------------------------------------------------------- calibration
def test_crossfit_removes_in_sample_bias():
    """N ~ D: in-sample tau_95 rejects most new ID samples; the cross-fitted one does not."""
    rng = np.random.default_rng(2)
    D, N, M = 100, 60, 4000
    L = np.linalg.cholesky(_spd(rng, D))
    train, fresh = rng.normal(size=(N, D)) @ L.T, rng.normal(size=(M, D)) @ L.T
    s = MahalanobisScorer().fit(train)
    biased = np.mean(s.calibrate(method="in-sample").score(fresh) <= s.threshold_)
    honest = np.mean(s.calibrate().score(fresh) <= s.threshold_)
    assert s.calibration_method_ == "crossfit"
    assert biased < 0.4
    assert honest > 0.9
    assert honest - biased > 0.5


def test_holdout_is_default_with_x_cal_and_hits_the_share():
    rng = np.random.default_rng(3)
    X, X_cal = rng.normal(size=(200, 6)), rng.normal(size=(400, 6))
    s = MahalanobisScorer().fit(X).calibrate(X_cal, accept=0.9)
    assert s.calibration_method_ == "holdout"
    assert np.mean(s.score(X_cal) <= s.threshold_) >= 0.9


def test_repeated_crossfit_pools_scores_and_threshold_for_reuses_them():
    rng = np.random.default_rng(6)
    s = MahalanobisScorer().fit(rng.normal(size=(50, 8))).calibrate(n_repeats=3, accept=0.95)
    assert s.calibration_scores_.shape == (150,)
    assert s.threshold_for(0.95) == s.threshold_
    assert s.threshold_for(0.5) < s.threshold_
    s90 = s.with_accept(0.9)
    assert s90.threshold_ == s.threshold_for(0.9) and s90.accept_ == 0.9 and s.accept_ == 0.95
    # Conformal rank: ceil(151 * 0.95) = 144th smallest pooled score.
    assert s.threshold_ == np.sort(s.calibration_scores_)[143]
    one = MahalanobisScorer().fit(rng.normal(size=(50, 8))).calibrate(method="in-sample", accept=0.9)
    assert one.threshold_ == pytest.approx(np.percentile(one.score(one._X_fit), 90))


def test_calibrate_argument_errors():
    s = MahalanobisScorer().fit(np.random.default_rng(0).normal(size=(30, 4)))
    for kw in ({"accept": 1.5}, {"method": "magic"}, {"method": "holdout"}, {"n_splits": 1},
               {"n_repeats": 0}):
        with pytest.raises(InputValidationError):
            s.calibrate(**kw)


# --------------------------------------------------------- decide, validation
@pytest.fixture(scope="module")
def calibrated():
    rng = np.random.default_rng(4)
    return MahalanobisScorer(encoder_name="toy").fit(rng.normal(size=(100, 6))).calibrate()


def test_decide_rejects_non_finite_rows_with_reason(calibrated):
    X = np.zeros((4, 6))
    X[1, 2] = np.nan
    X[2, 0] = np.inf
    X[3] = 1e3
    d = calibrated.decide(X)
    assert d.accepted.tolist() == [True, False, False, False]
    assert d.reasons[0] == "" and "NaN or inf" in d.reasons[1] and "NaN or inf" in d.reasons[2]
    assert "semantic OOD" in d.reasons[3]
    assert np.isinf(d.score[1]) and d.threshold == calibrated.threshold_
    with pytest.raises(ValueError):
        d.accepted[0] = False  # results are read-only


def test_sign_convention_higher_is_riskier(calibrated):
    near, far = np.zeros((1, 6)), np.full((1, 6), 50.0)
    assert calibrated.score(far)[0] > calibrated.score(near)[0]
    assert calibrated.decision_function(far)[0] > 0 > calibrated.decision_function(near)[0]


@pytest.mark.parametrize("bad, text", [
    (np.zeros((3, 5)), r"width 6.*\(3, 5\)"),
    (np.zeros(6), r"2-D.*\(6,\)"),
    (np.zeros((0, 6)), "at least one row"),
    (np.array([[np.nan] * 6]), "NaN or inf"),
])
def test_score_validation_names_argument_and_shapes(calibrated, bad, text):
    with pytest.raises(InputValidationError, match=text) as info:
        calibrated.score(bad)
    assert str(info.value).startswith("X:")


def test_not_fitted_errors():
    with pytest.raises(NotFittedError):
        MahalanobisScorer().score(np.zeros((1, 3)))
    s = MahalanobisScorer().fit(np.random.default_rng(0).normal(size=(10, 3)))
    with pytest.raises(NotFittedError):
        s.decide(np.zeros((1, 3)))
    with pytest.raises(InputValidationError, match="shrinkage"):
        MahalanobisScorer(shrinkage=2.0).fit(np.zeros((10, 3)))


# ------------------------------------------------------------------ files
def test_save_load_round_trip_is_bit_exact(calibrated, tmp_path):
    path = calibrated.save(tmp_path / "s1.npz")
    back = MahalanobisScorer.load(path, encoder_name="toy", dim=6)
    for a in ("mean_", "covariance_", "whitening_", "calibration_scores_"):
        assert getattr(back, a).tobytes() == getattr(calibrated, a).tobytes()
    assert back.threshold_ == calibrated.threshold_ and back.accept_ == calibrated.accept_
    X = np.random.default_rng(5).normal(size=(20, 6))
    assert back.score(X).tobytes() == calibrated.score(X).tobytes()
    assert back.decide(X).accepted.tolist() == calibrated.decide(X).accepted.tolist()


def _rewrite(src, dst, meta_edit=None, array_edit=None, drop=None):
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays.pop("metadata")))
    if meta_edit:
        meta_edit(meta)
    if array_edit:
        array_edit(arrays)
    for k in drop or ():
        (arrays if k in arrays else meta).pop(k)
    np.savez(dst, metadata=np.array(json.dumps(meta)), **arrays)
    return dst


def test_corrupted_files_raise_typed_errors(calibrated, tmp_path):
    good = calibrated.save(tmp_path / "good.npz")
    raw = good.read_bytes()

    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CalibrationFileError, match="truncated"):
        MahalanobisScorer.load(tmp_path / "trunc.npz")

    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(CalibrationFileError):
        MahalanobisScorer.load(tmp_path / "junk.npz")

    def bump(arrays):
        arrays["mean"] = arrays["mean"] + 1e-9
    with pytest.raises(ChecksumMismatchError, match="sha256"):
        MahalanobisScorer.load(_rewrite(good, tmp_path / "sum.npz", array_edit=bump))

    with pytest.raises(EncoderMismatchError, match="toy"):
        MahalanobisScorer.load(good, encoder_name="all-MiniLM-L6-v2")
    with pytest.raises(EncoderMismatchError, match="384"):
        MahalanobisScorer.load(good, dim=384)

    with pytest.raises(CalibrationFileError, match="missing keys"):
        MahalanobisScorer.load(_rewrite(good, tmp_path / "miss.npz", drop=["whitening"]))
    with pytest.raises(CalibrationFileError, match="threshold"):
        MahalanobisScorer.load(_rewrite(good, tmp_path / "meta.npz", drop=["threshold"]))
    with pytest.raises(CalibrationFileError, match="schema_version"):
        MahalanobisScorer.load(_rewrite(good, tmp_path / "schema.npz",
                                        meta_edit=lambda m: m.update(schema_version=99)))
    with pytest.raises(FileNotFoundError):
        MahalanobisScorer.load(tmp_path / "absent.npz")


def test_file_holds_no_pickle(calibrated, tmp_path):
    path = calibrated.save(tmp_path / "s1.npz")
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == sorted(
            ["metadata.npy", "mean.npy", "covariance.npy", "whitening.npy", "calibration_scores.npy"])
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["metadata"]))
    assert {"schema_version", "encoder_name", "dim", "shrinkage", "threshold", "accept",
            "n_prompts", "calibration_method", "sha256"} <= set(meta)
