"""The Stage-1 calibration file: one ``.npz`` of arrays and JSON metadata, no pickle.

Integrity: the metadata holds a sha256 over *everything else in the file* (the
canonical JSON of the other metadata keys, then every array's name, dtype,
shape and bytes), so an edited threshold fails to load just like an edited
covariance. Independently, :func:`file_sha256` hashes the file's bytes; a Gate
configuration pins that value (``[semantic] calibration_sha256``) so a file
re-made by someone else (with a valid inner checksum) is refused too.

Reading never trusts sizes written in the file: the whole file is read once
(at most :data:`MAX_FILE_BYTES`), and each ``.npy`` member's header is parsed
and checked against the bytes actually present before any array is built.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import zipfile
from pathlib import Path

import numpy as np

from .errors import (
    CalibrationFileError,
    CalibrationFileNotFoundError,
    CalibrationFileTooLargeError,
    CalibrationFileTruncatedError,
    CalibrationFormatError,
    CalibrationHashMismatchError,
    CalibrationSchemaError,
    ChecksumMismatchError,
    EncoderMismatchError,
)

SCHEMA_VERSION = 2
MAX_FILE_BYTES = 1 << 30       # 1 GiB: a 4096-d calibration is ~270 MB
MAX_NPY_HEADER_BYTES = 10_000  # numpy's own default limit
ARRAY_KEYS = ("mean", "means", "covariance", "whitening", "calibration_scores", "calibration_weights")
_RERUN = "re-run `flowguard calibrate` to make a new file"

_META_TYPES = {"schema_version": int, "encoder_name": (str, type(None)), "dim": int,
               "shrinkage": (str, int, float), "shrinkage_used": (int, float),
               "class_conditional": bool, "classes": list,
               "threshold": (int, float), "accept": (int, float), "threshold_rule": str,
               "n_prompts": int, "calibration_method": str, "sha256": str}


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes (what ``[semantic] calibration_sha256`` pins).

    Raises:
        CalibrationFileNotFoundError: no such file.
        CalibrationFileError: the path is not a readable file.
    """
    path = Path(path)
    _check_path(path)
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise CalibrationFileError(f"{path}: cannot be read ({exc.strerror})") from None
    return h.hexdigest()


def _check_path(path: Path) -> None:
    if not path.exists():
        raise CalibrationFileNotFoundError(f"calibration file not found: {path}; {_RERUN} "
                                           "or pass the path of an existing one")
    if not path.is_file():
        raise CalibrationFormatError(f"{path}: is not a file (a directory?); give the .npz calibration file")


def content_checksum(meta: dict, arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the metadata (without its ``sha256`` key) and the arrays."""
    h = hashlib.sha256()
    body = {k: v for k, v in meta.items() if k != "sha256"}
    h.update(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True).encode())
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_scorer(scorer, path) -> Path:
    """Write a calibrated :class:`~flowguard.MahalanobisScorer` atomically.

    The metadata holds the schema version, encoder name and dimension,
    shrinkage, the class-conditional flag and action names, threshold, accept
    share and the rule that chose the threshold, number of prompts,
    calibration method and the content checksum (:func:`content_checksum`).
    """
    arrays = {"mean": scorer.mean_, "means": scorer.means_, "covariance": scorer.covariance_,
              "whitening": scorer.whitening_, "calibration_scores": scorer.calibration_scores_,
              "calibration_weights": scorer.calibration_weights_}
    arrays = {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()}
    meta = {
        "schema_version": SCHEMA_VERSION,
        "encoder_name": scorer.encoder_name,
        "dim": int(scorer.n_features_in_),
        "shrinkage": scorer.shrinkage,
        "shrinkage_used": float(scorer.shrinkage_),
        "class_conditional": bool(scorer.class_conditional),
        "classes": list(scorer.classes_),
        "threshold": float(scorer.threshold_),
        "accept": float(scorer.accept_),
        "threshold_rule": scorer.threshold_rule_,
        "n_prompts": int(scorer.n_prompts_),
        "calibration_method": scorer.calibration_method_,
    }
    meta["sha256"] = content_checksum(meta, arrays)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, metadata=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)
    return path


def _read_bytes(path: Path) -> bytes:
    _check_path(path)
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise CalibrationFileTooLargeError(f"{path}: {size} bytes, more than the {MAX_FILE_BYTES} a "
                                           "calibration file may hold; give the right file")
    try:
        with open(path, "rb") as fh:
            return fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise CalibrationFileError(f"{path}: cannot be read ({exc.strerror})") from None


def _parse_npy(path: Path, name: str, raw: bytes) -> np.ndarray:
    """One ``.npy`` member, header checked against the bytes present; no pickle, no object dtype."""
    fp = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(fp)
        reader = {(1, 0): np.lib.format.read_array_header_1_0,
                  (2, 0): np.lib.format.read_array_header_2_0}.get(version)
        if reader is None:
            raise CalibrationFormatError(f"{path}: array {name!r} has .npy version {version}; {_RERUN}")
        shape, fortran, dtype = reader(fp, max_header_size=MAX_NPY_HEADER_BYTES)
    except CalibrationFileError:
        raise
    except ValueError as exc:
        if "max_header_size" in str(exc) or "header" in str(exc).lower() and "large" in str(exc).lower():
            raise CalibrationFileTooLargeError(f"{path}: array {name!r} has an .npy header over "
                                               f"{MAX_NPY_HEADER_BYTES} bytes; {_RERUN}") from None
        raise CalibrationFormatError(f"{path}: array {name!r} has a malformed .npy header ({exc}); "
                                     f"{_RERUN}") from None
    if dtype.hasobject:
        raise CalibrationFormatError(f"{path}: array {name!r} holds Python objects (pickle); refused")
    count = math.prod(shape)
    need = count * dtype.itemsize
    have = len(raw) - fp.tell()
    if need > MAX_FILE_BYTES:
        raise CalibrationFileTooLargeError(f"{path}: array {name!r} declares shape {shape} "
                                           f"({need} bytes); {_RERUN}")
    if need != have:
        raise CalibrationFileTruncatedError(f"{path}: array {name!r} declares {need} bytes but holds "
                                            f"{have}; the file is damaged, {_RERUN}")
    arr = np.frombuffer(raw, dtype=dtype, count=count, offset=fp.tell())
    return arr.reshape(shape, order="F" if fortran else "C")


def _open_zip(path: Path, data: bytes) -> zipfile.ZipFile:
    if not data.startswith(b"PK\x03\x04"):
        raise CalibrationFormatError(f"{path}: not an .npz calibration file (no zip signature); "
                                     "give the file `flowguard calibrate` wrote")
    try:
        return zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise CalibrationFileTruncatedError(f"{path}: damaged or truncated .npz ({exc}); {_RERUN}") from None


def _read_member(path: Path, zf: zipfile.ZipFile, key: str) -> np.ndarray:
    try:
        info = zf.getinfo(f"{key}.npy")
    except KeyError:
        raise CalibrationFormatError(f"{path}: missing array {key!r}; {_RERUN}") from None
    if info.file_size > MAX_FILE_BYTES:
        raise CalibrationFileTooLargeError(f"{path}: member {key!r} declares {info.file_size} bytes")
    try:
        with zf.open(info) as member:
            raw = member.read(MAX_FILE_BYTES + 1)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise CalibrationFileTruncatedError(f"{path}: member {key!r} is damaged ({exc}); {_RERUN}") from None
    except NotImplementedError as exc:  # an unsupported compression method
        raise CalibrationFormatError(f"{path}: member {key!r}: {exc}") from None
    return _parse_npy(path, key, raw)


def _parse_meta(path: Path, raw: np.ndarray) -> dict:
    if raw.shape != () or raw.dtype.kind != "U":
        raise CalibrationFormatError(f"{path}: metadata is not a string; {_RERUN}")
    try:
        meta = json.loads(str(raw[()]))
    except (ValueError, TypeError) as exc:
        raise CalibrationFormatError(f"{path}: metadata is not valid JSON ({exc}); {_RERUN}") from None
    if not isinstance(meta, dict):
        raise CalibrationFormatError(f"{path}: metadata must be a JSON object; {_RERUN}")
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION:
        raise CalibrationSchemaError(
            f"{path}: calibration schema version {version!r}, this flowguard reads version "
            f"{SCHEMA_VERSION} only (older files' checksums do not cover the threshold); {_RERUN}")
    for k, t in _META_TYPES.items():
        v = meta.get(k)
        if k not in meta or not isinstance(v, t) or (isinstance(v, bool) and t is not bool):
            raise CalibrationFormatError(f"{path}: metadata key {k!r} missing or of the wrong type; {_RERUN}")
    return meta


def _check_values(path: Path, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    """Shapes, dtypes and ranges, after the checksum matched (defence in depth)."""
    from .semantic import METHODS, THRESHOLD_RULES

    D = meta["dim"]
    K = arrays["means"].shape[0] if arrays["means"].ndim == 2 else -1
    M = arrays["calibration_scores"].shape[0] if arrays["calibration_scores"].ndim == 1 else -1
    shapes = {"mean": (D,), "means": (K, D), "covariance": (D, D), "whitening": (D, D),
              "calibration_scores": (M,), "calibration_weights": (M,)}
    for k, shp in shapes.items():
        a = arrays[k]
        if a.dtype != np.float64 or a.shape != shp or min(shp) < 1:
            raise CalibrationFormatError(f"{path}: array {k!r} is {a.dtype}{a.shape}, expected float64{shp}")
        if not np.isfinite(a).all():
            raise CalibrationFormatError(f"{path}: array {k!r} holds NaN or inf; {_RERUN}")
    problems = []
    if not (math.isfinite(meta["threshold"]) and meta["threshold"] > 0):
        problems.append(f"threshold {meta['threshold']!r} is not a finite d^2 > 0")
    if not 0.0 < meta["accept"] < 1.0:
        problems.append(f"accept {meta['accept']!r} is not in (0, 1)")
    if meta["calibration_method"] not in METHODS:
        problems.append(f"unknown calibration_method {meta['calibration_method']!r}")
    if meta["threshold_rule"] not in THRESHOLD_RULES:
        problems.append(f"unknown threshold_rule {meta['threshold_rule']!r}")
    if meta["class_conditional"] and len(meta["classes"]) != K:
        problems.append(f"{len(meta['classes'])} action names for {K} means")
    if not meta["class_conditional"] and K != 1:
        problems.append(f"a pooled scorer with {K} means")
    if np.any(arrays["calibration_weights"] <= 0):
        problems.append("non-positive calibration weights")
    if problems:
        raise CalibrationFormatError(f"{path}: {'; '.join(problems)}; {_RERUN}")


def load_scorer(cls, path, encoder_name: str | None = None, dim: int | None = None,
                expected_sha256: str | None = None):
    """Read a calibration file into a scorer of class ``cls``.

    Args:
        cls: :class:`~flowguard.MahalanobisScorer` or a subclass.
        path: the ``.npz``.
        encoder_name: if given, the file must have been made with this encoder.
        dim: if given, the file's embedding width must equal it.
        expected_sha256: if given, the hex sha256 of the file's bytes must
            equal it (see :func:`file_sha256`).

    Returns:
        The scorer, with ``file_sha256_`` set to the file's content hash.

    Raises (all :class:`~flowguard.errors.CalibrationFileError`):
        CalibrationFileNotFoundError: no such file.
        CalibrationFileTooLargeError: the file, a member, or an ``.npy`` header
            is larger than allowed.
        CalibrationFileTruncatedError: a zip that is cut short or damaged.
        CalibrationFormatError: not an ``.npz``, missing keys, bad metadata,
            arrays or values.
        CalibrationSchemaError: another schema version.
        CalibrationHashMismatchError: content hash differs from ``expected_sha256``.
        ChecksumMismatchError: metadata or arrays do not match the stored checksum.
        EncoderMismatchError: other encoder or dimension than asked for.
    """
    path = Path(path)
    data = _read_bytes(path)
    digest = hashlib.sha256(data).hexdigest()
    if expected_sha256 is not None and digest != str(expected_sha256).lower():
        raise CalibrationHashMismatchError(
            f"{path}: sha256 {digest} differs from the pinned {expected_sha256}; use the pinned file, "
            "or pin this one after checking where it came from")
    with _open_zip(path, data) as zf:
        # Metadata first: a file of another schema is refused by its version, not by what it lacks.
        meta = _parse_meta(path, _read_member(path, zf, "metadata"))
        members = {k: _read_member(path, zf, k) for k in ARRAY_KEYS}
    if content_checksum(meta, members) != meta["sha256"]:
        raise ChecksumMismatchError(f"{path}: metadata or arrays do not match the stored sha256; the file "
                                    f"was modified or corrupted, {_RERUN}")
    _check_values(path, meta, members)
    if encoder_name is not None and meta["encoder_name"] != encoder_name:
        raise EncoderMismatchError(
            f"{path}: made with encoder {meta['encoder_name']!r}, expected {encoder_name!r}; "
            "calibrate again with this encoder")
    if dim is not None and meta["dim"] != dim:
        raise EncoderMismatchError(f"{path}: embedding dim {meta['dim']}, expected {dim}")
    obj = cls(meta["shrinkage"], meta["encoder_name"], class_conditional=meta["class_conditional"])
    obj.mean_, obj.means_ = members["mean"], members["means"]
    obj.covariance_, obj.whitening_ = members["covariance"], members["whitening"]
    obj.calibration_scores_ = members["calibration_scores"]
    obj.calibration_weights_ = members["calibration_weights"]
    obj.classes_ = tuple(meta["classes"])
    obj.shrinkage_ = meta["shrinkage_used"]
    obj.n_features_in_ = meta["dim"]
    obj.n_prompts_ = meta["n_prompts"]
    obj.threshold_ = float(meta["threshold"])
    obj.accept_ = float(meta["accept"])
    obj.threshold_rule_ = meta["threshold_rule"]
    obj.calibration_method_ = meta["calibration_method"]
    obj.file_sha256_ = digest
    return obj
