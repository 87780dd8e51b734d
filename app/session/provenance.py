"""What every output file records about how it was made: versions, input hashes, parameters."""

from __future__ import annotations

import hashlib
import io
import json
import os
import platform
import sys
import zipfile
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from facerecon import __version__
from facerecon.volume.files import atomic_write_bytes, readable

_PACKAGES = ("numpy", "scipy", "scikit-image", "pydicom", "vtk", "pyvista", "fast-simplification", "nibabel", "embreex",
             "edt", "numba")


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


def hash_input(path: str | Path, extra_files: list[str | Path] | tuple = ()) -> dict[str, Any]:
    """SHA-256 of an input: a file's own digest (what `sha256sum` prints), or for a folder the digest of the
    sorted lines ``<sha256>  <relative path>`` of all its files (what `sha256sum` over the tree prints, sorted).
    Detached data files named by a header (`extra_files`) are listed with their own digests."""
    path = Path(path)
    record: dict[str, Any] = {"path": str(path.resolve())}
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file())
        # The names as the file system has them (bytes): a name that is not UTF-8 is hashed, not refused.
        lines = b"".join(f"{sha256_file(f)}  ".encode() + os.fsencode(f.relative_to(path).as_posix()) + b"\n"
                         for f in files)  # fmt: skip
        record.update(sha256=hashlib.sha256(lines).hexdigest(), method="sha256 of sorted per-file list",
                      files=len(files), bytes=sum(f.stat().st_size for f in files))  # fmt: skip
    else:
        record.update(sha256=sha256_file(path), method="sha256 of the file", files=1, bytes=path.stat().st_size)
    extra = [Path(f) for f in extra_files if Path(f) != path]
    if extra:
        record["data_files"] = [{"path": str(f), "sha256": sha256_file(f)} for f in extra]
    return record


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


def json_bytes(record: Any, *, indent: int = 2) -> bytes:
    """A JSON record as UTF-8 (numpy values and paths as plain JSON; floats to their last digit; file names the
    locale could not decode as readable text, see :func:`facerecon.volume.files.readable`)."""
    return (json.dumps(_text(record), indent=indent, sort_keys=False, default=_jsonable) + "\n").encode("utf-8")


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An ``.npz`` (as numpy.load reads it; no pickled objects) whose bytes depend on the arrays alone: numpy's
    own writer stamps each member with the time, so the same arrays saved a second apart would hash apart."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:  # stored, as numpy.savez
        for name, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), member.getvalue())
    return buf.getvalue()


def _text(obj: Any) -> Any:
    if isinstance(obj, str | Path):
        return readable(obj)
    if isinstance(obj, dict):
        return {_text(k) if isinstance(k, str) else k: _text(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_text(v) for v in obj]
    return obj


def write_json(path: str | Path, record: dict[str, Any]) -> None:
    """Write a JSON record atomically (temporary file, then rename)."""
    atomic_write_bytes(path, [json_bytes(record)])


def _jsonable(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot record {type(obj).__name__} in JSON")
