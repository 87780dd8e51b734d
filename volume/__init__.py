"""CT input and surfaces: load a CT into a :class:`Volume` in LPS mm, extract skin and skull."""

from .errors import MissingExtraError, SurfaceError, VolumeError
from .model import Volume

__all__ = ["Volume", "VolumeError", "MissingExtraError", "SurfaceError"]
