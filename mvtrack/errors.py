"""The exception hierarchy of mvtrack.

Every error a user can cause derives from :class:`MvtrackError`; the CLI turns
it into one line ``mvtrack: error: <message>`` and the exit code of its class.
Anything else reaching the CLI is a bug (and shows a traceback only with
``--debug``).

Exit codes (documented in the README):

====  ======================================================
 0    success
 1    internal error (a bug)
 2    usage error (click's own; wrong options)
 3    bad configuration / input file (YAML, pose, mesh, target)
 4    bad video (cannot open, wrong size, truncated, empty)
 5    rendering backend unavailable
 6    tracking / fitting / calibration failed
 7    output cannot be written
====  ======================================================
"""

from __future__ import annotations


class MvtrackError(Exception):
    """Base class of all errors caused by input, environment or data."""

    exit_code = 1


class InputError(MvtrackError):
    """A configuration or data file is malformed or inconsistent."""

    exit_code = 3


class ConfigError(InputError):
    """A YAML file (rig, body, target, options) has a bad key or value.

    The message names the file and the key path, e.g.
    ``rig.yaml: cameras.cam2.K: expected 3x3, got 3x2``.
    """

    def __init__(self, source: str, path: str, message: str):
        self.source = source
        self.path = path
        self.detail = message
        where = f"{source}: {path}: " if path else f"{source}: "
        super().__init__(where + message)


class PoseFileError(InputError):
    """A pose JSONL file is malformed (names file and line)."""


class VideoError(MvtrackError):
    """A video cannot be opened, has the wrong size, or ends early."""

    exit_code = 4


class RenderError(MvtrackError):
    """No off-screen rendering backend could be created."""

    exit_code = 5


class TrackingError(MvtrackError):
    """Tracking, fitting or calibration could not produce a result."""

    exit_code = 6


class CalibrationError(TrackingError):
    """Calibration failed (target never found, too few views, ...)."""


class OutputError(MvtrackError):
    """An output file or folder cannot be written."""

    exit_code = 7
