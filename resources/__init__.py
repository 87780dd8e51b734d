"""Run-time data shipped with facerecon: the sample CT, tables, the template head (each with its license)."""

from importlib import resources as _resources
from pathlib import Path


def resource_path(*parts: str) -> Path:
    """Return the installed path of a file in ``facerecon.resources`` (works from a wheel or a checkout)."""
    root = _resources.files(__name__)
    path = Path(str(root.joinpath(*parts)))
    if not path.exists():
        raise FileNotFoundError(f"facerecon resource {'/'.join(parts)!r} is missing from {root}; reinstall facerecon")
    return path
