"""Error types of the volume package.

Every error that reaches a user names the file and the problem in one line; the command line prints
``str(error)`` and nothing else.
"""

from __future__ import annotations

from pathlib import Path


class VolumeError(ValueError):
    """A volume file or folder cannot be read as a CT (bad path, bad header, unsupported content)."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


class MissingExtraError(VolumeError):
    """The file is valid but needs an optional package that is not installed."""


class SurfaceError(RuntimeError):
    """Valid input that yields no usable surface (e.g. a threshold outside the data range)."""
