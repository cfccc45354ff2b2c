"""Stage 1: the semantic OOD gate, a shrunk-covariance Mahalanobis scorer.

A prompt embedding x is scored by its squared Mahalanobis distance to the
in-distribution (ID) training prompts, ``d^2 = (x - mean_)^T Sigma^-1 (x - mean_)``
(SafeFlow eq. 3). **Higher means riskier**: ``decision_function > 0`` and
``accepted == False`` mean the same thing everywhere in flowguard.

The threshold ``threshold_`` is set by :meth:`MahalanobisScorer.calibrate`. By
default it is a cross-fitted quantile: each fold of the training prompts is
scored by a model fitted without it, so tau reflects how *new* ID phrasings
score. The paper's in-sample percentile (tau from the very prompts the
covariance was fitted on) is available as ``method="in-sample"`` but is biased
low: with N ~ D, in-sample d^2 is far smaller than that of new prompts, and only
a few percent of new ID phrasings pass at its tau_95.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import (
    CalibrationFileError,
    ChecksumMismatchError,
    EncoderMismatchError,
    InputValidationError,
    NotFittedError,
)

SCHEMA_VERSION = 1
_ARRAY_KEYS = ("mean", "covariance", "whitening", "calibration_scores")
_METHODS = ("crossfit", "holdout", "in-sample")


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


def _shrunk_covariance(X: np.ndarray, shrinkage) -> tuple[np.ndarray, float]:
    """Covariance estimate and the shrinkage coefficient actually used."""
    from sklearn.covariance import OAS, LedoitWolf, empirical_covariance, shrunk_covariance

    if shrinkage == "ledoit-wolf":
        est = LedoitWolf(store_precision=False).fit(X)
        return est.covariance_, float(est.shrinkage_)
    if shrinkage == "oas":
        est = OAS(store_precision=False).fit(X)
        return est.covariance_, float(est.shrinkage_)
    emp = empirical_covariance(X)
    return shrunk_covariance(emp, shrinkage=float(shrinkage)), float(shrinkage)


def _conformal_quantile(scores: np.ndarray, accept: float) -> float:
    """The ceil((n+1)·accept)-th smallest score (the largest when that is n+1).

    For exchangeable held-out scores this gives P(new ID score <= tau) >= accept.
    """
    s = np.sort(scores)
    k = min(len(s), math.ceil((len(s) + 1) * accept))
    return float(s[max(k, 1) - 1])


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

    Fitted attributes: ``mean_`` (D,), ``covariance_`` (D, D), ``whitening_``
    (D, D) with ``whitening_ @ whitening_.T == inv(covariance_)``, ``shrinkage_``,
    ``n_features_in_``, ``n_prompts_``; after :meth:`calibrate`: ``threshold_``,
    ``accept_``, ``calibration_method_``, ``calibration_scores_``.
    """

    def __init__(self, shrinkage="ledoit-wolf", encoder_name: str | None = None):
        self.shrinkage = shrinkage
        self.encoder_name = encoder_name

    # ------------------------------------------------------------------ fit
    def _check_shrinkage(self):
        s = self.shrinkage
        if s in ("ledoit-wolf", "oas"):
            return
        if isinstance(s, (int, float)) and not isinstance(s, bool) and 0.0 <= float(s) <= 1.0:
            return
        raise InputValidationError(
            f"shrinkage: expected 'ledoit-wolf', 'oas' or a float in [0, 1], received {s!r}")

    def fit(self, X) -> "MahalanobisScorer":
        """Fit mean and shrunk covariance on ID embeddings.

        Args:
            X: (N, D) ID prompt embeddings, N >= 2, all finite.

        Returns:
            self. Any previous threshold is cleared.
        """
        self._check_shrinkage()
        X = _check_matrix(X, "X")
        if X.shape[0] < 2:
            raise InputValidationError(f"X: expected at least 2 rows to fit a covariance, received shape {X.shape}")
        cov, used = _shrunk_covariance(X, self.shrinkage)
        # Factor once at fit: Sigma = L L^T, whitening_ = L^-T, so scoring is one
        # matmul and never inverts. Cholesky is ~10x cheaper than eigh, which
        # matters for the 50 fold fits of repeated cross-fitting.
        whitening = _whitening_factor(cov)
        if whitening is None:
            raise InputValidationError(
                f"X: covariance is singular (N={X.shape[0]}, D={X.shape[1]}, shrinkage={used:g}); "
                "use shrinkage='ledoit-wolf' or a float > 0")
        self.mean_ = X.mean(axis=0)
        self.covariance_ = cov
        self.whitening_ = whitening
        self.shrinkage_ = used
        self.n_features_in_ = X.shape[1]
        self.n_prompts_ = X.shape[0]
        self._X_fit = X  # kept in memory only, for cross-fitted calibration
        for attr in ("threshold_", "accept_", "calibration_method_", "calibration_scores_"):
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
            (N,) float64 d^2 values.
        """
        self._require("mean_", "fitted")
        X = _check_matrix(X, "X", self.n_features_in_)
        return self._d2(X)

    def _d2(self, X: np.ndarray) -> np.ndarray:
        Z = (X - self.mean_) @ self.whitening_
        return np.einsum("ij,ij->i", Z, Z)

    def decision_function(self, X) -> np.ndarray:
        """``score(X) - threshold_``: positive means rejected (higher = riskier)."""
        self._require("threshold_", "calibrated")
        return self.score(X) - self.threshold_

    # ------------------------------------------------------------ calibrate
    def calibrate(self, X_cal=None, accept: float = 0.95, method: str | None = None,
                  n_splits: int = 5, seed: int = 0, n_repeats: int = 10) -> "MahalanobisScorer":
        """Set ``threshold_`` so that a share ``accept`` of ID prompts pass.

        Args:
            X_cal: (M, D) held-out ID embeddings, or None to cross-fit on the
                training embeddings.
            accept: target ID acceptance in (0, 1), e.g. 0.95 for tau_95.
            method: ``"crossfit"`` (default when ``X_cal`` is None): K-fold,
                each fold scored by a model fitted without it; ``"holdout"``
                (default when ``X_cal`` is given); ``"in-sample"``: the paper's
                percentile of the training prompts' own scores. **Biased**: the
                covariance has seen those prompts, so new ID phrasings score far
                higher and most of them get rejected; kept for reproduction.
            n_splits: folds for ``"crossfit"``.
            seed: fold shuffling seed.
            n_repeats: ``"crossfit"`` repeats K-fold with seeds ``seed ..
                seed + n_repeats - 1`` and pools the out-of-fold scores. With
                ~100 prompts one K-fold split moves tau_95 by +-20% (the top
                few scores are sparse); pooling 10 repeats steadies it.

        The threshold for ``"crossfit"`` and ``"holdout"`` is the
        ceil((M+1)·accept)-th smallest of the M calibration scores (split
        conformal), so a new exchangeable ID prompt passes with probability
        >= accept. Prompts pass when ``score <= threshold_``.

        Returns:
            self.
        """
        self._require("mean_", "fitted")
        if not (isinstance(accept, (int, float)) and 0.0 < float(accept) < 1.0):
            raise InputValidationError(f"accept: expected a float in (0, 1), received {accept!r}")
        method = method or ("crossfit" if X_cal is None else "holdout")
        if method not in _METHODS:
            raise InputValidationError(f"method: expected one of {_METHODS}, received {method!r}")
        if method == "holdout":
            if X_cal is None:
                raise InputValidationError("X_cal: method='holdout' needs held-out ID embeddings, received None")
            scores = self.score(X_cal)
            tau = _conformal_quantile(scores, accept)
        else:
            if X_cal is not None:
                raise InputValidationError(f"X_cal: method={method!r} uses the training prompts; pass X_cal=None")
            if not hasattr(self, "_X_fit"):
                raise NotFittedError("training embeddings are not in memory (loaded from file?); "
                                     "refit, or calibrate with X_cal")
            if method == "crossfit":
                if not (isinstance(n_repeats, int) and n_repeats >= 1):
                    raise InputValidationError(f"n_repeats: expected an int >= 1, received {n_repeats!r}")
                scores = np.concatenate([self._crossfit_scores(n_splits, seed + r)
                                         for r in range(n_repeats)])
                tau = _conformal_quantile(scores, accept)
            else:
                scores = self._d2(self._X_fit)
                tau = _in_sample_percentile(scores, accept)
        self.threshold_ = tau
        self.accept_ = float(accept)
        self.calibration_method_ = method
        self.calibration_scores_ = np.asarray(scores, dtype=np.float64)
        return self

    def threshold_for(self, accept: float) -> float:
        """Threshold the current calibration scores give for another ID share.

        Same rule as :meth:`calibrate` used (conformal rank, or the in-sample
        percentile), without refitting; e.g. tau_90 next to a tau_95 calibration.
        """
        self._require("threshold_", "calibrated")
        if not (isinstance(accept, (int, float)) and 0.0 < float(accept) < 1.0):
            raise InputValidationError(f"accept: expected a float in (0, 1), received {accept!r}")
        if self.calibration_method_ == "in-sample":
            return _in_sample_percentile(self.calibration_scores_, accept)
        return _conformal_quantile(self.calibration_scores_, accept)

    def with_accept(self, accept: float) -> "MahalanobisScorer":
        """A copy re-thresholded at another ID share from the stored calibration scores.

        Works on a loaded file (no refit); fitted arrays are shared, not copied.
        """
        tau = self.threshold_for(accept)
        other = copy.copy(self)
        other.threshold_, other.accept_ = tau, float(accept)
        return other

    def _crossfit_scores(self, n_splits: int, seed: int) -> np.ndarray:
        """Out-of-fold d^2 of every training row, for one K-fold split."""
        from sklearn.model_selection import KFold

        X = self._X_fit
        if not (isinstance(n_splits, int) and 2 <= n_splits <= X.shape[0] // 2):
            raise InputValidationError(
                f"n_splits: expected an int in [2, N/2] with N={X.shape[0]}, received {n_splits!r}")
        out = np.empty(X.shape[0])
        for train, held in KFold(n_splits, shuffle=True, random_state=seed).split(X):
            fold = MahalanobisScorer(self.shrinkage).fit(X[train])
            out[held] = fold._d2(X[held])
        return out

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
    def _arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean_, "covariance": self.covariance_, "whitening": self.whitening_,
                "calibration_scores": self.calibration_scores_}

    def save(self, path) -> Path:
        """Write a single ``.npz`` (no pickle): arrays plus JSON metadata.

        The metadata holds the schema version, encoder name and dimension,
        shrinkage, threshold, accept share, number of prompts, calibration
        method and a sha256 over the arrays. Written atomically.
        """
        self._require("threshold_", "calibrated")
        arrays = self._arrays()
        meta = {
            "schema_version": SCHEMA_VERSION,
            "encoder_name": self.encoder_name,
            "dim": int(self.n_features_in_),
            "shrinkage": self.shrinkage,
            "shrinkage_used": self.shrinkage_,
            "threshold": self.threshold_,
            "accept": self.accept_,
            "n_prompts": int(self.n_prompts_),
            "calibration_method": self.calibration_method_,
            "sha256": _checksum(arrays),
        }
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, metadata=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path, encoder_name: str | None = None, dim: int | None = None) -> "MahalanobisScorer":
        """Read a file written by :meth:`save`, checking integrity and compatibility.

        Args:
            path: the ``.npz``.
            encoder_name: if given, the file must have been made with this encoder.
            dim: if given, the file's embedding width must equal it.

        Raises:
            FileNotFoundError: no such file.
            CalibrationFileError: truncated/unreadable, missing keys, bad schema.
            ChecksumMismatchError: arrays do not match the stored checksum.
            EncoderMismatchError: other encoder or dimension than asked for.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"calibration file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                present = set(data.files)
                missing = [k for k in ("metadata", *_ARRAY_KEYS) if k not in present]
                if missing:
                    raise CalibrationFileError(f"{path}: missing keys {missing}; re-run flowguard calibrate")
                raw = {k: data[k] for k in ("metadata", *_ARRAY_KEYS)}
        except CalibrationFileError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
            raise CalibrationFileError(
                f"{path}: not a readable calibration file (truncated or corrupted: {exc}); "
                "re-run flowguard calibrate") from None
        meta = _parse_meta(path, raw.pop("metadata"))
        if _checksum(raw) != meta["sha256"]:
            raise ChecksumMismatchError(f"{path}: arrays do not match the stored sha256; the file "
                                        "was modified or corrupted, re-run flowguard calibrate")
        if encoder_name is not None and meta["encoder_name"] != encoder_name:
            raise EncoderMismatchError(
                f"{path}: made with encoder {meta['encoder_name']!r}, expected {encoder_name!r}; "
                "calibrate again with this encoder")
        if dim is not None and meta["dim"] != dim:
            raise EncoderMismatchError(f"{path}: embedding dim {meta['dim']}, expected {dim}")
        D = meta["dim"]
        shapes = {"mean": (D,), "covariance": (D, D), "whitening": (D, D)}
        for k, shp in shapes.items():
            if raw[k].shape != shp or raw[k].dtype != np.float64:
                raise CalibrationFileError(f"{path}: array {k!r} is {raw[k].dtype}{raw[k].shape}, "
                                           f"expected float64{shp}")
        obj = cls(meta["shrinkage"], meta["encoder_name"])
        obj.mean_, obj.covariance_, obj.whitening_ = raw["mean"], raw["covariance"], raw["whitening"]
        obj.calibration_scores_ = raw["calibration_scores"]
        obj.shrinkage_ = meta["shrinkage_used"]
        obj.n_features_in_ = D
        obj.n_prompts_ = meta["n_prompts"]
        obj.threshold_ = meta["threshold"]
        obj.accept_ = meta["accept"]
        obj.calibration_method_ = meta["calibration_method"]
        return obj


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


_META_TYPES = {"schema_version": int, "encoder_name": (str, type(None)), "dim": int,
               "shrinkage": (str, int, float), "shrinkage_used": (int, float),
               "threshold": (int, float), "accept": (int, float), "n_prompts": int,
               "calibration_method": str, "sha256": str}


def _parse_meta(path: Path, raw: np.ndarray) -> dict:
    try:
        meta = json.loads(str(raw[()]))
    except (ValueError, TypeError) as exc:
        raise CalibrationFileError(f"{path}: metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise CalibrationFileError(f"{path}: metadata must be a JSON object")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise CalibrationFileError(f"{path}: schema_version {meta.get('schema_version')!r}, this "
                                   f"flowguard reads {SCHEMA_VERSION}; re-run flowguard calibrate")
    for k, t in _META_TYPES.items():
        if k not in meta or not isinstance(meta[k], t) or isinstance(meta[k], bool):
            raise CalibrationFileError(f"{path}: metadata key {k!r} missing or of the wrong type")
    if meta["calibration_method"] not in _METHODS:
        raise CalibrationFileError(f"{path}: unknown calibration_method {meta['calibration_method']!r}")
    return meta
