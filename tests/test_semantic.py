"""Stage 1: MahalanobisScorer math, calibration bias, validation, file format."""

from __future__ import annotations

import hashlib
import json
import zipfile

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st
from scipy import stats

from flowguard.errors import (
    CalibrationFileError,
    CalibrationFileNotFoundError,
    CalibrationFileTooLargeError,
    CalibrationFileTruncatedError,
    CalibrationFormatError,
    CalibrationHashMismatchError,
    CalibrationSchemaError,
    ChecksumMismatchError,
    EncoderMismatchError,
    InputValidationError,
    NotFittedError,
)
from flowguard.semantic import MahalanobisScorer, file_sha256, weighted_conformal_quantile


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
def test_left_out_calibration_removes_in_sample_bias():
    """N ~ D: in-sample tau_95 rejects most new ID samples; leave-one-out and cross-fit do not."""
    rng = np.random.default_rng(2)
    D, N, M = 100, 60, 4000
    L = np.linalg.cholesky(_spd(rng, D))
    train, fresh = rng.normal(size=(N, D)) @ L.T, rng.normal(size=(M, D)) @ L.T
    s = MahalanobisScorer().fit(train)
    biased = np.mean(s.calibrate(method="in-sample").score(fresh) <= s.threshold_)
    loo = np.mean(s.calibrate().score(fresh) <= s.threshold_)
    assert s.calibration_method_ == "loo"
    crossfit = np.mean(s.calibrate(method="crossfit").score(fresh) <= s.threshold_)
    assert biased < 0.4
    assert loo > 0.9 and crossfit > 0.9
    assert loo - biased > 0.5


def test_loo_scores_equal_explicit_refits():
    """Each left-out score is the d^2 under a scorer fitted on the other rows (independent oracle)."""
    rng = np.random.default_rng(8)
    X = rng.normal(size=(12, 3))
    s = MahalanobisScorer().fit(X).calibrate(method="loo")
    want = [MahalanobisScorer().fit(np.delete(X, i, axis=0)).score(X[i:i + 1])[0] for i in range(12)]
    np.testing.assert_allclose(s.calibration_scores_, want, rtol=1e-12)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(3, 60), accept=st.floats(0.05, 0.99), seed=st.integers(0, 1000))
@example(n=59, accept=0.05000000000000001, seed=0)
@example(n=19, accept=0.95, seed=0)
def test_equal_weight_quantile_is_the_conformal_rank(n, accept, seed):
    scores = np.random.default_rng(seed).exponential(size=n)
    # the documented rank, to within the 1e-9 (in cumulative weight, so n * 1e-9 in rank) that keeps a
    # decimal accept's binary rounding from moving the rank: hypothesis found accept = 0.05000000000000001,
    # n = 59, where (n + 1) * accept = 3.0000000000000004 and a bare ceil gives rank 4, the rule 3
    k = min(n, int(np.ceil((n + 1) * accept - 1e-9 * n)))
    assert weighted_conformal_quantile(scores, accept) == np.sort(scores)[k - 1]
    assert weighted_conformal_quantile(scores, accept, np.full(n, 7.0)) == np.sort(scores)[k - 1]


def test_weighted_quantile_hand_computed():
    # Weights 1/2, 1/4, 1/4 (sum 1): n_eff = 1 / (1/4 + 1/16 + 1/16) = 8/3, level = accept * 11/8.
    scores, w = np.array([3.0, 1.0, 2.0]), np.array([0.25, 0.5, 0.25])
    # Sorted: 1 (cum 0.5), 2 (0.75), 3 (1.0). accept 0.5 -> level 0.6875 -> 2; accept 0.36 -> 0.495 -> 1.
    assert weighted_conformal_quantile(scores, 0.5, w) == 2.0
    assert weighted_conformal_quantile(scores, 0.36, w) == 1.0
    assert weighted_conformal_quantile(scores, 0.6, w) == 3.0


def test_action_aware_estimate_hits_the_new_phrasing_share_on_a_known_mixture():
    """40 Gaussian actions, m phrasings each: tau_90 from the training prompts passes ~90% of new phrasings.

    The true share is measured on 200 new draws per action, averaged over 15
    training draws (each a new mixture). Without the m-1 -> m sibling correction
    (plain leave-one-out), the same scores overshoot: for m = 2 a left-out
    phrasing meets one sibling, a new one two.
    """
    rng = np.random.default_rng(11)
    K, D, accept = 40, 3, 0.9
    for m in (2, 3):
        shares, naive = [], []
        for _ in range(15):
            L = np.linalg.cholesky(_spd(rng, D))
            centres = rng.normal(size=(K, D)) * 6.0
            y = np.repeat(np.arange(K), m)
            X = centres[y] + rng.normal(size=(K * m, D)) @ L.T
            X_new = np.repeat(centres, 200, axis=0) + rng.normal(size=(K * 200, D)) @ L.T
            s = MahalanobisScorer(shrinkage=0.0, class_conditional=True).fit(X, [f"a{c}" for c in y])
            shares.append(np.mean(s.calibrate(accept=accept).score(X_new) <= s.threshold_))
            raw = s.calibration_scores_ / (1 - 1 / m ** 2)  # undo the correction
            naive.append(np.mean(s.score(X_new) <= weighted_conformal_quantile(raw, accept)))
        assert abs(np.mean(shares) - accept) < 0.025, (m, np.mean(shares))
        assert np.mean(naive) > np.mean(shares) + 0.01, (m, np.mean(naive))
        if m == 2:
            assert np.mean(naive) > accept + 0.04, np.mean(naive)


def test_action_aware_calibration_skips_single_phrasing_actions_and_balances():
    rng = np.random.default_rng(12)
    X = rng.normal(size=(9, 3))
    actions = ["a", "a", "a", "a", "b", "b", "c", None, None]  # c and the two None: one phrasing each
    s = MahalanobisScorer().fit(X, actions).calibrate()
    assert s.calibration_scores_.shape == (6,)
    np.testing.assert_allclose(s.calibration_weights_, [1 / 4] * 4 + [1 / 2] * 2)
    with pytest.raises(InputValidationError, match="single phrasing"):
        MahalanobisScorer().fit(X[:3], ["a", "b", "c"]).calibrate()


def test_class_conditional_score_hand_computed():
    """Two actions 10 apart; residuals (+-2, 0), (0, +-1): Sigma = diag(2, 0.5) without shrinkage."""
    base = np.array([[2.0, 0], [-2, 0], [0, 1], [0, -1]])
    X = np.r_[base, base + [10.0, 0]]
    s = MahalanobisScorer(shrinkage=0.0, class_conditional=True).fit(X, ["a"] * 4 + ["b"] * 4)
    np.testing.assert_allclose(s.covariance_, np.diag([2.0, 0.5]), atol=1e-15)
    np.testing.assert_allclose(s.means_, [[0, 0], [10, 0]], atol=1e-15)
    # (3, 1): to a 9/2 + 1*2 = 6.5, to b 49/2 + 2 = 26.5 -> 6.5; (7, -1): 49/2 + 2 = 26.5 vs 9/2 + 2 = 6.5.
    np.testing.assert_allclose(s.score([[3.0, 1.0], [7.0, -1.0], [5.0, 0.0]]), [6.5, 6.5, 12.5], rtol=1e-12)
    assert s.classes_ == ("a", "b")
    pooled = MahalanobisScorer(shrinkage=0.0).fit(X)
    assert pooled.score([[0.0, 0.0]])[0] > 0.5  # one mean at (5, 0): the centre of a is not a centre
    with pytest.raises(InputValidationError, match="class_conditional"):
        MahalanobisScorer(class_conditional=True).fit(X)


def test_repeated_crossfit_pools_scores_and_threshold_for_reuses_them():
    rng = np.random.default_rng(6)
    s = MahalanobisScorer().fit(rng.normal(size=(50, 8))).calibrate(method="crossfit", n_repeats=3, accept=0.95)
    assert s.calibration_scores_.shape == (150,)
    assert s.threshold_for(0.95) == s.threshold_
    assert s.threshold_for(0.5) < s.threshold_
    s90 = s.with_accept(0.9)
    assert s90.threshold_ == s.threshold_for(0.9) and s90.accept_ == 0.9 and s.accept_ == 0.95
    # Conformal rank: ceil(151 * 0.95) = 144th smallest pooled score.
    assert s.threshold_ == np.sort(s.calibration_scores_)[143]
    one = MahalanobisScorer().fit(rng.normal(size=(50, 8))).calibrate(method="in-sample", accept=0.9)
    assert one.threshold_ == pytest.approx(np.percentile(one.score(one._X_fit), 90))


def test_with_threshold_reports_the_share_it_passes():
    rng = np.random.default_rng(7)
    s = MahalanobisScorer().fit(rng.normal(size=(40, 3))).calibrate()
    tau = float(np.sort(s.calibration_scores_)[29])
    t = s.with_threshold(tau, rule="f1")
    assert t.threshold_ == tau and t.threshold_rule_ == "f1" and t.accept_ == pytest.approx(30 / 40)
    assert s.threshold_rule_ == "accept"
    for bad in (0.0, float("inf"), float("nan")):
        with pytest.raises(InputValidationError):
            s.with_threshold(bad)


def test_calibrate_argument_errors():
    s = MahalanobisScorer().fit(np.random.default_rng(0).normal(size=(30, 4)))
    for kw in ({"accept": 1.5}, {"method": "magic"}, {"method": "holdout"},
               {"method": "crossfit", "n_splits": 1}, {"method": "crossfit", "n_repeats": 0}):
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
@pytest.fixture(scope="module")
def class_conditional():
    rng = np.random.default_rng(9)
    X = np.r_[rng.normal(size=(20, 6)), rng.normal(size=(20, 6)) + 3.0]
    return MahalanobisScorer(encoder_name="toy", class_conditional=True).fit(X, ["a"] * 20 + ["b"] * 20).calibrate()


@pytest.mark.parametrize("which", ["calibrated", "class_conditional"])
def test_save_load_round_trip_is_bit_exact(which, request, tmp_path):
    scorer = request.getfixturevalue(which)
    path = scorer.save(tmp_path / "s1.npz")
    back = MahalanobisScorer.load(path, encoder_name="toy", dim=6)
    for a in ("mean_", "means_", "covariance_", "whitening_", "calibration_scores_", "calibration_weights_"):
        assert getattr(back, a).tobytes() == getattr(scorer, a).tobytes()
    assert back.threshold_ == scorer.threshold_ and back.accept_ == scorer.accept_
    assert back.class_conditional == scorer.class_conditional and back.classes_ == scorer.classes_
    assert back.threshold_for(0.9) == scorer.threshold_for(0.9)
    X = np.random.default_rng(5).normal(size=(20, 6))
    assert back.score(X).tobytes() == scorer.score(X).tobytes()
    assert back.decide(X).accepted.tolist() == scorer.decide(X).accepted.tolist()
    assert back.file_sha256_ == hashlib.sha256(path.read_bytes()).hexdigest() == file_sha256(path)


def _members(path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in z.namelist()}


def _write_members(path, members: dict[str, bytes]):
    with zipfile.ZipFile(path, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    return path


def _rewrite(src, dst, meta_edit=None, array_edit=None, drop=None):
    """Edit a saved file *without* updating its checksum (what a hand edit does)."""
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


@pytest.mark.parametrize("edit", [
    lambda m: m.update(threshold=m["threshold"] * 10),
    lambda m: m.update(threshold=float("inf")),
    lambda m: m.update(accept=0.5),
    lambda m: m.update(encoder_name="other"),
    lambda m: m.update(class_conditional=True),
])
def test_an_edited_metadata_value_fails_the_checksum(calibrated, tmp_path, edit):
    good = calibrated.save(tmp_path / "good.npz")
    with pytest.raises(ChecksumMismatchError, match="flowguard calibrate"):
        MahalanobisScorer.load(_rewrite(good, tmp_path / "edited.npz", meta_edit=edit))


def _reject(path, error, match=None):
    with pytest.raises(error, match=match) as info:
        MahalanobisScorer.load(path)
    assert isinstance(info.value, CalibrationFileError)
    assert type(info.value) not in (FileNotFoundError, MemoryError, ValueError, OSError)
    return info.value


def test_each_damaged_file_raises_its_own_typed_error(calibrated, tmp_path):
    good = calibrated.save(tmp_path / "good.npz")
    raw = good.read_bytes()
    _reject(tmp_path / "absent.npz", CalibrationFileNotFoundError, "not found")
    assert isinstance(_reject(tmp_path / "absent.npz", CalibrationFileNotFoundError), FileNotFoundError)
    _reject(tmp_path, CalibrationFormatError, "not a file")
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    _reject(tmp_path / "trunc.npz", CalibrationFileTruncatedError, "truncated")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    _reject(tmp_path / "junk.npz", CalibrationFormatError, "not an .npz")
    (tmp_path / "text.npz").write_text('{"threshold": 1}')
    _reject(tmp_path / "text.npz", CalibrationFormatError)

    def bump(arrays):
        arrays["mean"] = arrays["mean"] + 1e-9
    _reject(_rewrite(good, tmp_path / "sum.npz", array_edit=bump), ChecksumMismatchError, "sha256")
    _reject(_rewrite(good, tmp_path / "miss.npz", drop=["whitening"]), CalibrationFormatError, "missing array")
    _reject(_rewrite(good, tmp_path / "meta.npz", drop=["threshold"]), CalibrationFormatError, "threshold")
    err = _reject(_rewrite(good, tmp_path / "v99.npz", meta_edit=lambda m: m.update(schema_version=99)),
                  CalibrationSchemaError)
    assert "flowguard calibrate" in str(err)
    with pytest.raises(EncoderMismatchError, match="toy"):
        MahalanobisScorer.load(good, encoder_name="all-MiniLM-L6-v2")
    with pytest.raises(EncoderMismatchError, match="384"):
        MahalanobisScorer.load(good, dim=384)


def test_a_schema_1_file_is_refused_with_the_command_to_run(calibrated, tmp_path):
    """Version 1 (checksum over arrays only) is what let an edited threshold load."""
    def v1(meta):
        meta.update(schema_version=1)
        for k in ("class_conditional", "classes", "threshold_rule"):
            meta.pop(k)
    path = _rewrite(calibrated.save(tmp_path / "v2.npz"), tmp_path / "v1.npz", meta_edit=v1,
                    drop=["means", "calibration_weights"])
    err = _reject(path, CalibrationSchemaError, "schema version 1")
    assert "re-run `flowguard calibrate`" in str(err)


def _npy(header: dict, body: bytes, pad: int = 0) -> bytes:
    """A hand-made .npy member: version 1 (2-byte header length), or version 2 when padded long."""
    text = (repr(header) + " " * pad + "\n").encode("latin1")
    if len(text) < 65536:
        return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text + body
    return b"\x93NUMPY\x02\x00" + len(text).to_bytes(4, "little") + text + body


def test_a_huge_npy_header_or_declared_shape_is_a_typed_error_not_memory(calibrated, tmp_path):
    good = calibrated.save(tmp_path / "good.npz")
    members = _members(good)
    body = np.zeros(6).tobytes()
    huge_shape = _npy({"descr": "<f8", "fortran_order": False, "shape": (10 ** 12,)}, body)
    _reject(_write_members(tmp_path / "shape.npz", {**members, "mean.npy": huge_shape}),
            CalibrationFileTooLargeError, "declares shape")
    long_header = _npy({"descr": "<f8", "fortran_order": False, "shape": (6,)}, body, pad=100_000)
    _reject(_write_members(tmp_path / "header.npz", {**members, "mean.npy": long_header}),
            CalibrationFileTooLargeError, "header")
    short = _npy({"descr": "<f8", "fortran_order": False, "shape": (7,)}, body)
    _reject(_write_members(tmp_path / "short.npz", {**members, "mean.npy": short}),
            CalibrationFileTruncatedError, "declares 56 bytes but holds 48")
    objects = _npy({"descr": "|O", "fortran_order": False, "shape": (6,)}, body)
    _reject(_write_members(tmp_path / "obj.npz", {**members, "mean.npy": objects}), CalibrationFormatError)


def test_content_hash_pins_the_file(calibrated, tmp_path):
    path = calibrated.save(tmp_path / "s1.npz")
    digest = file_sha256(path)
    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    assert MahalanobisScorer.load(path, expected_sha256=digest.upper()).threshold_ == calibrated.threshold_
    other = calibrated.with_accept(0.9).save(tmp_path / "other.npz")  # valid inner checksum, other bytes
    with pytest.raises(CalibrationHashMismatchError, match="pinned"):
        MahalanobisScorer.load(other, expected_sha256=digest)
    with pytest.raises(CalibrationFileNotFoundError):
        file_sha256(tmp_path / "absent.npz")


def test_file_holds_no_pickle(calibrated, tmp_path):
    path = calibrated.save(tmp_path / "s1.npz")
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == sorted(
            ["metadata.npy", "mean.npy", "means.npy", "covariance.npy", "whitening.npy",
             "calibration_scores.npy", "calibration_weights.npy"])
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["metadata"]))
    assert meta["schema_version"] == 2
    assert {"schema_version", "encoder_name", "dim", "shrinkage", "threshold", "accept", "threshold_rule",
            "class_conditional", "classes", "n_prompts", "calibration_method", "sha256"} <= set(meta)


def test_a_refit_scorer_scores_with_its_new_means_not_the_kept_whitened_ones():
    # The scorer keeps means @ whitening between calls; a refit must not score with the old product.
    rng = np.random.default_rng(4)
    first, second = rng.standard_normal((200, 6)), 3.0 + 2.0 * rng.standard_normal((200, 6))
    probe = rng.standard_normal((5, 6))
    scorer = MahalanobisScorer(shrinkage=0.1).fit(first)
    before = scorer.score(probe)
    scorer.fit(second)
    fresh = MahalanobisScorer(shrinkage=0.1).fit(second)
    np.testing.assert_array_equal(scorer.score(probe), fresh.score(probe))
    assert not np.allclose(scorer.score(probe), before)


def test_the_kept_d2_of_one_embedding_is_the_kernels_and_a_refit_never_reuses_it():
    # One-row calls keep d^2 per embedding (a stream asks about the same prompt every step).
    rng = np.random.default_rng(7)
    first, second = rng.standard_normal((200, 6)), 3.0 + 2.0 * rng.standard_normal((200, 6))
    rows = rng.standard_normal((4, 6))
    scorer = MahalanobisScorer(shrinkage=0.1).fit(first)
    batch = scorer.score(rows)  # several rows: the kernel, nothing kept
    once = [scorer.score(r[None])[0] for r in rows]
    again = [scorer.score(r[None])[0] for r in rows]  # served from what was kept
    # a one-row product and a batch product may round differently (BLAS picks gemv or gemm by shape)
    np.testing.assert_allclose(once, batch, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(again, once)  # the kept values are the ones computed, bit for bit
    kept = scorer.score(rows[:1])
    kept[0] = -1.0  # a caller writing into the result cannot change what is kept
    assert scorer.score(rows[:1])[0] == once[0]
    scorer.fit(second)
    fresh = MahalanobisScorer(shrinkage=0.1).fit(second)
    np.testing.assert_array_equal([scorer.score(r[None])[0] for r in rows], [fresh.score(r[None])[0] for r in rows])
