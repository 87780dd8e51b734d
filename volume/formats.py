"""Read and write single-file CT volumes: MetaImage (.mha/.mhd), NRRD (.nrrd/.nhdr), NIfTI-1 (.nii/.nii.gz).

Every reader returns a :class:`~facerecon.volume.model.Volume` in patient LPS millimetres, with samples
indexed ``hu[k, j, i]`` (C order, ``i`` fastest, which is also the on-disk order of all three formats) and
``meta["source"]``, ``meta["format"]`` and ``meta["warnings"]`` filled in. NIfTI's RAS+ world is flipped to
LPS here and only here. Every problem with an input file raises :class:`VolumeError` naming the file and the
problem in one line; no ``struct``/``zlib``/``KeyError`` escapes.

Every writer writes to a temporary file in the destination folder and renames it into place, so a failed write
never leaves a half-written file under the requested name.

References
----------
.. [1] MetaIO file format, Kitware: https://itk.org/Wiki/ITK/MetaIO/Documentation
.. [2] NRRD format specification (Teem): http://teem.sourceforge.net/nrrd/format.html
.. [3] NIfTI-1 data format, NIfTI DFWG: https://nifti.nimh.nih.gov/nifti-1
"""

from __future__ import annotations

import bz2
import gzip
import math
import os
import re
import stat
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from .errors import VolumeError
from .files import atomic_path
from .model import Volume, check_memory

__all__ = ["read_metaimage", "read_nrrd", "read_nifti", "write_metaimage", "write_nrrd", "write_nifti"]

_MAX_LINE = 1 << 16  # a header line longer than this means we are reading binary data, not a header
_MAX_HEADER_LINES = 10_000
_IN_CHUNK = (
    1 << 16
)  # compressed bytes fed per step; bounds one step's output to ~64 MiB even for all-zero data
_OUT_CHUNK = 1 << 24  # bytes written per step by the writers
_COMPRESS_LEVEL = 2  # ITK's MetaImageIO default: most of the gain of level 6 at a fraction of the time
_ORTHO_TOL = (
    1e-4  # largest |cos| between voxel axes accepted as "perpendicular" (the Volume model's own tolerance)
)


# ----------------------------------------------------------------------------------------------------
# Shared reading machinery
# ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Piece:
    """One run of samples in one file: where it starts and how it is encoded."""

    file: Path
    encoding: str  # raw | zlib | gzip | bzip2 | ascii | hex
    start: int = 0  # absolute offset to seek to before line skip (attached data)
    line_skip: int = 0
    byte_skip: int = 0  # -1: the data are the last bytes of the file (raw only)
    limit: int | None = None  # at most this many (compressed) bytes belong to the piece
    is_header: bool = False  # the file is the header itself (never "missing")


def _open_data(header: Path, piece: _Piece) -> IO[bytes]:
    try:
        if not piece.is_header and not stat.S_ISREG(piece.file.stat().st_mode):
            raise VolumeError(header, f"data file {piece.file.name} is not a regular file (a named pipe or a device "
                                      "would block the read): give the data as a file")  # fmt: skip
        return piece.file.open("rb")
    except FileNotFoundError:
        raise VolumeError(
            header, f"detached data file {piece.file.name!r} is missing (looked for {piece.file})"
        ) from None
    except OSError as exc:
        raise VolumeError(header, f"cannot open data file {piece.file}: {exc.strerror or exc}") from None


def _where(piece: _Piece) -> str:
    return "attached data" if piece.is_header else f"data file {piece.file.name!r}"


def _fill(header: Path, piece: _Piece, target: np.ndarray) -> list[str]:
    """Fill the 1-D native-dtype slice `target` from `piece` (bytes in file order); return warnings."""
    dest = memoryview(target.view(np.uint8))
    where = _where(piece)
    with _open_data(header, piece) as fh:
        try:
            if piece.start:
                fh.seek(piece.start)
            for n in range(piece.line_skip):
                if not fh.readline():
                    raise VolumeError(
                        header, f"{where} has only {n} lines, but the header says to skip {piece.line_skip}"
                    )
            if piece.encoding == "raw":
                return _fill_raw(header, piece, fh, dest, where)
            if piece.encoding in ("zlib", "gzip", "bzip2"):
                return _fill_compressed(header, piece, fh, dest, where)
            return _fill_text(header, piece, fh, target, where)
        except OSError as exc:
            raise VolumeError(header, f"cannot read {where}: {exc.strerror or exc}") from None


def _fill_raw(header: Path, piece: _Piece, fh: IO[bytes], dest: memoryview, where: str) -> list[str]:
    need = len(dest)
    size = os.fstat(fh.fileno()).st_size
    if piece.byte_skip == -1:
        start = size - need
        if start < fh.tell():
            raise VolumeError(
                header, f"{where} is truncated: expected {need} bytes, found {max(size - fh.tell(), 0)}"
            )
        fh.seek(start)
    elif piece.byte_skip:
        fh.seek(piece.byte_skip, os.SEEK_CUR)
    got = 0
    while got < need:
        n = fh.readinto(dest[got:])
        if not n:
            break
        got += n
    if got < need:
        raise VolumeError(header, f"{where} is truncated: expected {need} bytes, found {got}")
    rest = size - fh.tell()
    if rest > 0:  # more data than the header's sizes: read as they say, the image would come out sheared
        raise VolumeError(header, f"{where} holds {rest} bytes more than the header's sizes give ({need}): the "
                                  "sizes (DimSize / sizes) or the element type disagree with the data")  # fmt: skip
    return []


def _decompressor(kind: str) -> Any:
    # wbits 47 = 32 + 15: accept a zlib or a gzip wrapper (MetaIO inflates the same way).
    return bz2.BZ2Decompressor() if kind == "bzip2" else zlib.decompressobj(47)


def _fill_compressed(header: Path, piece: _Piece, fh: IO[bytes], dest: memoryview, where: str) -> list[str]:
    """Stream-decompress into `dest`, then read to the end of the stream so its checksum is verified."""
    label = {"zlib": "zlib", "gzip": "gzip", "bzip2": "bzip2"}[piece.encoding]
    if piece.byte_skip < 0:
        raise VolumeError(header, f"'byte skip: -1' needs raw encoding, not {label}")
    if piece.limit is not None:
        avail = os.fstat(fh.fileno()).st_size - fh.tell()
        if avail < piece.limit:
            raise VolumeError(
                header, f"{where} is truncated: the header says {piece.limit} compressed bytes, found {avail}"
            )
    total, filled, extra, to_skip = len(dest), 0, 0, piece.byte_skip
    left = piece.limit
    d = _decompressor(piece.encoding)
    buf = b""
    try:
        while True:
            if not buf:
                n = _IN_CHUNK if left is None else min(_IN_CHUNK, left)
                buf = fh.read(n) if n > 0 else b""
                if left is not None:
                    left -= len(buf)
                if not buf:
                    break
            if d.eof:  # a further gzip member (concatenated streams are legal), or zero padding
                if not buf.strip(b"\0"):
                    buf = b""
                    continue
                d = _decompressor(piece.encoding)
            out = d.decompress(buf)
            buf = d.unused_data if d.eof else b""
            if to_skip:
                cut = min(to_skip, len(out))
                out, to_skip = out[cut:], to_skip - cut
            take = min(len(out), total - filled)
            dest[filled : filled + take] = out[:take]
            filled += take
            extra += len(out) - take
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        raise VolumeError(header, f"{where}: {label} data is corrupted ({exc})") from None
    if filled < total:
        raise VolumeError(
            header,
            f"{where} is truncated: expected {total} bytes after {label} decompression, found {filled}",
        )
    if not d.eof:
        raise VolumeError(header, f"{where} is truncated: the {label} stream ends before its end marker")
    return [f"{where}: {extra} bytes after the expected samples were ignored"] if extra else []


def _fill_text(header: Path, piece: _Piece, fh: IO[bytes], target: np.ndarray, where: str) -> list[str]:
    text = fh.read().decode("latin-1")
    n = target.size
    if piece.encoding == "hex":
        digits = re.sub(r"\s+", "", text)
        try:
            data = bytes.fromhex(digits[: 2 * n * target.itemsize])
        except ValueError:
            raise VolumeError(
                header, f"{where}: hex data contains characters that are not hex digits"
            ) from None
        if len(data) < n * target.itemsize:
            raise VolumeError(
                header, f"{where} is truncated: expected {n * target.itemsize} bytes, found {len(data)}"
            )
        target.view(np.uint8)[:] = np.frombuffer(data, np.uint8)
        return []
    tokens = text.replace(",", " ").split()
    if len(tokens) < n:
        raise VolumeError(header, f"{where} is truncated: expected {n} values, found {len(tokens)}")
    try:
        values = np.array(tokens[:n], dtype=np.float64 if target.dtype.kind == "f" else np.int64)
    except ValueError:
        raise VolumeError(header, f"{where}: text data contains a value that is not a number") from None
    target[:] = values
    return []


def _read_pieces(
    header: Path, pieces: list[_Piece], n_values: int, dtype: np.dtype, big_endian: bool
) -> tuple[np.ndarray, list[str]]:
    """Preallocate the samples and fill them piece by piece (one file or slice at a time)."""
    if n_values % len(pieces):
        raise VolumeError(header, f"{n_values} samples cannot be split evenly over {len(pieces)} data files")
    per = n_values // len(pieces)
    check_memory(header, (n_values,), np.dtype(dtype).itemsize)  # before: np.empty may succeed lazily and swap
    try:
        flat = np.empty(n_values, dtype=dtype)
    except (MemoryError, ValueError) as exc:
        raise VolumeError(header, f"cannot hold {n_values} samples of {dtype} in memory ({exc})") from None
    warnings: list[str] = []
    for index, piece in enumerate(pieces):
        warnings += _fill(header, piece, flat[index * per : (index + 1) * per])
    textual = all(p.encoding == "ascii" for p in pieces)
    if big_endian and flat.dtype.itemsize > 1 and not textual:
        flat.byteswap(inplace=True)
    return flat, warnings


_PATTERN = re.compile(r"%(?:0?\d*)[di]")


def _pattern_files(header: Path, fmt: str, lo: int, hi: int, step: int) -> list[str]:
    """Expand a printf-style data file pattern (``name.%03d min max step``), bounds inclusive."""
    if len(_PATTERN.findall(fmt.replace("%%", ""))) != 1:
        raise VolumeError(header, f"data file pattern {fmt!r} must contain exactly one %d-style field")
    if step == 0 or (hi - lo) * step < 0:
        raise VolumeError(header, f"data file range {lo} {hi} step {step} contains no file")
    try:
        return [fmt % i for i in range(lo, hi + (1 if step > 0 else -1), step)]
    except (TypeError, ValueError) as exc:
        raise VolumeError(header, f"data file pattern {fmt!r} is not usable ({exc})") from None


def _split_into_files(header: Path, names: list[str], sizes: list[int], subdim: int) -> None:
    """Check that `names` files of `subdim`-D blocks tile an array of `sizes` (fastest axis first)."""
    if not 1 <= subdim <= len(sizes):
        raise VolumeError(header, f"data file sub-dimension {subdim} must be between 1 and {len(sizes)}")
    needed = math.prod(sizes[subdim:])
    if len(names) != needed:
        raise VolumeError(
            header,
            f"the header lists {len(names)} data files, but sizes {sizes} with "
            f"{subdim}-D files need {needed}",
        )


def _orthonormal_axes(header: Path, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split (3, 3) scaled axis columns into spacing and an orthonormal direction; refuse sheared grids."""
    axes = np.asarray(axes, dtype=float)
    if not np.all(np.isfinite(axes)):
        raise VolumeError(header, "the voxel axes contain NaN or infinite values")
    spacing = np.linalg.norm(axes, axis=0)
    if np.any(spacing <= 0):
        raise VolumeError(header, f"voxel axis {int(np.argmin(spacing))} has zero length")
    direction = axes / spacing
    cos = np.abs(direction.T @ direction - np.eye(3)).max()
    if cos > _ORTHO_TOL:
        raise VolumeError(
            header,
            f"the voxel axes are not perpendicular (largest |cos| {cos:.3g}): sheared grids are not "
            "supported; resample the volume to an orthogonal grid first",
        )
    u, _, vt = np.linalg.svd(direction)  # nearest orthonormal matrix; removes text-rounding noise only
    return spacing, u @ vt


def _calibration(values: np.ndarray) -> tuple[bool, list[str]]:
    """Guess whether samples are HU: unsigned types and non-negative ranges look like raw scanner units."""
    if values.dtype.kind == "u":
        return False, [
            f"samples are unsigned ({values.dtype}), so they are not Hounsfield units (air is about "
            "-1000 HU): probably raw scanner units (often HU + 1024); calibrate before choosing HU thresholds"
        ]
    lo = float(np.nanmin(values)) if values.dtype.kind == "f" else float(values.min())
    if lo >= 0:
        return False, [
            f"the smallest sample is {lo:g}, but air is about -1000 HU: these look like raw scanner units "
            "(often HU + 1024), not calibrated HU; calibrate before choosing HU thresholds"
        ]
    return True, []


def _make_volume(
    header: Path,
    flat: np.ndarray,
    shape_ijk: tuple[int, int, int],
    spacing: np.ndarray,
    origin: np.ndarray,
    direction: np.ndarray,
    meta: dict[str, Any],
) -> Volume:
    hu = flat.reshape(shape_ijk[::-1])
    is_hu, calib = _calibration(hu)
    meta["warnings"] = list(meta.get("warnings", [])) + calib
    try:
        return Volume(hu, spacing, origin, direction, is_hu=is_hu, meta=meta)
    except ValueError as exc:
        raise VolumeError(header, str(exc)) from None


def _floats(header: Path, key: str, value: str, n: int) -> np.ndarray:
    try:
        out = np.array([float(t) for t in value.replace(",", " ").split()], dtype=float)
    except ValueError:
        raise VolumeError(header, f"{key} must be {n} numbers, got {value!r}") from None
    if out.size != n:
        raise VolumeError(header, f"{key} must be {n} numbers, got {value!r}")
    return out


def _ints(header: Path, key: str, value: str) -> list[int]:
    try:
        return [int(t) for t in value.split()]
    except ValueError:
        raise VolumeError(header, f"{key} must be whole numbers, got {value!r}") from None


def _int(header: Path, key: str, value: str) -> int:
    try:
        return int(value.strip())
    except ValueError:
        raise VolumeError(header, f"{key} must be a whole number, got {value!r}") from None


def _text_line(raw: bytes) -> str:
    return raw.decode("latin-1").rstrip("\r\n")


def _shown(raw: bytes) -> str:
    """A short printable rendering of the start of a file, for 'not a header' messages."""
    return repr(raw[:40].decode("latin-1").rstrip("\r\n"))


# ----------------------------------------------------------------------------------------------------
# MetaImage
# ----------------------------------------------------------------------------------------------------
_MET_TYPES: dict[str, type] = {
    "MET_CHAR": np.int8,
    "MET_ASCII_CHAR": np.int8,
    "MET_UCHAR": np.uint8,
    "MET_SHORT": np.int16,
    "MET_USHORT": np.uint16,
    "MET_INT": np.int32,
    "MET_UINT": np.uint32,
    "MET_LONG": np.int32,  # MetaIO's LONG is 4 bytes (MET_ValueTypeSize)
    "MET_ULONG": np.uint32,
    "MET_LONG_LONG": np.int64,
    "MET_ULONG_LONG": np.uint64,
    "MET_FLOAT": np.float32,
    "MET_DOUBLE": np.float64,
}
_MET_NAMES = {
    np.dtype(np.int8): "MET_CHAR",
    np.dtype(np.uint8): "MET_UCHAR",
    np.dtype(np.int16): "MET_SHORT",
    np.dtype(np.uint16): "MET_USHORT",
    np.dtype(np.int32): "MET_INT",
    np.dtype(np.uint32): "MET_UINT",
    np.dtype(np.int64): "MET_LONG_LONG",
    np.dtype(np.uint64): "MET_ULONG_LONG",
    np.dtype(np.float32): "MET_FLOAT",
    np.dtype(np.float64): "MET_DOUBLE",
}
_MET_LINE = re.compile(r"^\s*([A-Za-z][A-Za-z0-9_]*)\s*=\s*(.*?)\s*$")


def _met_bool(header: Path, key: str, value: str | None, default: bool) -> bool:
    if value is None:
        return default
    v = value.strip().lower()
    if v in ("true", "1", "yes"):
        return True
    if v in ("false", "0", "no"):
        return False
    raise VolumeError(header, f"{key} must be True or False, got {value!r}")


def _read_metaimage_header(path: Path) -> tuple[dict[str, str], list[str], int]:
    """Header fields (lower-case keys), file names listed after ``ElementDataFile = LIST``, data offset."""
    fields: dict[str, str] = {}
    try:
        with path.open("rb") as fh:
            for number in range(1, _MAX_HEADER_LINES + 1):
                raw = fh.readline(_MAX_LINE)
                if not raw:
                    if not fields:
                        raise VolumeError(path, "file is empty, not a MetaImage")
                    raise VolumeError(path, "MetaImage header has no ElementDataFile line")
                line = _text_line(raw).strip()
                if not line:
                    continue
                m = _MET_LINE.match(line)
                if m is None or "\0" in line:
                    if not fields:
                        raise VolumeError(path, f"not a MetaImage header (file starts with {_shown(raw)})")
                    raise VolumeError(
                        path, f"MetaImage header line {number} is not 'Key = value': {_shown(raw)}"
                    )
                key, value = m.group(1).lower(), m.group(2)
                fields[key] = value
                if key == "elementdatafile":
                    break
            else:
                raise VolumeError(path, "MetaImage header has no ElementDataFile line")
            offset = fh.tell()
            names: list[str] = []
            if [t.upper() for t in fields["elementdatafile"].split()[:1]] == ["LIST"]:
                names = [s.strip() for s in fh.read().decode("latin-1").splitlines() if s.strip()]
    except FileNotFoundError:
        raise VolumeError(path, "no such file") from None
    except OSError as exc:
        raise VolumeError(path, f"cannot read: {exc.strerror or exc}") from None
    return fields, names, offset


def read_metaimage(path: str | Path) -> Volume:
    """Read a MetaImage volume (``.mha`` with attached data, ``.mhd`` with detached data).

    Supports ``ElementDataFile`` ``LOCAL``, a single detached file (relative to the header), a printf
    pattern (``slice%03d.raw 1 90 1``) and ``LIST [2D]`` (one file per slice on the following lines);
    ``CompressedData`` (zlib) with ``CompressedDataSize``; ``BinaryDataByteOrderMSB``/``ElementByteOrderMSB``;
    ``HeaderSize`` for detached files; ``BinaryData = False`` (ASCII samples); element types ``MET_CHAR`` ...
    ``MET_DOUBLE``.

    Parameters
    ----------
    path : str or Path
        The ``.mha`` or ``.mhd`` header file.

    Returns
    -------
    Volume
        Samples ``hu[k, j, i]`` in the file's type (native byte order), geometry in LPS mm (MetaImage's own
        frame), ``meta["format"] == "metaimage"``, ``meta["header"]`` holding the raw header fields.

    Raises
    ------
    VolumeError
        Not a MetaImage, ``NDims`` other than 3, more than one channel, an unsupported element type, a missing
        detached file, truncated or corrupted data, a sheared grid.

    Notes
    -----
    ``TransformMatrix`` (alias ``Rotation``, ``Orientation``) lists the direction matrix D (column c = LPS
    unit vector of index axis c) in *column-major* order: the first three numbers are the direction of axis
    i, the next three of axis j, the last three of axis k. ITK's ``MetaImageIO`` reads and writes it as
    ``transformMatrix[c * N + r] = direction[r][c]`` (``SetDirection(c, row c of the list)``); SimpleITK 2.5
    writes a direction whose axis i points superior as ``TransformMatrix = 0 0 1 ...``. So
    ``D = reshape(numbers, (3, 3)).T``. ``AnatomicalOrientation`` is informational only (kept in meta).
    """
    path = Path(path)
    fields, listed, offset = _read_metaimage_header(path)

    def get(*keys: str) -> str | None:
        for key in keys:
            if key.lower() in fields:
                return fields[key.lower()]
        return None

    object_type = get("ObjectType")
    if object_type is not None and object_type.strip().lower() != "image":
        raise VolumeError(path, f"MetaImage ObjectType is {object_type!r}, not Image")
    ndims_text = get("NDims")
    if ndims_text is None:
        raise VolumeError(path, "MetaImage header has no NDims")
    ndims = _int(path, "NDims", ndims_text)
    if ndims != 3:
        raise VolumeError(path, f"MetaImage has NDims = {ndims}; only 3-D volumes are supported")
    dims_text = get("DimSize")
    if dims_text is None:
        raise VolumeError(path, "MetaImage header has no DimSize")
    dims = _ints(path, "DimSize", dims_text)
    if len(dims) != 3 or min(dims) < 1:
        raise VolumeError(path, f"DimSize must be 3 positive whole numbers, got {dims_text!r}")
    channels = _int(path, "ElementNumberOfChannels", get("ElementNumberOfChannels") or "1")
    if channels != 1:
        raise VolumeError(
            path,
            f"MetaImage has {channels} channels per voxel; only single-channel (scalar) CT "
            "volumes are supported",
        )
    etype_text = (get("ElementType") or "").strip()
    if not etype_text:
        raise VolumeError(path, "MetaImage header has no ElementType")
    if etype_text.upper() not in _MET_TYPES:
        raise VolumeError(
            path, f"unsupported MetaImage ElementType {etype_text!r} (supported: {', '.join(_MET_TYPES)})"
        )
    dtype = np.dtype(_MET_TYPES[etype_text.upper()])
    big = _met_bool(path, "ElementByteOrderMSB", get("ElementByteOrderMSB"), False) or _met_bool(
        path, "BinaryDataByteOrderMSB", get("BinaryDataByteOrderMSB"), False
    )
    binary = _met_bool(path, "BinaryData", get("BinaryData"), True)
    compressed = _met_bool(path, "CompressedData", get("CompressedData"), False)
    csize_text = get("CompressedDataSize")
    csize = _int(path, "CompressedDataSize", csize_text) if csize_text else None
    if compressed and not binary:
        raise VolumeError(
            path,
            "MetaImage says CompressedData = True with BinaryData = False; "
            "only binary data can be compressed",
        )
    header_size = _int(path, "HeaderSize", get("HeaderSize") or "0")
    encoding = "zlib" if compressed else ("raw" if binary else "ascii")

    warnings: list[str] = []
    origin_text = get("Offset", "Position", "Origin")
    origin = _floats(path, "Offset", origin_text, 3) if origin_text else np.zeros(3)
    spacing_text = get("ElementSpacing", "ElementSize")
    if spacing_text:
        spacing = _floats(path, "ElementSpacing", spacing_text, 3)
    else:
        spacing = np.ones(3)
        warnings.append("no ElementSpacing or ElementSize: 1 mm voxels assumed")
    matrix_text = get("TransformMatrix", "Rotation", "Orientation")
    # Column-major, as ITK writes it (see Notes): the first three numbers are axis i's direction.
    direction = _floats(path, "TransformMatrix", matrix_text, 9).reshape(3, 3).T if matrix_text else np.eye(3)
    _, direction = _orthonormal_axes(path, direction)

    n_values = math.prod(dims)
    data_file = (get("ElementDataFile") or "").strip()
    tokens = data_file.split()
    if not tokens:
        raise VolumeError(path, "ElementDataFile is empty")
    base = path.parent
    if tokens[0].upper() == "LOCAL":
        pieces = [_Piece(path, encoding, start=offset, limit=csize, is_header=True)]
    else:
        if tokens[0].upper() == "LIST":
            subdim = 2
            if len(tokens) > 1:
                m = re.fullmatch(r"(\d)D?", tokens[1].upper())
                if m is None:
                    raise VolumeError(
                        path, f"ElementDataFile LIST dimension must be like '2D', got {tokens[1]!r}"
                    )
                subdim = int(m.group(1))
            names = listed
        elif len(tokens) >= 4 and "%" in tokens[0] and all(re.fullmatch(r"[+-]?\d+", t) for t in tokens[1:4]):
            names = _pattern_files(path, tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3]))
            subdim = _int(path, "ElementDataFile sub-dimension", tokens[4]) if len(tokens) > 4 else 2
        else:
            names, subdim = [data_file], 3
        _split_into_files(path, names, dims, subdim)
        pieces = [
            _Piece(base / name, encoding, byte_skip=header_size, limit=csize if len(names) == 1 else None)
            for name in names
        ]
    flat, more = _read_pieces(path, pieces, n_values, dtype, big)
    meta: dict[str, Any] = {
        "source": str(path),
        "format": "metaimage",
        "warnings": warnings + more,
        "header": dict(fields),
    }
    if get("AnatomicalOrientation"):
        meta["anatomical_orientation"] = get("AnatomicalOrientation")
    return _make_volume(path, flat, (dims[0], dims[1], dims[2]), spacing, origin, direction, meta)


# ----------------------------------------------------------------------------------------------------
# NRRD
# ----------------------------------------------------------------------------------------------------
def _nrrd_types() -> dict[str, type]:
    groups: list[tuple[type, tuple[str, ...]]] = [
        (np.int8, ("signed char", "int8", "int8_t")),
        (np.uint8, ("uchar", "unsigned char", "uint8", "uint8_t")),
        (np.int16, ("short", "short int", "signed short", "signed short int", "int16", "int16_t")),
        (np.uint16, ("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t")),
        (np.int32, ("int", "signed int", "int32", "int32_t")),
        (np.uint32, ("uint", "unsigned int", "uint32", "uint32_t")),
        (
            np.int64,
            (
                "longlong",
                "long long",
                "long long int",
                "signed long long",
                "signed long long int",
                "int64",
                "int64_t",
            ),
        ),
        (np.uint64, ("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t")),
        (np.float32, ("float",)),
        (np.float64, ("double",)),
    ]
    return {alias: t for t, aliases in groups for alias in aliases}


_NRRD_TYPES = _nrrd_types()
_NRRD_TYPE_NAMES = {
    np.dtype(np.int8): "int8",
    np.dtype(np.uint8): "uint8",
    np.dtype(np.int16): "short",
    np.dtype(np.uint16): "ushort",
    np.dtype(np.int32): "int",
    np.dtype(np.uint32): "uint",
    np.dtype(np.int64): "int64",
    np.dtype(np.uint64): "uint64",
    np.dtype(np.float32): "float",
    np.dtype(np.float64): "double",
}
_NRRD_ENCODINGS = {
    "raw": "raw",
    "gzip": "gzip",
    "gz": "gzip",
    "bzip2": "bzip2",
    "bz2": "bzip2",
    "ascii": "ascii",
    "text": "ascii",
    "txt": "ascii",
    "hex": "hex",
}
_FLIP_RAS = np.diag([-1.0, -1.0, 1.0])
# space name -> (matrix taking that frame's coordinates to LPS, warning or None)
_NRRD_SPACES: dict[str, tuple[np.ndarray, str | None]] = {
    "left-posterior-superior": (np.eye(3), None),
    "lps": (np.eye(3), None),
    "right-anterior-superior": (_FLIP_RAS, None),
    "ras": (_FLIP_RAS, None),
    "left-anterior-superior": (np.diag([1.0, -1.0, 1.0]), None),
    "las": (np.diag([1.0, -1.0, 1.0]), None),
    "scanner-xyz": (np.eye(3), "NRRD space 'scanner-xyz' is taken as the DICOM patient frame (LPS)"),
    "3d-right-handed": (
        np.eye(3),
        "NRRD space '3D-right-handed' is not anatomical: its x, y, z are taken as L, P, S",
    ),
    "3d-left-handed": (
        np.eye(3),
        "NRRD space '3D-left-handed' is not anatomical: its x, y, z are taken as "
        "L, P, S, so the image may be mirrored",
    ),
}
_SPATIAL_KINDS = {"domain", "space", "???", "none"}
_VECTOR = re.compile(r"\(([^)]*)\)|none", re.IGNORECASE)


def _read_nrrd_header(path: Path) -> tuple[dict[str, str], dict[str, str], list[str], int | None]:
    """Fields (lower-case keys), key/value pairs, LIST file names, offset of attached data (None at EOF)."""
    fields: dict[str, str] = {}
    pairs: dict[str, str] = {}
    names: list[str] = []
    try:
        with path.open("rb") as fh:
            first = fh.readline(64)
            magic = first.rstrip(b"\r\n")
            if not re.fullmatch(rb"NRRD000[1-5]", magic):
                if magic.startswith(b"NRRD"):
                    raise VolumeError(
                        path, f"unsupported NRRD version {_shown(magic)} (NRRD0001-NRRD0005 are)"
                    )
                raise VolumeError(path, f"not a NRRD file: it starts with {_shown(first)}, not 'NRRD000n'")
            offset: int | None = None
            listing = False
            for _ in range(_MAX_HEADER_LINES):
                raw = fh.readline(_MAX_LINE)
                if not raw:
                    break
                line = _text_line(raw)
                if not line.strip():
                    offset = fh.tell()
                    break
                if listing:
                    names.append(line.strip())
                    continue
                if line.startswith("#"):
                    continue
                colon = line.find(":")
                if colon <= 0 or "\0" in line:
                    raise VolumeError(path, f"NRRD header line is not 'field: value': {_shown(raw)}")
                if line[colon : colon + 2] == ":=":
                    pairs[line[:colon]] = line[colon + 2 :]
                    continue
                key, value = line[:colon].strip().lower(), line[colon + 1 :].strip()
                if key == "datafile":
                    key = "data file"
                fields[key] = value
                if key == "data file" and value.split()[:1] == ["LIST"]:
                    listing = True
            else:
                raise VolumeError(path, f"NRRD header has more than {_MAX_HEADER_LINES} lines")
    except FileNotFoundError:
        raise VolumeError(path, "no such file") from None
    except OSError as exc:
        raise VolumeError(path, f"cannot read: {exc.strerror or exc}") from None
    return fields, pairs, names, offset


def _nrrd_vector(path: Path, key: str, text: str) -> np.ndarray | None:
    if text.strip().lower() == "none":
        return None
    m = re.fullmatch(r"\s*\(([^)]*)\)\s*", text)
    if m is None:
        raise VolumeError(path, f"{key} must look like (x,y,z), got {text!r}")
    return _floats(path, key, m.group(1), 3)


def read_nrrd(path: str | Path) -> Volume:
    """Read a NRRD volume (``.nrrd`` with attached data, ``.nhdr`` with detached data).

    Supports NRRD0001-0005; every NRRD type alias (``short``, ``signed short int``, ``int16_t``, ...);
    encodings ``raw``, ``gzip``/``gz``, ``bzip2``/``bz2``, ``ascii``/``text``, ``hex``; ``endian``; ``space``
    LPS, RAS, LAS (converted to LPS), ``scanner-xyz``, ``3D-right-handed``, ``3D-left-handed`` (taken as
    LPS, with a warning); ``space directions``/``space origin``, or else ``spacings``/``axis mins`` with an
    identity direction and a warning; ``byte skip`` (including -1) and ``line skip``; ``data file`` as one
    file, a printf pattern ``name.%d min max step [subdim]`` or ``LIST [subdim]`` followed by file names.

    Parameters
    ----------
    path : str or Path
        The ``.nrrd`` or ``.nhdr`` file.

    Returns
    -------
    Volume
        Samples ``hu[k, j, i]`` in the file's type (native byte order), geometry in LPS mm,
        ``meta["format"] == "nrrd"``, ``meta["header"]`` and ``meta["key_values"]`` from the header.

    Raises
    ------
    VolumeError
        Bad magic or header, other than three spatial axes, a non-spatial axis with more than one sample
        (vector or multi-channel data), an unsupported type or encoding, a missing detached file, truncated or
        corrupted data, a sheared grid.
    """
    path = Path(path)
    fields, pairs, listed, offset = _read_nrrd_header(path)
    warnings: list[str] = []
    orientation_known = True

    def need(key: str) -> str:
        if key not in fields:
            raise VolumeError(path, f"NRRD header has no '{key}' field")
        return fields[key]

    dim = _int(path, "dimension", need("dimension"))
    sizes = _ints(path, "sizes", need("sizes"))
    if len(sizes) != dim or min(sizes, default=0) < 1:
        raise VolumeError(
            path, f"'sizes: {fields['sizes']}' must give {dim} positive sizes (dimension: {dim})"
        )
    type_text = " ".join(need("type").split())
    if type_text.lower() not in _NRRD_TYPES:
        raise VolumeError(
            path,
            f"unsupported NRRD type {type_text!r} (supported: the signed and unsigned "
            "8/16/32/64-bit integers, float, double)",
        )
    dtype = np.dtype(_NRRD_TYPES[type_text.lower()])
    enc_text = need("encoding").strip().lower()
    if enc_text not in _NRRD_ENCODINGS:
        raise VolumeError(
            path, f"unsupported NRRD encoding {enc_text!r} (supported: raw, gzip, bzip2, ascii, hex)"
        )
    encoding = _NRRD_ENCODINGS[enc_text]
    endian_text = fields.get("endian", "").strip().lower()
    if endian_text not in ("", "little", "big"):
        raise VolumeError(path, f"NRRD endian must be 'little' or 'big', got {fields['endian']!r}")
    if not endian_text and dtype.itemsize > 1 and encoding != "ascii":
        warnings.append("NRRD header has no 'endian' field: little-endian assumed")
    big = endian_text == "big"

    # Frame.
    space_text = fields.get("space", "").strip().lower()
    to_lps = np.eye(3)
    if space_text:
        if space_text.endswith("-time") or space_text in ("rast", "last", "lpst"):
            raise VolumeError(
                path, f"NRRD space {fields['space']!r} has a time axis; only 3-D volumes are supported"
            )
        if space_text not in _NRRD_SPACES:
            raise VolumeError(path, f"unknown NRRD space {fields['space']!r}")
        to_lps, note = _NRRD_SPACES[space_text]
        if note:
            warnings.append(note)
    elif "space dimension" in fields:
        sdim = _int(path, "space dimension", fields["space dimension"])
        if sdim != 3:
            raise VolumeError(path, f"NRRD space dimension is {sdim}; only 3-D space is supported")
        warnings.append(
            "NRRD gives a space dimension but no anatomical space: its x, y, z are taken as L, P, S"
        )

    # Which axes are spatial.
    directions: list[np.ndarray | None] | None = None
    if "space directions" in fields:
        found = [m.group(0) for m in _VECTOR.finditer(fields["space directions"])]
        if len(found) != dim:
            raise VolumeError(
                path,
                f"'space directions' must give {dim} vectors or 'none', got {fields['space directions']!r}",
            )
        directions = [_nrrd_vector(path, "space directions", t) for t in found]
        spatial = [v is not None for v in directions]
    elif "kinds" in fields:
        kinds = fields["kinds"].split()
        if len(kinds) != dim:
            raise VolumeError(path, f"'kinds' must give {dim} kinds, got {fields['kinds']!r}")
        spatial = [k.lower() in _SPATIAL_KINDS for k in kinds]
    else:
        spatial = [True] * dim
    for axis, (is_spatial, size) in enumerate(zip(spatial, sizes, strict=True)):
        if not is_spatial and size != 1:
            raise VolumeError(
                path,
                f"NRRD axis {axis} is not spatial and has {size} samples (vector, colour or "
                "multi-channel data); only single-channel 3-D volumes are supported",
            )
    axes = [a for a in range(dim) if spatial[a]]
    if len(axes) != 3:
        raise VolumeError(
            path, f"NRRD has {len(axes)} spatial axes (sizes {sizes}); only 3-D volumes are supported"
        )
    shape_ijk = (sizes[axes[0]], sizes[axes[1]], sizes[axes[2]])

    # Geometry.
    if directions is not None:
        cols = np.stack([to_lps @ directions[a] for a in axes], axis=1)  # type: ignore[operator]
        spacing, direction = _orthonormal_axes(path, cols)
        if "space origin" in fields:
            raw_origin = _nrrd_vector(path, "space origin", fields["space origin"])
            origin = np.zeros(3) if raw_origin is None else to_lps @ raw_origin
        else:
            origin = np.zeros(3)
            warnings.append("NRRD header has no 'space origin': (0, 0, 0) assumed")
    else:
        warnings.append(
            "NRRD header has no 'space directions': orientation unknown, LPS axes assumed "
            "(i -> left, j -> posterior, k -> superior)"
        )
        orientation_known = False
        direction = np.eye(3)
        spacing = np.ones(3)
        origin = np.zeros(3)
        if "spacings" in fields:
            values = _floats(path, "spacings", fields["spacings"], dim)[axes]
            bad = ~np.isfinite(values) | (values == 0)
            if bad.any():
                warnings.append("some NRRD spacings are missing (nan): 1 mm assumed for them")
            # A negative spacing flips that axis.
            spacing = np.where(bad, 1.0, np.abs(values))
            direction = np.diag(np.where(bad, 1.0, np.sign(values)))
        else:
            warnings.append("NRRD header has no 'spacings': 1 mm voxels assumed")
        if "axis mins" in fields:
            mins = _floats(path, "axis mins", fields["axis mins"], dim)[axes]
            origin = np.where(np.isfinite(mins), mins, 0.0)

    # Data.
    line_skip = _int(path, "line skip", fields.get("line skip", "0"))
    byte_skip = _int(path, "byte skip", fields.get("byte skip", "0"))
    if line_skip < 0 or byte_skip < -1:
        raise VolumeError(path, f"line skip ({line_skip}) must be >= 0 and byte skip ({byte_skip}) >= -1")
    data_file = fields.get("data file")
    if data_file is None:
        if offset is None:
            raise VolumeError(path, "NRRD header has no 'data file' and no blank line before attached data")
        pieces = [
            _Piece(path, encoding, start=offset, line_skip=line_skip, byte_skip=byte_skip, is_header=True)
        ]
    else:
        tokens = data_file.split()
        if tokens[:1] == ["LIST"]:
            subdim = _int(path, "data file sub-dimension", tokens[1]) if len(tokens) > 1 else dim - 1
            names = listed
        elif (
            len(tokens) in (4, 5)
            and "%" in tokens[0]
            and all(re.fullmatch(r"[+-]?\d+", t) for t in tokens[1:])
        ):
            names = _pattern_files(path, tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3]))
            subdim = int(tokens[4]) if len(tokens) == 5 else dim - 1
        else:
            names, subdim = [data_file.strip()], dim
        _split_into_files(path, names, sizes, subdim)
        pieces = [_Piece(path.parent / n, encoding, line_skip=line_skip, byte_skip=byte_skip) for n in names]
    flat, more = _read_pieces(path, pieces, math.prod(sizes), dtype, big)
    meta: dict[str, Any] = {
        "source": str(path),
        "format": "nrrd",
        "orientation_known": orientation_known,
        "warnings": warnings + more,
        "header": dict(fields),
        "key_values": pairs,
    }
    return _make_volume(path, flat, shape_ijk, spacing, origin, direction, meta)


# ----------------------------------------------------------------------------------------------------
# NIfTI
# ----------------------------------------------------------------------------------------------------
_UNIT_TO_MM = {"meter": 1000.0, "mm": 1.0, "micron": 1e-3, "unknown": 1.0}


def _nifti_values(raw: np.ndarray, slope: float, inter: float) -> np.ndarray:
    """Apply scl_slope/scl_inter, keeping an integer type when the scaled values are whole numbers."""
    raw = raw.astype(raw.dtype.newbyteorder("="), copy=False)
    if slope == 1.0 and inter == 0.0:
        return raw
    if raw.dtype.kind in "iu" and float(slope).is_integer() and float(inter).is_integer():
        wide = raw.astype(np.int64) * int(slope) + int(inter)
        lo, hi = (int(wide.min()), int(wide.max())) if wide.size else (0, 0)
        for t in (np.int16, np.int32):
            if np.iinfo(t).min <= lo and hi <= np.iinfo(t).max:
                return wide.astype(t)
        return wide
    ftype = np.float64 if raw.dtype == np.float64 else np.float32
    return raw.astype(ftype) * ftype(slope) + ftype(inter)


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def _nifti_image(path: Path, fileobj: IO[bytes], nib: Any) -> tuple[Any, np.ndarray]:
    """Parse the NIfTI-1/-2 header from an open (possibly gunzipping) file; the data stay unread. Returns the
    image and the header's own pixdim[1:4] as stored (nibabel "fixes" zeros and NaN on reading)."""
    try:
        head = fileobj.read(540)
        fileobj.seek(0)
        sizes = (int.from_bytes(head[:4], "little"), int.from_bytes(head[:4], "big"))
        order = "<" if sizes[0] in (348, 540) else ">"
        # Check the magic here: nibabel would print its header "fixes" for a non-NIfTI file before failing.
        if 348 in sizes and len(head) >= 348 and head[344:348] == b"n+1\0":
            cls, pixdim = nib.Nifti1Image, np.frombuffer(head, f"{order}f4", 3, 80).astype(float)
        elif 540 in sizes and head[4:8] == b"n+2\0":
            cls, pixdim = nib.Nifti2Image, np.frombuffer(head, f"{order}f8", 3, 112).astype(float)
        else:
            raise VolumeError(path, f"not a single-file NIfTI-1/-2 image (starts with {_shown(head[:348])})")
        holder = nib.FileHolder(fileobj=fileobj)
        return cls.from_file_map({"header": holder, "image": holder}, mmap=False), pixdim
    except (VolumeError, MemoryError):
        raise
    except Exception as exc:  # nibabel header errors, gzip/zlib/OS errors alike
        raise VolumeError(path, f"not a readable NIfTI file ({_one_line(exc)})") from None


def read_nifti(path: str | Path) -> Volume:
    """Read a NIfTI-1 or NIfTI-2 volume (``.nii``, ``.nii.gz``) with nibabel and flip it from RAS+ to LPS.

    The world affine is the sform when ``sform_code > 0``, else the qform when ``qform_code > 0``, else the
    voxel sizes in ``pixdim`` with an identity direction (and a warning). The affine maps (i, j, k) to RAS+
    mm; negating its first two rows gives LPS. ``scl_slope``/``scl_inter`` are applied (integer results stay
    integer). nibabel's ``(i, j, k)`` array is reordered to a C-contiguous ``hu[k, j, i]``.

    Parameters
    ----------
    path : str or Path
        The ``.nii`` or ``.nii.gz`` file.

    Returns
    -------
    Volume
        Geometry in LPS mm, ``meta["format"] == "nifti"``, ``meta["affine_source"]`` one of ``sform``,
        ``qform``, ``pixdim``.

    Raises
    ------
    VolumeError
        Not a NIfTI file, corrupted or truncated data, fewer than 3 or more than 3 non-singleton dimensions
        (e.g. a 4-D time series), complex or RGB samples, a sheared affine.
    """
    path = Path(path)
    try:
        import nibabel as nib
    except ImportError:  # pragma: no cover - nibabel is a declared dependency
        from .errors import MissingExtraError

        raise MissingExtraError(
            path, "reading NIfTI needs the 'nibabel' package (pip install nibabel)"
        ) from None
    try:
        fileobj: IO[bytes] = gzip.open(path, "rb") if path.name.lower().endswith(".gz") else path.open("rb")
    except FileNotFoundError:
        raise VolumeError(path, "no such file") from None
    except OSError as exc:
        raise VolumeError(path, f"cannot read: {exc.strerror or exc}") from None
    with fileobj:
        img, stored_pixdim = _nifti_image(path, fileobj, nib)
        header = img.header
        shape = tuple(int(s) for s in img.shape)
        if len(shape) < 3:
            raise VolumeError(path, f"NIfTI image is {len(shape)}-D (shape {shape}); a 3-D volume is needed")
        if min(shape[:3]) < 1:
            raise VolumeError(path, f"NIfTI dim[1:4] {list(shape[:3])} must all be at least 1")
        if any(s != 1 for s in shape[3:]):
            raise VolumeError(
                path,
                f"NIfTI image is {len(shape)}-D with shape {shape} ({math.prod(shape[3:])} volumes); only a "
                "single 3-D volume is supported: extract one volume first",
            )
        try:
            raw = np.asanyarray(img.dataobj.get_unscaled())
            if isinstance(fileobj, gzip.GzipFile):
                fileobj.read()  # reach the gzip trailer so its CRC is checked; nibabel stops at the data end
        except MemoryError:
            raise
        except Exception as exc:  # OSError, EOFError, zlib.error, ValueError ... from nibabel or gzip
            problem = _one_line(exc).replace(str(path), "the file")
            raise VolumeError(path, f"cannot read NIfTI data: corrupted or truncated ({problem})") from None
    warnings: list[str] = []
    orientation_known = True
    sform, scode = header.get_sform(coded=True)
    qform, qcode = header.get_qform(coded=True)
    if scode and scode > 0:
        affine, source = np.asarray(sform, float), "sform"
    elif qcode and qcode > 0:
        affine, source = np.asarray(qform, float), "qform"
    else:
        pixdim = np.abs(stored_pixdim)
        if not np.all(np.isfinite(pixdim) & (pixdim > 0)):  # was taken as 1 mm, silently
            raise VolumeError(path, f"pixdim[1:4] {pixdim.tolist()} must be positive voxel sizes (the file has no "
                                    "sform or qform to take them from)")  # fmt: skip
        affine, source = np.diag([*pixdim, 1.0]), "pixdim"
        warnings.append(
            "NIfTI has neither sform nor qform (both codes 0): orientation unknown, voxel sizes from "
            "pixdim and LPS axes assumed (i -> left, j -> posterior, k -> superior)"
        )
        orientation_known = False
    unit = header.get_xyzt_units()[0]
    to_mm = _UNIT_TO_MM.get(unit, 1.0)
    if unit not in _UNIT_TO_MM:
        warnings.append(f"NIfTI spatial unit {unit!r} is unknown: mm assumed")
    if source != "pixdim":
        affine = np.diag([-1.0, -1.0, 1.0, 1.0]) @ affine  # RAS+ -> LPS: negate the x and y rows
    spacing, direction = _orthonormal_axes(path, affine[:3, :3] * to_mm)
    origin = affine[:3, 3] * to_mm if source != "pixdim" else np.zeros(3)
    if raw.dtype.kind == "b":
        raw = raw.astype(np.uint8)
    if raw.dtype.kind not in "iuf":
        raise VolumeError(path, f"NIfTI samples of type {raw.dtype} are not supported (need real scalars)")
    # nibabel moves scl_slope/scl_inter from the header to the array proxy when it loads an image.
    slope = float(getattr(img.dataobj, "slope", 1.0))
    inter = float(getattr(img.dataobj, "inter", 0.0))
    values = _nifti_values(raw.reshape(shape[:3]), slope, inter)
    hu = np.ascontiguousarray(values.transpose(2, 1, 0))
    descrip = bytes(header["descrip"].item()).split(b"\0")[0].decode("latin-1", "replace")
    meta: dict[str, Any] = {
        "source": str(path),
        "format": "nifti",
        "orientation_known": orientation_known,
        "warnings": warnings,
        "affine_source": source,
        "sform_code": int(scode or 0),
        "qform_code": int(qcode or 0),
        "descrip": descrip,
    }
    return _make_volume(
        path, hu.reshape(-1), (shape[0], shape[1], shape[2]), spacing, origin, direction, meta
    )


# ----------------------------------------------------------------------------------------------------
# Writers
# ----------------------------------------------------------------------------------------------------
def _check_volume(volume: Volume, path: str | Path, suffixes: tuple[str, ...]) -> tuple[Path, np.ndarray]:
    if not isinstance(volume, Volume):
        raise TypeError(f"`volume` must be a Volume, got {type(volume).__name__}")
    path = Path(path)
    if not path.name.lower().endswith(suffixes):
        raise ValueError(f"`path` must end in {' or '.join(suffixes)}, got {path.name!r}")
    hu = volume.hu
    if hu.dtype.kind == "b":
        hu = hu.astype(np.uint8)
    elif hu.dtype == np.float16:
        hu = hu.astype(np.float32)
    if hu.dtype.newbyteorder("=") not in _MET_NAMES:
        raise ValueError(f"`volume.hu` must hold real integers or floats, got dtype {hu.dtype}")
    return path, np.ascontiguousarray(hu, dtype=hu.dtype.newbyteorder("<"))


def _num(x: float) -> str:
    return repr(float(x) + 0.0)  # shortest text that reads back to the same double; no "-0.0"


def _nums(values: Any) -> str:
    return " ".join(_num(v) for v in np.asarray(values, float).reshape(-1))


def _byte_chunks(data: np.ndarray) -> Iterator[memoryview]:
    view = memoryview(data.reshape(-1).view(np.uint8))
    for start in range(0, len(view), _OUT_CHUNK):
        yield view[start : start + _OUT_CHUNK]


def _zlib_payload(data: np.ndarray) -> list[bytes]:
    comp = zlib.compressobj(_COMPRESS_LEVEL)
    parts = [comp.compress(chunk) for chunk in _byte_chunks(data)]
    parts.append(comp.flush())
    return parts


def _orientation_letters(direction: np.ndarray) -> str:
    """MetaIO AnatomicalOrientation: per axis the side it runs *from* (identity is 'RAI', as in ITK)."""
    letters = []
    for c in range(3):
        r = int(np.argmax(np.abs(direction[:, c])))
        positive = direction[r, c] > 0
        letters.append(("RL", "AP", "IS")[r][0 if positive else 1])
    return "".join(letters)


def write_metaimage(volume: Volume, path: str | Path, *, compress: bool = True) -> Path:
    """Write `volume` as MetaImage: ``.mha`` (attached data) or ``.mhd`` plus ``.raw`` (``.zraw`` compressed).

    Parameters
    ----------
    volume : Volume
        The volume; its LPS geometry is MetaImage's own frame.
    path : str or Path
        Destination ending in ``.mha`` or ``.mhd``.
    compress : bool, optional
        zlib-compress the samples (``CompressedData = True``). Default True.

    Returns
    -------
    Path
        The header path written.

    Raises
    ------
    ValueError
        A wrong suffix or an unsupported sample type.
    VolumeError
        The file cannot be written (the destination is left as it was).
    """
    path, data = _check_volume(volume, path, (".mha", ".mhd"))
    parts = _zlib_payload(data) if compress else None
    local = path.name.lower().endswith(".mha")
    data_name = "LOCAL" if local else path.name[: -len(".mhd")] + (".zraw" if compress else ".raw")
    ni, nj, nk = volume.shape_ijk
    lines = [
        "ObjectType = Image",
        "NDims = 3",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        f"CompressedData = {compress}",
    ]
    if parts is not None:
        lines.append(f"CompressedDataSize = {sum(len(p) for p in parts)}")
    lines += [
        # Column-major, as ITK reads and writes it: first the direction of axis i, then j, then k.
        f"TransformMatrix = {_nums(volume.direction.T)}",
        f"Offset = {_nums(volume.origin)}",
        "CenterOfRotation = 0 0 0",
        f"AnatomicalOrientation = {_orientation_letters(volume.direction)}",
        f"ElementSpacing = {_nums(volume.spacing)}",
        f"DimSize = {ni} {nj} {nk}",
        f"ElementType = {_MET_NAMES[data.dtype.newbyteorder('=')]}",
        f"ElementDataFile = {data_name}",
    ]
    header = ("\n".join(lines) + "\n").encode("ascii")

    def payload(fh: IO[bytes]) -> None:
        for part in parts if parts is not None else _byte_chunks(data):
            fh.write(part)

    if local:
        with atomic_path(path) as tmp, tmp.open("wb") as fh:
            fh.write(header)
            payload(fh)
    else:
        with atomic_path(path.with_name(data_name)) as tmp, tmp.open("wb") as fh:
            payload(fh)
        with atomic_path(path) as tmp:
            tmp.write_bytes(header)
    return path


def write_nrrd(volume: Volume, path: str | Path, *, encoding: str = "gzip") -> Path:
    """Write `volume` as NRRD in LPS: ``.nrrd`` with attached data, or ``.nhdr`` plus ``.raw``/``.raw.gz``.

    Parameters
    ----------
    volume : Volume
        The volume.
    path : str or Path
        Destination ending in ``.nrrd`` or ``.nhdr``.
    encoding : {"gzip", "raw"}, optional
        Sample encoding. Default ``"gzip"``.

    Returns
    -------
    Path
        The header path written.

    Raises
    ------
    ValueError
        A wrong suffix, encoding or sample type.
    VolumeError
        The file cannot be written (the destination is left as it was).
    """
    path, data = _check_volume(volume, path, (".nrrd", ".nhdr"))
    encoding = {"gz": "gzip"}.get(encoding, encoding)
    if encoding not in ("gzip", "raw"):
        raise ValueError(f"`encoding` must be 'gzip' or 'raw', got {encoding!r}")
    attached = path.name.lower().endswith(".nrrd")
    data_name = (
        None if attached else path.name[: -len(".nhdr")] + (".raw.gz" if encoding == "gzip" else ".raw")
    )
    ni, nj, nk = volume.shape_ijk
    axes = volume.direction * volume.spacing[None, :]
    values = "Hounsfield units" if volume.is_hu else "scanner units (not calibrated HU)"
    lines = [
        "NRRD0004",
        "# Complete NRRD file format specification at: http://teem.sourceforge.net/nrrd/format.html",
        f"# Written by facerecon: LPS frame, millimetres, values in {values}",
        f"type: {_NRRD_TYPE_NAMES[data.dtype.newbyteorder('=')]}",
        "dimension: 3",
        "space: left-posterior-superior",
        f"sizes: {ni} {nj} {nk}",
        "space directions: " + " ".join(f"({','.join(_num(x) for x in axes[:, c])})" for c in range(3)),
        "kinds: domain domain domain",
        "endian: little",
        f"encoding: {encoding}",
        f"space origin: ({','.join(_num(x) for x in volume.origin)})",
        'space units: "mm" "mm" "mm"',
    ]
    if data_name is not None:
        lines.append(f"data file: {data_name}")
    header = ("\n".join(lines) + "\n").encode("ascii")

    def payload(fh: IO[bytes]) -> None:
        if encoding == "gzip":
            with gzip.GzipFile(fileobj=fh, mode="wb", compresslevel=_COMPRESS_LEVEL, mtime=0) as gz:
                for chunk in _byte_chunks(data):
                    gz.write(chunk)
        else:
            for chunk in _byte_chunks(data):
                fh.write(chunk)

    if data_name is None:
        with atomic_path(path) as tmp, tmp.open("wb") as fh:
            fh.write(header + b"\n")
            payload(fh)
    else:
        with atomic_path(path.with_name(data_name)) as tmp, tmp.open("wb") as fh:
            payload(fh)
        with atomic_path(path) as tmp:
            tmp.write_bytes(header)
    return path


def write_nifti(volume: Volume, path: str | Path) -> Path:
    """Write `volume` as NIfTI-1 (``.nii`` or ``.nii.gz``) with its RAS+ affine in both sform and qform.

    Both codes are 1 (scanner anatomical); units are mm. NIfTI-1 stores the affine as float32, so positions
    read back to about 2**-24 of their magnitude (about 2e-5 mm at 300 mm).

    Parameters
    ----------
    volume : Volume
        The volume; LPS is flipped to RAS+ (first two affine rows negated).
    path : str or Path
        Destination ending in ``.nii`` or ``.nii.gz``.

    Returns
    -------
    Path
        The path written.

    Raises
    ------
    ValueError
        A wrong suffix or an unsupported sample type.
    VolumeError
        The file cannot be written (the destination is left as it was).
    """
    import nibabel as nib

    path, data = _check_volume(volume, path, (".nii", ".nii.gz"))
    affine = np.diag([-1.0, -1.0, 1.0, 1.0]) @ volume.ijk_to_lps
    img = nib.Nifti1Image(data.transpose(2, 1, 0), affine, dtype=data.dtype.newbyteorder("="))
    img.header.set_xyzt_units("mm")
    img.set_sform(affine, code=1)
    img.set_qform(affine, code=1)
    img.header["descrip"] = b"facerecon: RAS+ mm (from LPS)" + (
        b", HU" if volume.is_hu else b", scanner units"
    )
    suffix = ".nii.gz" if path.name.lower().endswith(".gz") else ".nii"
    with atomic_path(path, suffix=suffix) as tmp:
        try:
            nib.save(img, str(tmp))
        except OSError:
            raise
        except Exception as exc:  # nibabel header or data errors
            raise VolumeError(path, f"cannot write NIfTI ({type(exc).__name__}: {exc})") from None
    return path
