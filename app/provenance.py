"""What every output file records about how it was made: versions, input hashes, parameters."""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from facerecon import __version__
from facerecon.volume.mesh import atomic_write_bytes

_PACKAGES = ("numpy", "scipy", "scikit-image", "pydicom", "vtk", "pyvista", "fast-simplification", "nibabel")


def hash_input(path: str | Path, extra_files: list[str | Path] | tuple = ()) -> dict[str, Any]:
    """SHA-256 over an input file, or over every file of a folder (sorted relative names and contents)."""
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    files += [Path(f) for f in extra_files if Path(f) not in files]
    digest = hashlib.sha256()
    size = 0
    for f in files:
        digest.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        with f.open("rb") as fh:
            while chunk := fh.read(1 << 22):
                digest.update(chunk)
                size += len(chunk)
    return {"path": str(path.resolve()), "sha256": digest.hexdigest(), "files": len(files), "bytes": size}


def environment() -> dict[str, Any]:
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "facerecon": __version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": versions,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": sys.argv,
    }


def write_json(path: str | Path, record: dict[str, Any]) -> None:
    """Write a JSON record atomically (temporary file, then rename)."""
    text = json.dumps(record, indent=2, sort_keys=False, default=_jsonable) + "\n"
    atomic_write_bytes(path, [text.encode("utf-8")])


def _jsonable(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot record {type(obj).__name__} in JSON")
