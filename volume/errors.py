"""Error types of facerecon, rooted in one base class.

Every error that reaches a user names the file and the problem in one line; the command line prints
``str(error)`` and nothing else, the workstation shows it in a dialog. Core messages name parameters as the
Python API spells them, in backquotes (```series_uid```); each face translates them into its own words (the
command line into its flags).

The base lives in the lowest package (volume/) so that every layer's errors can derive from it;
:mod:`facerecon.session` re-exports it.
"""

from __future__ import annotations

from pathlib import Path


class FaceReconError(Exception):
    """Base of every error a user can cause (bad input, impossible request) and of a cancelled step."""


class VolumeError(FaceReconError, ValueError):
    """A volume file or folder cannot be read as a CT (bad path, bad header, unsupported content)."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


class MissingExtraError(VolumeError):
    """The file is valid but needs an optional package that is not installed."""


class SurfaceError(FaceReconError, RuntimeError):
    """Valid input that yields no usable surface (e.g. a threshold outside the data range)."""


class OutputError(FaceReconError, OSError):
    """An output file cannot be written (permissions, a full disk); names the file."""

    def __init__(self, path: str | Path, problem: str):
        self.path, self.problem = Path(path), problem
        super().__init__(f"{path}: cannot write: {problem}")

    def __str__(self) -> str:  # OSError's own str() would show an errno tuple
        return self.args[0]


class Cancelled(FaceReconError):
    """A long step was stopped on request (its cancel token was set); nothing it would have written exists."""
