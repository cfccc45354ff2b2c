"""Typed errors of flowguard, all under one root, :class:`FlowguardError`.

Every message says what was wrong and what to do about it. Errors that signal
bad input also derive from :class:`ValueError` so generic callers still catch
them.
"""

from __future__ import annotations


class FlowguardError(Exception):
    """Root of every error raised on purpose by flowguard."""


class InputValidationError(FlowguardError, ValueError):
    """An argument has the wrong shape, width, dtype, or holds NaN/inf."""


class NotFittedError(FlowguardError, RuntimeError):
    """A scorer or monitor was used before ``fit``/``calibrate``."""


class CalibrationFileError(FlowguardError, ValueError):
    """A calibration file is missing, truncated, corrupted or incompatible."""


class ChecksumMismatchError(CalibrationFileError):
    """A calibration file's arrays do not match the checksum in its metadata."""


class EncoderMismatchError(CalibrationFileError):
    """A calibration file was made with another text encoder or dimension."""


class CalibrationFileNotFoundError(CalibrationFileError, FileNotFoundError):
    """No calibration file at the given path."""


class CalibrationFileTruncatedError(CalibrationFileError):
    """A calibration file starts like an ``.npz`` but is cut short or damaged."""


class CalibrationFormatError(CalibrationFileError):
    """A file is not an ``.npz`` calibration file (another format, missing keys, bad arrays)."""


class CalibrationFileTooLargeError(CalibrationFileError):
    """A calibration file declares more data (an ``.npy`` header, an array) than allowed."""


class CalibrationSchemaError(CalibrationFileError):
    """A calibration file has another schema version than this flowguard reads."""


class CalibrationHashMismatchError(CalibrationFileError):
    """A calibration file's sha256 differs from the one the configuration pins."""


class EncoderError(FlowguardError, RuntimeError):
    """A text encoder cannot be loaded or failed to encode."""


class PromptError(InputValidationError):
    """A prompt is empty (after normalisation) or not a string."""


class PromptFileError(InputValidationError):
    """A prompt file is missing, not UTF-8 text, or a malformed TSV/CSV table."""


class StageError(FlowguardError, RuntimeError):
    """A stage, or a callable it wraps, raised; ``stage`` names the stage."""

    def __init__(self, stage: str, message: str):
        super().__init__(f"[{stage}] {message}")
        self.stage = stage


class StageTimeoutError(StageError):
    """A stage overran its time budget."""


class ConfigError(FlowguardError, ValueError):
    """A Gate configuration is invalid (unknown key, wrong type, bad value)."""


class RobotModelError(FlowguardError, RuntimeError):
    """A robot description (URDF, limits file, collision model) cannot be loaded."""


class MissingDependencyError(FlowguardError, ImportError):
    """An optional dependency is not installed; the message names the extra."""


class GeneratorError(FlowguardError, RuntimeError):
    """A generator broke the protocol (wrong shapes, non-finite output, raised)."""


class Stage2WorkerError(FlowguardError, RuntimeError):
    """The Stage 2 worker process died, could not build its field, or was not ready in time."""


class Stage3WorkerError(FlowguardError, RuntimeError):
    """The Stage 3 worker process died, built another screen than the Gate's, or was not ready in time
    (the session then screens every segment itself: Stage 3 never goes unrun)."""


class ProducerProcessError(FlowguardError, RuntimeError):
    """The Gate producer process of the closed loop died, could not build its Gate, or hung."""


def require(module: str, extra: str):
    """Import an optional dependency or raise :class:`MissingDependencyError`.

    Args:
        module: importable module name, e.g. ``"pinocchio"``.
        extra: the flowguard extra that installs it, e.g. ``"robot"``.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            f"{module!r} is needed here but is not installed: "
            f"pip install 'flowguard[{extra}]'"
        ) from exc
