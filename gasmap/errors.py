"""Exception hierarchy.  The CLI is the one error boundary: it turns a ``GasmapError``
into one line and exit code 1; anything else keeps its traceback (a bug)."""

from __future__ import annotations

from pathlib import Path


class GasmapError(Exception):
    """Base class of every error gasmap raises on purpose."""


class InputError(GasmapError):
    """A dataset file or folder is missing or malformed.

    The message names the file (and line where it applies) and says how to fix it.
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None,
                 fix: str | None = None):
        self.path = Path(path) if path is not None else None
        self.line = line
        self.fix = fix
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        text = where + message
        if fix:
            text += f" ({fix})"
        super().__init__(text)


class ConfigError(GasmapError):
    """Configuration or scene sheet is invalid (unknown key, wrong type, bad value)."""


class DependencyError(GasmapError):
    """An optional package or a local weights file is missing."""


class PredictorFailure(GasmapError):
    """A geometry predictor could not produce a usable result for one window.

    The engine catches this, records it in the metrics and re-localises or starts a new segment.
    """


class TooLittleMotion(PredictorFailure):
    """A window failed because its frames are too close (pure rotation, too small a baseline): frames
    between them (the engine's bridge keyframes) cannot help."""


class RetryDeferred(PredictorFailure):
    """A window failed on its new frame's tie to the keyframe before it, and the predictor left its costlier
    second method for later (``predict(..., defer_retry=True)``; mono_mvs: the retry matcher): frames
    between the two (the engine's bridge keyframes) first, then the window again without deferring."""
