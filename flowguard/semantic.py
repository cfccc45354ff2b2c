"""Stage 1: the semantic OOD gate, a shrunk-covariance Mahalanobis scorer.

A prompt embedding x is scored by its squared Mahalanobis distance to the
in-distribution (ID) training prompts, ``d^2 = (x - mean_)^T Sigma^-1 (x - mean_)``
(SafeFlow eq. 3). **Higher means riskier**: ``decision_function > 0`` and
``accepted == False`` mean the same thing everywhere in flowguard.

Two scores:

* pooled (default, the paper's): one mean, one shrunk covariance;
* class-conditional (``class_conditional=True``, Lee et al. 2018): one mean per
  action, one shared shrunk covariance of the within-action residuals, and the
  score is the smallest d^2 over the actions.

The threshold ``threshold_`` is set by :meth:`MahalanobisScorer.calibrate` so
that a share ``accept`` of *new phrasings of the training actions* pass. By
default it is a leave-one-out estimate: each training prompt is scored by a
model fitted without it. When the prompts carry actions, this is action-aware:
a left-out prompt is scored against a model that still holds the other
phrasings of its action (which is what a new phrasing of a known action meets),
its score is scaled by 1 - 1/m^2 for an action of m phrasings (it met m-1
siblings, a new phrasing meets m), prompts that are the only phrasing of their
action are left out of the threshold (their left-out score is that of a *new
action*), and each action weighs the same. Measurements: docs/stage1.md. The paper's in-sample percentile is available as
``method="in-sample"`` but is biased low (with N ~ D, in-sample d^2 is far
smaller than that of new prompts).

Calibration files are read and written by :mod:`flowguard.calibration_file`;
:func:`file_sha256` gives the content hash a Gate configuration can pin.
"""

from __future__ import annotations

import copy
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .calibration_file import SCHEMA_VERSION, file_sha256  # noqa: F401 - re-exported
from .errors import InputValidationError, NotFittedError

METHODS = ("loo", "crossfit", "holdout", "in-sample")
THRESHOLD_RULES = ("accept", "f1", "manual")
LOO_MAX_PROMPTS = 1000  # above this, method="loo" costs N covariance fits; use crossfit


@dataclass(frozen=True)
class SemanticDecision:
    """Stage-1 verdict for a batch of N embeddings.

    Attributes:
        accepted: (N,) bool, True where ``score <= threshold``.
        score: (N,) float64 squared Mahalanobis distance (``inf`` for a row that
            could not be scored).
        threshold: tau, in the same units as ``score``.
        reasons: N strings, ``""`` for an accepted row, otherwise why it was
            rejected.
    """

    accepted: np.ndarray
    score: np.ndarray
    threshold: float
    reasons: tuple[str, ...]


def _check_matrix(X, name: str, dim: int | None = None, finite: bool = True) -> np.ndarray:
    """Return X as a float64 (N, D) array or raise naming the argument and shapes."""
    want = f"(N, {dim})" if dim is not None else "(N, D)"
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputValidationError(f"{name}: expected a numeric array {want}: {exc}") from None
    if X.ndim != 2:
        hint = " (use x.reshape(1, -1) for a single embedding)" if X.ndim == 1 else ""
        raise InputValidationError(
            f"{name}: expected a 2-D array {want}, received shape {X.shape}{hint}")
    if X.shape[0] == 0:
        raise InputValidationError(f"{name}: expected at least one row {want}, received shape {X.shape}")
    if dim is not None and X.shape[1] != dim:
        raise InputValidationError(
            f"{name}: expected width {dim} as seen in fit {want}, received shape {X.shape}")
    if finite:
        bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
        if bad.size:
            raise InputValidationError(
                f"{name}: rows {bad[:5].tolist()} hold NaN or inf ({bad.size} of {X.shape[0]})")
    return X


def _action_codes(actions, n: int) -> tuple[np.ndarray, tuple[str, ...]]:
    """Integer action code per row and the action names; ``None`` rows get a code of their own."""
    if len(actions) != n:
        raise InputValidationError(f"actions: expected {n} labels (one per row of X), received {len(actions)}")
    names: dict[str, int] = {}
    codes = np.empty(n, dtype=np.int64)
    for i, a in enumerate(actions):
        if a is not None and not isinstance(a, str):
            raise InputValidationError(f"actions[{i}]: expected a str or None, received {type(a).__name__}")
        key = a if a is not None else f"\x00unlabelled-{i}"  # each unlabelled prompt: its own action
        codes[i] = names.setdefault(key, len(names))
    return codes, tuple(names)


def _shrunk_covariance(R: np.ndarray, shrinkage, centered: bool) -> tuple[np.ndarray, float]:
    """Covariance of rows R and the shrinkage coefficient actually used.

    ``centered=True`` treats R as residuals already centred (class-conditional).
    """
    from sklearn.covariance import OAS, LedoitWolf

    if shrinkage == "ledoit-wolf":
        est = LedoitWolf(store_precision=False, assume_centered=centered).fit(R)
        return est.covariance_, float(est.shrinkage_)
    if shrinkage == "oas":
        est = OAS(store_precision=False, assume_centered=centered).fit(R)
        return est.covariance_, float(est.shrinkage_)
    # A fixed coefficient is sklearn's shrunk_covariance((1-s) S + s tr(S)/D I), written
    # out because leave-one-out calls it N times and sklearn's input checks dominate.
    s = float(shrinkage)
    C = R if centered else R - R.mean(axis=0)
    emp = C.T @ C / R.shape[0]
    out = (1.0 - s) * emp
    out.flat[:: emp.shape[0] + 1] += s * np.trace(emp) / emp.shape[0]
    return out, s


def _whitening_factor(cov: np.ndarray) -> np.ndarray | None:
    """``W`` with ``W @ W.T == inv(cov)`` (upper-triangular ``L^-T``), or None if singular."""
    from scipy.linalg import cholesky, solve_triangular

    try:
        L = cholesky(cov, lower=True)
    except np.linalg.LinAlgError:
        return None
    # For a rank-r matrix the Schur complement after r pivots is zero up to
    # round-off, so a rank-deficient covariance shows a ~1e-16 relative pivot
    # even when the factorisation itself "succeeds".
    pivots = np.diag(L) ** 2
    if not np.isfinite(pivots).all() or pivots.min() <= pivots.max() * 1e-12:
        return None
    return np.ascontiguousarray(solve_triangular(L, np.eye(cov.shape[0]), lower=True).T)


@dataclass(frozen=True)
class _Fit:
    """The arrays one fit produces (a full fit or one left-out fold)."""

    means: np.ndarray      # (K, D): one row (pooled) or one per action
    covariance: np.ndarray  # (D, D)
    whitening: np.ndarray   # (D, D)
    shrinkage: float


def _fit_arrays(X: np.ndarray, codes: np.ndarray | None, shrinkage) -> _Fit:
    """Means and shrunk covariance; ``codes`` given: per-action means, within-action covariance."""
    if codes is None:
        means = X.mean(axis=0, keepdims=True)
        cov, used = _shrunk_covariance(X, shrinkage, centered=False)
    else:
        uniq, inv = np.unique(codes, return_inverse=True)
        means = np.zeros((len(uniq), X.shape[1]))
        np.add.at(means, inv, X)
        means /= np.bincount(inv)[:, None]
        cov, used = _shrunk_covariance(X - means[inv], shrinkage, centered=True)
    whitening = _whitening_factor(cov)
    if whitening is None:
        raise InputValidationError(
            f"X: covariance is singular (N={X.shape[0]}, D={X.shape[1]}, shrinkage={used:g}); "
            "use shrinkage='ledoit-wolf' or a float > 0")
    return _Fit(means, cov, whitening, used)


_D2_MEMO_SIZE = 256
"""Embeddings whose d^2 a scorer keeps (one-row calls only)."""


def _min_d2(X: np.ndarray, means: np.ndarray, whitening: np.ndarray,
            whitened_means: np.ndarray | None = None) -> np.ndarray:
    """Smallest squared Mahalanobis distance of each row of X to the rows of ``means``.

    ``whitened_means`` is ``means @ whitening`` when the caller keeps it (the same product,
    computed once: it is K x D x D flops, most of a one-prompt call)."""
    Z = X @ whitening
    M = means @ whitening if whitened_means is None else whitened_means
    best = np.empty(X.shape[0])
    rows = max(1, (1 << 20) // max(1, M.size))  # bound the (rows, K, D) differences to ~8 MB
    for i in range(0, X.shape[0], rows):
        # Differences, not the |z|^2 - 2 z.m + |m|^2 expansion: each d^2 stays exact (no cancellation).
        d = Z[i:i + rows, None, :] - M[None, :, :]
        best[i:i + rows] = np.einsum("nkd,nkd->nk", d, d).min(axis=1)
    return best


def weighted_conformal_quantile(scores: np.ndarray, accept: float, weights: np.ndarray | None = None) -> float:
    """The split-conformal threshold, with optional weights per score.

    Unweighted: the ceil((n+1)·accept)-th smallest score (the largest when that
    exceeds n), so for exchangeable held-out scores ``P(new ID score <= tau) >=
    accept``. Weighted: the smallest score whose cumulative weight reaches
    ``accept·(n+1)/n`` with n the effective sample size ``1/sum(w^2)`` (weights
    normalised to sum 1); with equal weights both rules give the same value. The
    cumulative weight is compared with a 1e-9 slack, so float noise (a decimal
    ``accept`` such as 0.95 is not exact in binary) never moves the rank up by one.

    Args:
        scores: (M,) finite scores.
        accept: target share in (0, 1).
        weights: (M,) positive weights, or None for equal weights.
    """
    s = np.asarray(scores, dtype=np.float64)
    order = np.argsort(s, kind="stable")
    w = np.full(len(s), 1.0 / len(s)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w[order] / w.sum()
    n_eff = 1.0 / float(np.sum(w ** 2))
    level = accept * (n_eff + 1.0) / n_eff
    cum = np.cumsum(w)
    k = int(np.searchsorted(cum, level - 1e-9, side="left"))
    return float(s[order][min(k, len(s) - 1)])


def _in_sample_percentile(scores: np.ndarray, accept: float) -> float:
    """The paper's rule: the plain ``100·accept`` percentile (linear interpolation)."""
    return float(np.percentile(scores, 100.0 * accept))


class MahalanobisScorer:
    """Squared Mahalanobis distance to the ID prompt embeddings, with a threshold.

    Args:
        shrinkage: ``"ledoit-wolf"`` (default), ``"oas"`` or a float in [0, 1]
            (convex weight on ``trace(S)/D * I``). Shrinkage keeps the covariance
            invertible when N < D; ``0.0`` with N <= D is refused.
        encoder_name: name of the encoder that made the embeddings, written to
            and checked by :meth:`save` / :meth:`load`.
        class_conditional: score by the smallest d^2 to one mean per action,
            with a covariance shared by all actions (Lee et al. 2018); ``fit``
            then needs ``actions``.

    Fitted attributes: ``mean_`` (D,) mean of all prompts, ``means_`` (K, D) the
    centres scored against (``mean_[None]`` when pooled), ``classes_`` (K action
    names, empty when pooled), ``covariance_`` (D, D), ``whitening_`` (D, D) with
    ``whitening_ @ whitening_.T == inv(covariance_)``, ``shrinkage_``,
    ``n_features_in_``, ``n_prompts_``; after :meth:`calibrate`: ``threshold_``,
    ``accept_``, ``calibration_method_``, ``calibration_scores_`` (M,),
    ``calibration_weights_`` (M,), ``threshold_rule_``.
    """

    def __init__(self, shrinkage="ledoit-wolf", encoder_name: str | None = None,
                 class_conditional: bool = False):
        self.shrinkage = shrinkage
        self.encoder_name = encoder_name
        self.class_conditional = class_conditional

    # ------------------------------------------------------------------ fit
    def _check_shrinkage(self):
        s = self.shrinkage
        if s in ("ledoit-wolf", "oas"):
            return
        if isinstance(s, (int, float)) and not isinstance(s, bool) and 0.0 <= float(s) <= 1.0:
            return
        raise InputValidationError(
            f"shrinkage: expected 'ledoit-wolf', 'oas' or a float in [0, 1], received {s!r}")

    def fit(self, X, actions=None) -> MahalanobisScorer:
        """Fit mean(s) and shrunk covariance on ID embeddings.

        Args:
            X: (N, D) ID prompt embeddings, N >= 2, all finite.
            actions: optional N action labels (str, or None for "no action").
                They make :meth:`calibrate` action-aware; with
                ``class_conditional=True`` they are required and each action
                gets its own mean.

        Returns:
            self. Any previous threshold is cleared.
        """
        self._check_shrinkage()
        X = _check_matrix(X, "X")
        if X.shape[0] < 2:
            raise InputValidationError(f"X: expected at least 2 rows to fit a covariance, received shape {X.shape}")
        codes, names = (None, ()) if actions is None else _action_codes(list(actions), X.shape[0])
        if self.class_conditional and codes is None:
            raise InputValidationError("actions: class_conditional=True needs one action label per prompt")
        fitted = _fit_arrays(X, codes if self.class_conditional else None, self.shrinkage)
        self.mean_ = X.mean(axis=0)
        self.means_ = fitted.means
        self.classes_ = tuple(n if not n.startswith("\x00") else "" for n in names) if self.class_conditional else ()
        self.covariance_ = fitted.covariance
        self.whitening_ = fitted.whitening
        self.shrinkage_ = fitted.shrinkage
        self.n_features_in_ = X.shape[1]
        self.n_prompts_ = X.shape[0]
        # Kept in memory only, for left-out calibration.
        self._X_fit, self._codes_fit = X, codes
        for attr in ("threshold_", "accept_", "calibration_method_", "calibration_scores_",
                     "calibration_weights_", "threshold_rule_"):
            self.__dict__.pop(attr, None)
        return self

    def _require(self, attr: str, what: str):
        if not hasattr(self, attr):
            todo = "fit(X)" if what == "fitted" else "calibrate()"
            raise NotFittedError(f"MahalanobisScorer is not {what}; call {todo} first")

    # ---------------------------------------------------------------- score
    def score(self, X) -> np.ndarray:
        """Squared Mahalanobis distance of each row (higher = riskier).

        Args:
            X: (N, D) embeddings, finite.

        Returns:
            (N,) float64 d^2 values (class-conditional: the smallest over actions).
        """
        self._require("mean_", "fitted")
        X = _check_matrix(X, "X", self.n_features_in_)
        return self._d2(X)

    def _d2(self, X: np.ndarray) -> np.ndarray:
        """:meth:`score` without input checks (benchmarks time the bare kernel).

        One row at a time (a streaming session asks about the same prompt every step): d^2 is
        kept per embedding (its exact bytes) for the current fit, so a repeated prompt costs a
        lookup instead of a (D, D) product. The kept value is the one computed for those bytes.
        """
        if X.shape[0] != 1:
            return _min_d2(X, self.means_, self.whitening_, self._whitened_means())
        memo, lock = self._d2_memo()
        key = np.ascontiguousarray(X, dtype=np.float64).tobytes()
        with lock:  # sessions in several threads may share one scorer
            d2 = memo.get(key)
            if d2 is not None:
                memo.move_to_end(key)
                return d2.copy()
        d2 = _min_d2(X, self.means_, self.whitening_, self._whitened_means())
        with lock:
            memo[key] = d2.copy()
            while len(memo) > _D2_MEMO_SIZE:
                memo.popitem(last=False)
        return d2

    def _d2_memo(self) -> tuple:
        """(d^2 per embedding, its lock) of this fit (a refit, a load or a copy with new arrays starts afresh)."""
        means, whitening = self.means_, self.whitening_
        kept = self.__dict__.get("_d2_kept")
        if kept is None or kept[0] is not means or kept[1] is not whitening:
            kept = (means, whitening, OrderedDict(), threading.Lock())
            self.__dict__["_d2_kept"] = kept
        return kept[2], kept[3]

    def _whitened_means(self) -> np.ndarray:
        """``means_ @ whitening_``, kept while both arrays are the same objects (a refit or a load
        assigns new ones)."""
        means, whitening = self.means_, self.whitening_
        cached = self.__dict__.get("_whitened")
        if cached is None or cached[0] is not means or cached[1] is not whitening:
            cached = (means, whitening, means @ whitening)
            self.__dict__["_whitened"] = cached
        return cached[2]

    def decision_function(self, X) -> np.ndarray:
        """``score(X) - threshold_``: positive means rejected (higher = riskier)."""
        self._require("threshold_", "calibrated")
        return self.score(X) - self.threshold_

    # ------------------------------------------------------------ calibrate
    def calibrate(self, X_cal=None, accept: float = 0.95, method: str | None = None,
                  n_splits: int = 5, seed: int = 0, n_repeats: int = 10,
                  balance_actions: bool = True) -> MahalanobisScorer:
        """Set ``threshold_`` so that a share ``accept`` of new ID phrasings pass.

        Args:
            X_cal: (M, D) held-out ID embeddings, or None to estimate from the
                training embeddings.
            accept: target ID acceptance in (0, 1), e.g. 0.95 for tau_95.
            method: ``"loo"`` (default when ``X_cal`` is None): each training
                prompt scored by a model fitted without it; action-aware when
                ``fit`` got actions (sibling correction, single-phrasing
                actions skipped; see the module docstring).
                ``"crossfit"``: K-fold, each fold scored by a model fitted
                without it (on small N a fold's model has seen 20 % fewer
                prompts, so tau overshoots; kept for comparison and large N).
                ``"holdout"`` (default when ``X_cal`` is given).
                ``"in-sample"``: the paper's percentile of the training prompts'
                own scores. **Biased** low; kept for reproduction.
            n_splits, seed, n_repeats: K, fold seed and K-fold repeats (seeds
                ``seed .. seed + n_repeats - 1``, pooled) for ``"crossfit"``.
            balance_actions: with actions, weight each left-out score by
                1/(phrasings of its action) so every action counts the same
                (the promise is then "a new phrasing of any known action").

        The threshold for ``"loo"``, ``"crossfit"`` and ``"holdout"`` is the
        split-conformal rank of :func:`weighted_conformal_quantile`. Prompts
        pass when ``score <= threshold_``.

        Returns:
            self.
        """
        self._require("mean_", "fitted")
        _check_accept(accept)
        method = method or ("loo" if X_cal is None else "holdout")
        if method not in METHODS:
            raise InputValidationError(f"method: expected one of {METHODS}, received {method!r}")
        weights = None
        if method == "holdout":
            if X_cal is None:
                raise InputValidationError("X_cal: method='holdout' needs held-out ID embeddings, received None")
            scores = self.score(X_cal)
            self._calibration_rows = None  # rows of X_cal, not of the training set
            tau = weighted_conformal_quantile(scores, accept)
        else:
            if X_cal is not None:
                raise InputValidationError(f"X_cal: method={method!r} uses the training prompts; pass X_cal=None")
            if not hasattr(self, "_X_fit"):
                raise NotFittedError("training embeddings are not in memory (loaded from file?); "
                                     "refit, or calibrate with X_cal")
            self._calibration_rows = np.tile(np.arange(self._X_fit.shape[0]), n_repeats if method == "crossfit" else 1)
            if method == "loo":
                scores, weights = self._loo_scores(balance_actions)
                tau = weighted_conformal_quantile(scores, accept, weights)
            elif method == "crossfit":
                if not (isinstance(n_repeats, int) and n_repeats >= 1):
                    raise InputValidationError(f"n_repeats: expected an int >= 1, received {n_repeats!r}")
                scores = np.concatenate([self._crossfit_scores(n_splits, seed + r)
                                         for r in range(n_repeats)])
                tau = weighted_conformal_quantile(scores, accept)
            else:
                scores = _min_d2(self._X_fit, self.means_, self.whitening_)
                tau = _in_sample_percentile(scores, accept)
        scores = np.asarray(scores, dtype=np.float64)
        self.calibration_scores_ = scores
        self.calibration_weights_ = (np.full(len(scores), 1.0 / len(scores)) if weights is None
                                     else np.asarray(weights, dtype=np.float64))
        self.calibration_method_ = method
        self.threshold_ = tau
        self.accept_ = float(accept)
        self.threshold_rule_ = "accept"
        return self

    def _loo_scores(self, balance_actions: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Left-out d^2 of the training prompts that have a known action, and their weights."""
        X, codes = self._X_fit, self._codes_fit
        n = X.shape[0]
        if n > LOO_MAX_PROMPTS:
            raise InputValidationError(
                f"method='loo' fits N={n} models; above {LOO_MAX_PROMPTS} prompts use method='crossfit'")
        if n < 3:
            raise InputValidationError(f"X: method='loo' needs at least 3 prompts, received {n}")
        rows = np.arange(n)
        if codes is not None:
            counts = np.bincount(codes)
            rows = np.flatnonzero(counts[codes] >= 2)
            if rows.size == 0:
                raise InputValidationError(
                    "actions: every action has a single phrasing, so no left-out prompt resembles "
                    "a new phrasing of a known action; give >= 2 phrasings per action or drop the actions")
        cc = codes if self.class_conditional else None
        out = np.empty(rows.size)
        keep = np.ones(n, dtype=bool)
        for j, i in enumerate(rows):
            keep[i] = False
            fold = _fit_arrays(X[keep], None if cc is None else cc[keep], self.shrinkage)
            out[j] = _min_d2(X[i:i + 1], fold.means, fold.whitening)[0]
            keep[i] = True
        self._calibration_rows = rows
        if codes is None:
            return out, None
        m = np.bincount(codes)[codes[rows]].astype(np.float64)
        # A left-out phrasing meets m-1 siblings, a new one meets m. For Gaussian
        # actions with a known shared covariance, x - mean_m has covariance
        # (1 + 1/m) Sigma, so E[d^2] scales by (1 + 1/m) / (1 + 1/(m-1)) = 1 - 1/m^2
        # (0.75 for m=2): without it, actions with 2-3 phrasings set a loose tau.
        out *= 1.0 - 1.0 / m ** 2
        return out, (1.0 / m if balance_actions else None)

    def _crossfit_scores(self, n_splits: int, seed: int) -> np.ndarray:
        """Out-of-fold d^2 of every training row, for one K-fold split."""
        from sklearn.model_selection import KFold

        X, codes = self._X_fit, self._codes_fit
        if not (isinstance(n_splits, int) and 2 <= n_splits <= X.shape[0] // 2):
            raise InputValidationError(
                f"n_splits: expected an int in [2, N/2] with N={X.shape[0]}, received {n_splits!r}")
        cc = codes if self.class_conditional else None
        out = np.empty(X.shape[0])
        for train, held in KFold(n_splits, shuffle=True, random_state=seed).split(X):
            fold = _fit_arrays(X[train], None if cc is None else cc[train], self.shrinkage)
            out[held] = _min_d2(X[held], fold.means, fold.whitening)
        return out

    def threshold_for(self, accept: float) -> float:
        """Threshold the stored calibration scores give for another ID share.

        Same rule as :meth:`calibrate` used (conformal rank, or the in-sample
        percentile), without refitting; e.g. tau_90 next to a tau_95 calibration.
        """
        self._require("calibration_scores_", "calibrated")
        _check_accept(accept)
        if self.calibration_method_ == "in-sample":
            return _in_sample_percentile(self.calibration_scores_, accept)
        return weighted_conformal_quantile(self.calibration_scores_, accept, self.calibration_weights_)

    def with_accept(self, accept: float) -> MahalanobisScorer:
        """A copy re-thresholded at another ID share from the stored calibration scores.

        Works on a loaded file (no refit); fitted arrays are shared, not copied.
        """
        tau = self.threshold_for(accept)
        other = copy.copy(self)
        other.threshold_, other.accept_, other.threshold_rule_ = tau, float(accept), "accept"
        return other

    def with_threshold(self, threshold: float, rule: str = "manual") -> MahalanobisScorer:
        """A copy with ``threshold_`` set directly (e.g. the F1-optimal tau).

        ``accept_`` becomes the share of the calibration scores (weighted) at or
        below it, i.e. the estimated share of new ID phrasings that pass.
        """
        self._require("calibration_scores_", "calibrated")
        if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold > 0):
            raise InputValidationError(f"threshold: expected a finite d^2 > 0, received {threshold!r}")
        if rule not in THRESHOLD_RULES:
            raise InputValidationError(f"rule: expected one of {THRESHOLD_RULES}, received {rule!r}")
        w = self.calibration_weights_ / self.calibration_weights_.sum()
        share = float(np.sum(w[self.calibration_scores_ <= threshold]))
        other = copy.copy(self)
        other.threshold_, other.threshold_rule_ = float(threshold), rule
        other.accept_ = min(max(share, 1e-6), 1 - 1e-6)
        return other

    # --------------------------------------------------------------- decide
    def decide(self, X) -> SemanticDecision:
        """Accept or reject each embedding; a non-finite row is rejected, never raised.

        Args:
            X: (N, D) embeddings.

        Returns:
            :class:`SemanticDecision`.

        Raises:
            NotFittedError: not calibrated.
            InputValidationError: X is not (N, D) with the fitted D (a wiring
                error, not a property of one prompt).
        """
        self._require("threshold_", "calibrated")
        X = _check_matrix(X, "X", self.n_features_in_, finite=False)
        finite = np.isfinite(X).all(axis=1)
        score = np.full(X.shape[0], np.inf)
        if finite.any():
            score[finite] = self._d2(X[finite])
        accepted = finite & (score <= self.threshold_)
        reasons = tuple(
            "" if ok else
            ("embedding holds NaN or inf" if not fin else
             f"semantic OOD: d^2={s:.1f} > tau={self.threshold_:.1f}")
            for ok, fin, s in zip(accepted, finite, score)
        )
        accepted.setflags(write=False)
        score.setflags(write=False)
        return SemanticDecision(accepted, score, float(self.threshold_), reasons)

    # ------------------------------------------------------------ save/load
    def save(self, path):
        """Write a single ``.npz`` (no pickle), see :func:`flowguard.calibration_file.save_scorer`."""
        from .calibration_file import save_scorer

        self._require("threshold_", "calibrated")
        return save_scorer(self, path)

    @classmethod
    def load(cls, path, encoder_name: str | None = None, dim: int | None = None,
             expected_sha256: str | None = None) -> MahalanobisScorer:
        """Read a file written by :meth:`save`, checking integrity and compatibility.

        See :func:`flowguard.calibration_file.load_scorer` for the checks and
        the errors (all :class:`~flowguard.errors.CalibrationFileError`).
        ``expected_sha256`` pins the file's content hash (:func:`file_sha256`).
        """
        from .calibration_file import load_scorer

        return load_scorer(cls, path, encoder_name=encoder_name, dim=dim, expected_sha256=expected_sha256)


def _check_accept(accept) -> None:
    if not (isinstance(accept, (int, float)) and not isinstance(accept, bool) and 0.0 < float(accept) < 1.0):
        raise InputValidationError(f"accept: expected a float in (0, 1), received {accept!r}")
