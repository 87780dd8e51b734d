"""DICOM CT series: read a folder into a :class:`Volume`, write a :class:`Volume` as a CT series.

Reading follows the rules of domain notes §4: slices are sorted by ImagePositionPatient projected on the slice
normal (the cross product of the two ImageOrientationPatient directions), the slice step comes from those
positions (never from SliceThickness), RescaleSlope/RescaleIntercept are applied per slice, and gaps,
duplicates, mixed series and gantry tilt are detected. Patient coordinates are LPS millimetres, as DICOM
defines them.
"""

from __future__ import annotations

import math
import os
import stat
import warnings
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
from pydicom.errors import InvalidDicomError
from pydicom.multival import MultiValue
from pydicom.pixels import get_decoder
from pydicom.pixels import pixel_array as _frame_pixel_array
from pydicom.uid import (
    PYDICOM_IMPLEMENTATION_UID,
    UID,
    CTImageStorage,
    ExplicitVRLittleEndian,
    MRImageStorage,
    generate_uid,
)
from pydicom.valuerep import format_number_as_ds

from .errors import MissingExtraError, VolumeError
from .model import MAX_PIXEL_MM, MIN_PIXEL_MM, Volume, check_memory
from .progress import Progress

__all__ = ["read_dicom_series", "write_dicom_series"]

_DICOMDIR_SOP_CLASS = "1.2.840.10008.1.3.10"
_TILT_LIMIT_DEG = 0.1
"""Positions stepping further than this off the slice normal are treated as gantry tilt and corrected."""
_IRREGULAR_FRACTION = 0.01
"""Steps differing from the median (or positions off the uniform grid) by more than this fraction of a step
are resampled."""
_GAP_FACTOR = 2.0
"""A step longer than this many median steps is a gap: refused."""
_ORIENTATION_ATOL = 1e-3
"""Direction cosines of two slices closer than this (about 0.06 degrees) are the same orientation."""
_COMPRESSED_HINT = "pip install 'facerecon[compressed]' (pylibjpeg, python-gdcm)"
_PROGRESS_SCAN = 0.1
"""Share of the progress bar spent reading headers."""


# ----------------------------------------------------------------------------------------------------
# header scan
# ----------------------------------------------------------------------------------------------------
@dataclass
class _Frame:
    """One 2-D image of a series: a single-frame file, or one frame of an enhanced multi-frame file."""

    path: Path
    name: str  # path relative to the scanned folder, for messages
    index: int | None  # frame number (0-based) in a multi-frame file, None for a single-frame file
    sop_uid: str
    rows: int
    cols: int
    position: np.ndarray | None  # ImagePositionPatient, LPS mm
    orientation: np.ndarray | None  # ImageOrientationPatient (row direction, column direction)
    pixel_spacing: np.ndarray | None  # [row spacing (between rows, along j), column spacing (along i)] mm
    slope: float
    intercept: float
    has_rescale: bool
    padding: tuple[int, int] | None  # inclusive range of stored values that mean "no data"
    transfer_syntax: UID
    localizer: bool
    problem: str | None = None  # why this frame cannot be used (raised only if its series is chosen)

    @property
    def label(self) -> str:
        return self.name if self.index is None else f"{self.name} (frame {self.index + 1})"


@dataclass
class _Series:
    uid: str
    modality: str
    description: str
    header: Dataset  # header of the first file (by path), for provenance
    frames: list[_Frame] = field(default_factory=list)

    @property
    def files(self) -> list[Path]:
        return sorted({f.path for f in self.frames})

    def summary(self) -> dict[str, Any]:
        return {
            "series_uid": self.uid,
            "modality": self.modality,
            "description": self.description,
            "n_slices": len(self.frames),
        }


@dataclass
class _Scan:
    series: dict[str, _Series] = field(default_factory=dict)
    n_checked: int = 0
    non_dicom: list[str] = field(default_factory=list)
    not_regular: list[str] = field(default_factory=list)  # pipes, sockets, devices: never opened (they can block)
    unreadable: list[str] = field(default_factory=list)  # folders or files the user may not read
    n_dicomdir: int = 0
    non_image: Counter = field(default_factory=Counter)  # modality -> count of DICOM files without pixels
    corrupt: list[tuple[str | None, Path, str]] = field(default_factory=list)  # (series uid, file, problem)
    pydicom_warnings: dict[Path, list[str]] = field(default_factory=dict)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def _text(ds: Dataset, keyword: str) -> str:
    value = ds.get(keyword)
    if value is None:
        return ""
    return str(value).strip()


def _numbers(ds: Dataset | None, keyword: str, n: int) -> tuple[np.ndarray | None, str | None]:
    """`n` finite floats from a DS/IS element, or None and a problem description."""
    value = None if ds is None else ds.get(keyword)
    if value is None or (isinstance(value, str | bytes) and not value.strip()):
        return None, f"{keyword} is missing"
    items = list(value) if isinstance(value, MultiValue | list | tuple) else [value]
    try:
        arr = np.array([float(v) for v in items], dtype=float)
    except (TypeError, ValueError):
        return None, f"{keyword} must be {n} numbers, got {value!r}"
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        return None, f"{keyword} must be {n} finite numbers, got {value!r}"
    return arr, None


def _functional_item(ds: Dataset, per_frame: Dataset | None, sequence: str) -> Dataset | None:
    """The item of functional group `sequence` for one frame: per-frame first, then shared."""
    shared = ds.get("SharedFunctionalGroupsSequence")
    for container in (per_frame, shared[0] if shared else None):
        if container is None:
            continue
        seq = container.get(sequence)
        if seq:
            return seq[0]
    return None


def _rescale(item: Dataset | None) -> tuple[float, float, bool, str | None]:
    if item is None or ("RescaleSlope" not in item and "RescaleIntercept" not in item):
        return 1.0, 0.0, False, None
    def value(keyword: str, default: float) -> float:
        v = item.get(keyword, default)
        return default if v is None or (isinstance(v, str | bytes) and not v.strip()) else float(v)

    try:  # an empty element takes the default; a 0 slope is refused below (it was read as 1)
        slope = value("RescaleSlope", 1.0)
        intercept = value("RescaleIntercept", 0.0)
    except (TypeError, ValueError):
        return (
            1.0,
            0.0,
            False,
            (
                f"RescaleSlope/RescaleIntercept are not numbers: {item.get('RescaleSlope')!r}, "
                f"{item.get('RescaleIntercept')!r}"
            ),
        )
    if not (math.isfinite(slope) and math.isfinite(intercept)) or slope == 0.0:
        return 1.0, 0.0, False, f"invalid RescaleSlope {slope!r} / RescaleIntercept {intercept!r}"
    # 16-bit samples times the slope plus the intercept must give values a CT can hold (HU span some 4000);
    # these bounds are far outside any scanner's (slope 1, intercept -1024 usually) and keep float32 finite.
    if abs(slope) > 1e4 or abs(intercept) > 1e6:
        return 1.0, 0.0, False, (f"implausible RescaleSlope {slope!r} / RescaleIntercept {intercept!r} (no CT "
                                 "maps its samples that far)")  # fmt: skip
    return slope, intercept, True, None


def _padding(ds: Dataset) -> tuple[int, int] | None:
    if "PixelPaddingValue" not in ds:
        return None
    try:
        value = int(ds.PixelPaddingValue)
        limit = int(ds.PixelPaddingRangeLimit) if "PixelPaddingRangeLimit" in ds else value
    except (TypeError, ValueError):
        return None
    return (min(value, limit), max(value, limit))


def _frames_of(ds: Dataset, path: Path, name: str) -> list[_Frame]:
    """The image frames of one file (header only)."""
    try:
        rows, cols = int(ds.get("Rows") or 0), int(ds.get("Columns") or 0)
    except (TypeError, ValueError):
        rows, cols = 0, 0
    ts = ds.file_meta.get("TransferSyntaxUID") if hasattr(ds, "file_meta") else None
    ts = UID(str(ts)) if ts else UID("")
    image_type = ds.get("ImageType") or []
    image_type = [image_type] if isinstance(image_type, str) else list(image_type)
    localizer = any(str(v).upper() == "LOCALIZER" for v in image_type)
    sop_uid = _text(ds, "SOPInstanceUID") or str(path)
    padding = _padding(ds)
    common = dict(
        path=path,
        name=name,
        sop_uid=sop_uid,
        rows=rows,
        cols=cols,
        padding=padding,
        transfer_syntax=ts,
        localizer=localizer,
    )
    base_problem = None
    if not ts:
        base_problem = "the file meta has no TransferSyntaxUID"
    elif rows < 1 or cols < 1:
        base_problem = f"invalid Rows/Columns {ds.get('Rows')!r} x {ds.get('Columns')!r}"
    elif int(ds.get("SamplesPerPixel", 1) or 1) != 1:
        base_problem = f"{ds.SamplesPerPixel} samples per pixel (colour image); a CT has 1"
    try:
        n_frames = int(ds.get("NumberOfFrames", 1) or 1)
    except (TypeError, ValueError):
        n_frames, base_problem = 1, f"invalid NumberOfFrames {ds.get('NumberOfFrames')!r}"

    per_frame_seq = ds.get("PerFrameFunctionalGroupsSequence")
    if per_frame_seq is None and n_frames > 1:
        frame = _Frame(
            index=None,
            position=None,
            orientation=None,
            pixel_spacing=None,
            slope=1.0,
            intercept=0.0,
            has_rescale=False,
            **common,
        )
        frame.problem = (
            f"multi-frame image ({n_frames} frames) without per-frame positions "
            "(PerFrameFunctionalGroupsSequence): only single-frame series and enhanced multi-frame CT are "
            "supported"
        )
        return [frame]
    def frame_from(index: int | None, position_item, orientation_item, spacing_item, rescale_item) -> _Frame:
        position, p1 = _numbers(position_item, "ImagePositionPatient", 3)
        orientation, p2 = _numbers(orientation_item, "ImageOrientationPatient", 6)
        spacing, p3 = _numbers(spacing_item, "PixelSpacing", 2)
        if spacing is not None and not np.all((spacing >= MIN_PIXEL_MM) & (spacing <= MAX_PIXEL_MM)):
            p3 = (f"PixelSpacing {spacing.tolist()} mm is outside {MIN_PIXEL_MM:g}-{MAX_PIXEL_MM:g} mm "
                  "(no CT has such pixels: a damaged header)")  # fmt: skip
            spacing = None
        slope, intercept, has_rescale, p4 = _rescale(rescale_item)
        frame = _Frame(
            index=index,
            position=position,
            orientation=orientation,
            pixel_spacing=spacing,
            slope=slope,
            intercept=intercept,
            has_rescale=has_rescale,
            **common,
        )
        frame.problem = base_problem or p1 or p2 or p3 or p4
        return frame

    if per_frame_seq is None:
        return [frame_from(None, ds, ds, ds, ds)]

    frames = []
    if len(per_frame_seq) != n_frames:
        base_problem = base_problem or (
            f"PerFrameFunctionalGroupsSequence has {len(per_frame_seq)} items for {n_frames} frames"
        )
    for index, item in enumerate(per_frame_seq):
        transform = _functional_item(ds, item, "PixelValueTransformationSequence")
        frames.append(frame_from(
            index,
            _functional_item(ds, item, "PlanePositionSequence"),
            _functional_item(ds, item, "PlaneOrientationSequence"),
            _functional_item(ds, item, "PixelMeasuresSequence"),
            transform if transform is not None else ds,
        ))  # fmt: skip
    return frames


def _is_image_sop_class(uid: str) -> bool:
    try:
        return "Image Storage" in UID(uid).name
    except Exception:  # noqa: BLE001 - an unknown UID is simply not an image class we know
        return False


def _scan_folder(folder: Path, progress: Progress | None) -> _Scan:
    paths: list[Path] = []
    unreadable: list[str] = []
    not_regular: list[str] = []

    def walk_error(exc: OSError) -> None:
        unreadable.append(f"{Path(exc.filename).relative_to(folder).as_posix() or '.'} ({exc.strerror})")

    for root, dirs, files in os.walk(folder, onerror=walk_error):
        dirs.sort()
        for f in sorted(files):
            p = Path(root) / f
            try:
                regular = stat.S_ISREG(p.stat().st_mode)  # stat never blocks; opening a named pipe would
            except OSError as exc:
                unreadable.append(f"{p.relative_to(folder).as_posix()} ({exc.strerror})")
                continue
            if regular:
                paths.append(p)
            else:
                not_regular.append(p.relative_to(folder).as_posix())
    paths.sort()
    scan = _Scan(n_checked=len(paths), not_regular=not_regular, unreadable=unreadable)
    step = max(1, len(paths) // 20)
    for n, path in enumerate(paths, 1):
        if progress is not None and (n % step == 0 or n == len(paths)):
            progress(_PROGRESS_SCAN * n / len(paths), f"reading headers {n}/{len(paths)}")
        name = path.relative_to(folder).as_posix()
        try:
            with path.open("rb") as fh:
                size = os.fstat(fh.fileno()).st_size
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    ds = pydicom.dcmread(fh, stop_before_pixels=True, force=False)
                at_end = fh.tell() >= size
        except InvalidDicomError:
            scan.non_dicom.append(name)
            continue
        except OSError as exc:
            scan.unreadable.append(f"{name} ({exc.strerror or exc})")
            continue
        except Exception as exc:  # noqa: BLE001 - pydicom raises many types on damaged headers
            # Its series cannot be told: refused below only if the chosen series seems to miss it.
            scan.corrupt.append((None, path, _first_line(exc)))
            continue
        if caught:
            scan.pydicom_warnings[path] = [str(w.message).splitlines()[0] for w in caught]

        if path.name.upper() != "DICOMDIR" and not len(getattr(ds, "file_meta", ())):
            # The 'DICM' prefix but no File Meta Information: damaged beyond the preamble.
            raise VolumeError(
                path, "truncated or corrupt DICOM file: no File Meta Information after the 'DICM' prefix"
            )
        sop_class = str(ds.file_meta.get("MediaStorageSOPClassUID", "") or ds.get("SOPClassUID", ""))
        if path.name.upper() == "DICOMDIR" or sop_class == _DICOMDIR_SOP_CLASS:
            scan.n_dicomdir += 1
            continue
        series_uid = _text(ds, "SeriesInstanceUID") or None
        if "Rows" not in ds:
            if at_end and _is_image_sop_class(sop_class):
                scan.corrupt.append(
                    (series_uid, path, "the file ends before the image attributes and pixel data")
                )
            else:
                scan.non_image[_text(ds, "Modality") or "unknown modality"] += 1
            continue
        if at_end:
            scan.corrupt.append((series_uid, path, "the file ends before the pixel data"))
            continue
        key = series_uid or "(no SeriesInstanceUID)"
        if key not in scan.series:
            scan.series[key] = _Series(
                uid=key,
                modality=_text(ds, "Modality").upper(),
                description=_text(ds, "SeriesDescription"),
                header=ds,
            )
        scan.series[key].frames.extend(_frames_of(ds, path, name))
    return scan


# ----------------------------------------------------------------------------------------------------
# choosing the series
# ----------------------------------------------------------------------------------------------------
def _describe_series(series: _Series) -> str:
    desc = f", '{series.description}'" if series.description else ""
    return f"{series.uid} ({series.modality or 'no modality'}, {len(series.frames)} slices{desc})"


def _choose_series(folder: Path, scan: _Scan, series_uid: str | None, notes: list[str]) -> _Series:
    if not scan.series:
        if scan.n_checked == 0:
            raise VolumeError(folder, "the folder is empty (no files to read as a DICOM series)")
        if scan.non_image:
            kinds = ", ".join(f"{n} {m}" for m, n in sorted(scan.non_image.items()))
            raise VolumeError(
                folder, f"no DICOM image series found: only DICOM files without image data ({kinds})"
            )
        raise VolumeError(folder, f"no DICOM files found ({scan.n_checked} files checked)")
    ordered = sorted(scan.series.values(), key=lambda s: (-len(s.frames), str(s.files[0])))
    if series_uid is not None:
        chosen = scan.series.get(str(series_uid).strip())
        if chosen is None:
            available = "; ".join(_describe_series(s) for s in ordered)
            raise VolumeError(
                folder, f"no image series with SeriesInstanceUID {series_uid}; available: {available}"
            )
        if chosen.modality != "CT":
            raise VolumeError(
                folder,
                f"series {chosen.uid} has modality {chosen.modality or '(none)'}, not CT; only CT series can "
                "be loaded (HU are needed for the skin and bone thresholds)",
            )
        return chosen
    ct = [s for s in ordered if s.modality == "CT"]
    if not ct:
        found = "; ".join(_describe_series(s) for s in ordered)
        modalities = "/".join(sorted({s.modality or "(none)" for s in ordered}))
        raise VolumeError(
            folder,
            f"no CT series: the image series here have modality {modalities}, not CT ({found}); "
            "`series_uid` cannot override the modality, as only CT gives the HU the thresholds need",
        )
    chosen = ct[0]
    ties = [s for s in ct[1:] if len(s.frames) == len(chosen.frames)]
    if ties:
        notes.append(
            f"{len(ties) + 1} CT series have {len(chosen.frames)} slices each; loaded {chosen.uid} (first by "
            f"file name); choose another by its UID (`series_uid`): " + "; ".join(_describe_series(s) for s in ties)
        )
    return chosen


# ----------------------------------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------------------------------
@dataclass
class _Plan:
    """How to fill each output slice from the sorted source frames."""

    frames: list[_Frame]  # unique, sorted along the normal
    positions_mm: np.ndarray  # (S,) along the normal
    origin: np.ndarray
    direction: np.ndarray
    spacing: np.ndarray  # (i, j, k) mm
    sources: list[list[tuple[int, float]]]  # per output slice: (source index, weight)
    shifts_px: np.ndarray | None  # (S, 2) in-plane shift (rows, cols) to apply to each source, or None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def interpolating(self) -> bool:
        return self.shifts_px is not None or any(len(src) != 1 for src in self.sources)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _check_consistent(frames: list[_Frame]) -> None:
    ref = frames[0]
    for f in frames[1:]:
        if (f.rows, f.cols) != (ref.rows, ref.cols):
            raise VolumeError(
                f.path,
                f"mixed series: {f.label} has {f.rows}x{f.cols} pixels (rows x columns) but {ref.label} has "
                f"{ref.rows}x{ref.cols}; split the series or pick one by its UID (`series_uid`)",
            )
        if not np.allclose(f.pixel_spacing, ref.pixel_spacing, rtol=1e-4, atol=1e-6):
            raise VolumeError(
                f.path,
                f"mixed series: {f.label} has PixelSpacing {f.pixel_spacing.tolist()} mm but {ref.label} has "
                f"{ref.pixel_spacing.tolist()} mm",
            )
        if not np.allclose(f.orientation, ref.orientation, atol=_ORIENTATION_ATOL):
            raise VolumeError(
                f.path,
                f"mixed series: {f.label} has ImageOrientationPatient {np.round(f.orientation, 6).tolist()} "
                f"but {ref.label} has {np.round(ref.orientation, 6).tolist()} (different slice planes, e.g. "
                "a localizer or a reformat mixed in)",
            )


def _orientation_frame(frame: _Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    row, col = frame.orientation[:3], frame.orientation[3:]
    nr, nc = np.linalg.norm(row), np.linalg.norm(col)
    if abs(nr - 1) > 1e-2 or abs(nc - 1) > 1e-2 or abs(np.dot(row, col)) > 1e-2:
        raise VolumeError(
            frame.path,
            f"ImageOrientationPatient {frame.orientation.tolist()} is not two orthogonal unit vectors",
        )
    row = _unit(row)
    col = _unit(col - np.dot(col, row) * row)
    return row, col, np.cross(row, col)


def _plan_geometry(folder: Path, frames: list[_Frame], notes: list[str], decode_values: Any) -> _Plan:
    """Sort, deduplicate and check the frames of one series; decide the output grid."""
    row, col, normal = _orientation_frame(frames[0])
    d = np.array([f.position @ normal for f in frames])
    order = sorted(range(len(frames)), key=lambda n: (d[n], str(frames[n].path), frames[n].index or 0))
    frames = [frames[n] for n in order]
    d = d[order]

    # Duplicates: the same position along the normal. Tolerance: 1 % of the typical step (and at least 1 µm,
    # far above DS rounding of ~1e-11 mm), so DS rounding never splits a duplicate nor merges two slices.
    steps = np.diff(d)
    real_steps = steps[steps > 1e-3]
    typical = float(np.median(real_steps)) if real_steps.size else 0.0
    same_tol = max(1e-3, _IRREGULAR_FRACTION * typical)
    keep: list[int] = [0]
    merged: list[str] = []
    for n in range(1, len(frames)):
        if d[n] - d[keep[-1]] > same_tol:
            keep.append(n)
            continue
        a, b = frames[keep[-1]], frames[n]
        va, vb = decode_values(a), decode_values(b)
        if va.shape != vb.shape or not np.array_equal(va, vb, equal_nan=True):
            raise VolumeError(
                b.path,
                f"ambiguous duplicate slices: {a.label} and {b.label} are both at {d[n]:.3f} mm along the "
                "slice normal but their pixels differ (two acquisitions in one series?); remove one of them "
                "or load another series",
            )
        merged.append(f"{b.label} = {a.label}")
    if merged:
        notes.append(
            f"{len(merged)} slice(s) at the same position as another with identical pixels (different SOP "
            f"instances) were used once: " + ", ".join(merged[:5]) + (" ..." if len(merged) > 5 else "")
        )
    frames = [frames[n] for n in keep]
    d = d[keep]
    if len(frames) < 2:
        raise VolumeError(
            folder, f"the series has only {len(frames)} distinct slice position; a volume needs 2"
        )
    ref = frames[0]
    if ref.rows < 2 or ref.cols < 2:
        raise VolumeError(ref.path, f"images of {ref.rows}x{ref.cols} pixels are too small for a volume")

    steps = np.diff(d)
    median = float(np.median(steps))
    worst = int(np.argmax(steps))
    if steps[worst] > _GAP_FACTOR * median * (1 + 1e-6):
        a, b = frames[worst], frames[worst + 1]
        raise VolumeError(
            folder,
            f"gap in the series: {a.label} (at {d[worst]:.3f} mm) and {b.label} (at {d[worst + 1]:.3f} mm "
            f"along the slice normal) are {steps[worst]:.3f} mm apart, more than {_GAP_FACTOR:g}x the median "
            f"step of {median:.3f} mm; slices are missing",
        )

    # Regular when every step is within 1 % of the median and no position drifts more than 1 % of a step off
    # the uniform grid through the end slices (small step errors could otherwise add up). The uniform step is
    # the end-to-end mean, which equals the median for a regular series and does not drift.
    span = float(d[-1] - d[0])
    mean_step = span / (len(d) - 1)
    drift = np.abs(d - (d[0] + mean_step * np.arange(len(d))))
    regular = bool(
        np.all(np.abs(steps - median) <= _IRREGULAR_FRACTION * median)
        and np.all(drift <= _IRREGULAR_FRACTION * mean_step)
    )
    meta: dict[str, Any] = {
        "slice_steps_mm": {"min": float(steps.min()), "median": median, "max": float(steps.max())},
        "resampled": None,
        "tilt_correction": None,
    }
    if regular:
        n_out, step_out = len(d), mean_step
        sources = [[(k, 1.0)] for k in range(n_out)]
    else:
        n_out = int(round(span / median)) + 1
        step_out = span / (n_out - 1)
        targets = d[0] + step_out * np.arange(n_out)
        sources = []
        for z in targets:
            b = int(np.clip(np.searchsorted(d, z, side="left"), 1, len(d) - 1))
            a = b - 1
            w = float((z - d[a]) / (d[b] - d[a]))
            if w <= 1e-9:
                sources.append([(a, 1.0)])
            elif w >= 1 - 1e-9:
                sources.append([(b, 1.0)])
            else:
                sources.append([(a, 1.0 - w), (b, w)])
        odd = int(np.argmax(np.abs(steps - median)))
        notes.append(
            f"irregular slice steps ({steps.min():.4f} to {steps.max():.4f} mm, median {median:.4f} mm; the "
            f"most irregular between {frames[odd].label} and {frames[odd + 1].label}): resampled {len(d)} "
            f"slices to {n_out} at a uniform {step_out:.4f} mm by linear interpolation along the slice normal"
        )
        meta["resampled"] = {
            "method": "linear along the slice normal",
            "n_source_slices": len(d),
            "n_slices": n_out,
            "step_mm": step_out,
            "source_positions_mm": [round(float(v), 6) for v in d],
        }

    # Gantry tilt: the positions step off the normal. Offsets in the slice plane, relative to the first slice.
    positions = np.array([f.position for f in frames])
    offsets = (positions - positions[0]) - np.outer(d - d[0], normal)
    inplane = np.stack([offsets @ row, offsets @ col], axis=1)  # mm along i, along j
    angles = np.degrees(np.arctan2(np.linalg.norm(inplane[1:], axis=1), d[1:] - d[0]))
    tilt = float(angles.max())
    origin = positions[0].copy()
    shifts_px = None
    if tilt > _TILT_LIMIT_DEG:
        centre = (inplane.min(0) + inplane.max(0)) / 2  # centre the output grid so both ends lose the same
        origin = origin + centre[0] * row + centre[1] * col
        rel = inplane - centre
        pixel_i, pixel_j = frames[0].pixel_spacing[1], frames[0].pixel_spacing[0]
        # Output pixel (j, i) of slice s lies at source pixel (j - rel_j/dj, i - rel_i/di);
        # ndimage.shift(a, t) returns out[x] = a[x - t], so the shift is +rel in pixels.
        shifts_px = np.stack([rel[:, 1] / pixel_j, rel[:, 0] / pixel_i], axis=1)
        lost = float(np.abs(rel).max())
        notes.append(
            f"gantry tilt: slice positions step {tilt:.2f} degrees off the slice normal; each slice was "
            f"shifted in its plane (up to {lost:.1f} mm, linear interpolation) onto an orthogonal grid; "
            "pixels shifted in from outside the scanned field were set to air (the volume minimum)"
        )
        meta["tilt_correction"] = {
            "tilt_deg": tilt,
            "max_shift_mm": lost,
            "method": "in-plane shift per slice, linear interpolation (scipy.ndimage.shift)",
        }
    meta["slice_step_mm"] = step_out
    spacing = np.array([frames[0].pixel_spacing[1], frames[0].pixel_spacing[0], step_out], dtype=float)
    direction = np.column_stack([row, col, normal])
    return _Plan(frames, d, origin, direction, spacing, sources, shifts_px, meta)


# ----------------------------------------------------------------------------------------------------
# pixels
# ----------------------------------------------------------------------------------------------------
class _PixelReader:
    """Decodes frames one at a time (keeping the last file open, for multi-frame files)."""

    def __init__(self, notes_by_file: dict[Path, list[str]]):
        self._path: Path | None = None
        self._ds: Dataset | None = None
        self._checked: set[str] = set()
        self.notes_by_file = notes_by_file

    def _check_decoder(self, frame: _Frame) -> None:
        ts = frame.transfer_syntax
        if ts in self._checked:
            return
        if not ts.is_transfer_syntax:
            raise VolumeError(frame.path, f"unknown transfer syntax {ts}")
        if ts.is_encapsulated:
            try:
                decoder = get_decoder(ts)
            except NotImplementedError as exc:
                raise VolumeError(
                    frame.path,
                    f"transfer syntax {ts.name} ({ts}) cannot be decoded: pydicom has no decoder for it",
                ) from exc
            if not decoder.is_available:
                raise MissingExtraError(
                    frame.path, f"transfer syntax {ts.name} needs an image decoder: {_COMPRESSED_HINT}"
                )
        self._checked.add(ts)

    def _dataset(self, frame: _Frame) -> Dataset:
        if self._path == frame.path and self._ds is not None:
            return self._ds
        self._path, self._ds = None, None
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                ds = pydicom.dcmread(frame.path, force=False)
        except OSError as exc:
            raise VolumeError(frame.path, f"cannot read file: {exc.strerror or exc}") from exc
        except Exception as exc:  # noqa: BLE001 - pydicom raises many types on damaged files
            raise VolumeError(frame.path, f"truncated or corrupt DICOM file: {_first_line(exc)}") from exc
        self._note(frame.path, caught)
        if "PixelData" not in ds:
            raise VolumeError(frame.path, "truncated or corrupt DICOM file: it ends before the pixel data")
        if frame.index is not None:  # keep a multi-frame file open for its next frames
            self._path, self._ds = frame.path, ds
        return ds

    def _note(self, path: Path, caught: list[warnings.WarningMessage]) -> None:
        if caught:
            self.notes_by_file.setdefault(path, []).extend(str(w.message).splitlines()[0] for w in caught)

    def raw(self, frame: _Frame) -> np.ndarray:
        """Stored values of `frame`, shape (rows, cols)."""
        self._check_decoder(frame)
        ds = self._dataset(frame)
        if not frame.transfer_syntax.is_encapsulated:
            # Native pixel data must be exactly Rows x Columns x frames samples (plus one pad byte): with more,
            # pydicom only warns and reads the image sheared (Columns edited, say).
            n = int(ds.get("NumberOfFrames", 1) or 1)
            bits = int(ds.get("BitsAllocated", 16) or 16)
            expected = frame.rows * frame.cols * n * bits // 8
            got = len(ds.PixelData)
            if got < expected:
                raise VolumeError(frame.path, f"truncated or corrupt DICOM file: the pixel data has {got} of the "
                                              f"{expected} bytes Rows {frame.rows} x Columns {frame.cols} need")
            if got > expected + 1:
                raise VolumeError(frame.path, f"Rows {frame.rows} x Columns {frame.cols} x {n} frame(s) at "
                                              f"{bits} bits need {expected} bytes of pixel data, the file has "
                                              f"{got}: Rows, Columns or BitsAllocated disagree with the data")
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                if frame.index is None:
                    arr = ds.pixel_array
                else:
                    arr = _frame_pixel_array(ds, index=frame.index)
        except RuntimeError as exc:
            text = str(exc)
            if "missing dependencies" in text or "plugin" in text:
                raise MissingExtraError(
                    frame.path,
                    f"transfer syntax {frame.transfer_syntax.name} needs an image decoder: "
                    + _COMPRESSED_HINT,
                ) from exc
            raise VolumeError(frame.path, f"truncated or corrupt DICOM file: {_first_line(exc)}") from exc
        except Exception as exc:  # noqa: BLE001 - decoders raise many types on damaged data
            raise VolumeError(frame.path, f"truncated or corrupt DICOM file: {_first_line(exc)}") from exc
        self._note(frame.path, caught)
        if arr.shape != (frame.rows, frame.cols):
            raise VolumeError(
                frame.path,
                f"pixel data decodes to shape {arr.shape}, expected ({frame.rows}, {frame.cols}) "
                "(one sample per pixel)",
            )
        return arr

    def values(self, frame: _Frame) -> np.ndarray:
        """Rescaled values as float64, padding as NaN (for comparisons and interpolation)."""
        raw = self.raw(frame)
        out = raw.astype(np.float64) * frame.slope + frame.intercept
        if frame.padding is not None:
            out[(raw >= frame.padding[0]) & (raw <= frame.padding[1])] = np.nan
        return out


def _fill(
    plan: _Plan, reader: _PixelReader, progress: Progress | None, notes: list[str]
) -> tuple[np.ndarray, dict]:
    """Preallocate the output once and fill it slice by slice."""
    frames = plan.frames
    n_out = len(plan.sources)
    shape = (n_out, frames[0].rows, frames[0].cols)
    integral = all(f.slope == 1.0 and float(f.intercept).is_integer() for f in frames)
    interpolating = plan.interpolating
    dtype = np.int16 if integral and not interpolating else np.float32
    check_memory(frames[0].path.parent, shape, np.dtype(dtype).itemsize, "the series")
    out = np.empty(shape, dtype=dtype)
    pad_mask: np.ndarray | None = None  # only without interpolation; with it, padding travels as NaN
    every = max(1, n_out // 40)
    cache: dict[int, np.ndarray] = {}
    shift = None
    if plan.shifts_px is not None:
        from scipy import ndimage

        shift = ndimage.shift

    for k, sources in enumerate(plan.sources):
        if not interpolating:
            ((s, _),) = sources
            frame = frames[s]
            raw = reader.raw(frame)
            if frame.padding is not None:
                pad = (raw >= frame.padding[0]) & (raw <= frame.padding[1])
                if pad.any():
                    if pad_mask is None:
                        pad_mask = np.zeros(shape, dtype=bool)
                    pad_mask[k] = pad
            if out.dtype == np.int16:
                vals = raw.astype(np.int32)
                vals += int(frame.intercept)
                if vals.min() < -32768 or vals.max() > 32767:
                    notes.append(
                        f"values exceed the int16 range at {frame.label}: the volume is stored as float32"
                    )
                    out = out.astype(np.float32)  # once: int16 + float32 copy, still under 2x the final array
                out[k] = vals
            else:
                out[k] = raw.astype(np.float64) * frame.slope + frame.intercept
        else:
            for old in [s for s in cache if s < sources[0][0]]:
                del cache[old]
            acc = np.zeros(shape[1:], dtype=np.float64)
            for s, w in sources:
                if s not in cache:
                    vals = reader.values(frames[s])
                    if shift is not None and np.any(np.abs(plan.shifts_px[s]) > 1e-6):
                        vals = shift(vals, plan.shifts_px[s], order=1, mode="constant", cval=np.nan)
                    cache[s] = vals
                acc += w * cache[s]
            out[k] = acc
        if progress is not None and ((k + 1) % every == 0 or k + 1 == n_out):
            progress(
                _PROGRESS_SCAN + (1 - _PROGRESS_SCAN) * (k + 1) / n_out, f"reading slice {k + 1}/{n_out}"
            )

    padding_meta: dict[str, Any] | None = None
    if pad_mask is not None or interpolating:
        # Voxels without data (padding, or shifted in from outside the field by the tilt correction) become
        # air: the minimum valid value of the volume.
        def missing(k: int) -> np.ndarray:
            return pad_mask[k] if pad_mask is not None else np.isnan(out[k])

        air = None
        for k in range(n_out):
            valid = out[k][~missing(k)]
            if valid.size:
                air = valid.min() if air is None else min(air, valid.min())
        if air is None:
            raise VolumeError(frames[0].path, "no pixel of the series holds data (all PixelPaddingValue)")
        n_filled = 0
        for k in range(n_out):
            bad = missing(k)
            if bad.any():
                out[k][bad] = air
                n_filled += int(bad.sum())
        paddings = sorted({f.padding for f in frames if f.padding is not None})
        if n_filled:
            padding_meta = {
                "pixel_padding_ranges": [list(p) for p in paddings],
                "n_voxels_filled": n_filled,
                "fill_value": float(air),
            }
            why = []
            if paddings:
                why.append(
                    "PixelPaddingValue " + ", ".join(str(a) if a == b else f"{a}..{b}" for a, b in paddings)
                )
            if plan.shifts_px is not None:
                why.append("outside the scanned field after the tilt correction")
            notes.append(
                f"{n_filled} voxels without data ({'; '.join(why)}) set to the minimum valid value "
                f"{float(air):g} (air)"
            )
    return out, {"pixel_padding": padding_meta}


# ----------------------------------------------------------------------------------------------------
# public reader
# ----------------------------------------------------------------------------------------------------
def _summary(values: list[float]) -> float | dict[str, float]:
    lo, hi = min(values), max(values)
    return lo if lo == hi else {"min": lo, "max": hi}


def read_dicom_series(
    folder: str | Path, *, series_uid: str | None = None, progress: Progress | None = None
) -> Volume:
    """Read the CT series in `folder` (searched recursively) into a :class:`Volume` in LPS mm.

    Headers are read first (without pixels); files that are not DICOM are skipped and counted, DICOMDIR
    files and DICOM files without images are ignored. Slices are grouped by SeriesInstanceUID; by default the
    CT series with the most slices is loaded and the others are listed in ``meta["other_series"]``.

    Geometry: the slice normal is ``cross(row direction, column direction)`` of ImageOrientationPatient;
    slices are sorted by ImagePositionPatient projected on it, so any file order and positions decreasing
    along the normal are fine; ``direction`` has the columns (row direction, column direction, normal),
    right-handed, and ``k`` increases along the normal. The k spacing comes from the positions, never from
    SliceThickness.

    - Duplicates: copies of one SOP instance are used once (warning). Different instances at the same position
      are used once if their pixels are identical (warning), otherwise refused as ambiguous.
    - Steps: if a step differs from the median step by more than 1 %, or a position lies more than 1 % of a
      step off the uniform grid, the series is resampled to a uniform step by linear interpolation along the
      normal (warning, ``meta["resampled"]``). A step longer than 2x the median is a gap and refused.
    - Gantry tilt (positions stepping more than 0.1 degrees off the normal) is **corrected**: each slice is
      shifted in its plane by linear interpolation (``scipy.ndimage.shift``) onto an orthogonal grid whose
      third axis is the normal, centred between the extreme slice offsets; pixels shifted in from outside the
      scanned field become air (the volume minimum). The angle is reported in ``meta["warnings"]`` and
      ``meta["tilt_correction"]``.
    - Enhanced multi-frame CT is read from its functional groups (per-frame or shared plane position,
      orientation, pixel measures and rescale). Other multi-frame images are refused.
    - Values: RescaleSlope/RescaleIntercept are applied per slice. The array is int16 when every slope is 1,
      every intercept an integer, no interpolation was needed and the values fit; float32 otherwise. Stored
      values in the PixelPaddingValue (..PixelPaddingRangeLimit) range become the minimum valid value (air).

    Parameters
    ----------
    folder : str or Path
        Folder holding the series (subfolders are searched too).
    series_uid : str, optional
        SeriesInstanceUID to load instead of the largest CT series. It must be a CT series.
    progress : callable, optional
        Called as ``progress(fraction, message)`` while headers and slices are read.

    Returns
    -------
    Volume
        ``hu[k, j, i]``; ``is_hu`` is true when the slices carry rescale information. ``meta`` holds source,
        format ("dicom"), series_uid, study_uid, modality, series_description, patient_position, manufacturer,
        transfer_syntax, n_files, n_slices, warnings, other_series, rescale, slice_steps_mm, resampled,
        tilt_correction and pixel_padding.

    Raises
    ------
    VolumeError
        Naming the folder or file and the problem: no DICOM files, no CT series, unknown `series_uid`, a mixed
        series, missing geometry, a gap, ambiguous duplicates, a truncated or corrupt file.
    MissingExtraError
        A compressed transfer syntax whose decoder (pylibjpeg, python-gdcm) is not installed.
    """
    folder = Path(folder)
    if not folder.exists():
        raise VolumeError(folder, "no such folder")
    if not folder.is_dir():
        raise VolumeError(folder, "not a folder (pass the folder that holds the DICOM series)")
    notes: list[str] = []
    scan = _scan_folder(folder, progress)
    if not scan.series and scan.corrupt:
        _, path, problem = scan.corrupt[0]
        raise VolumeError(path, f"truncated or corrupt DICOM file: {problem}")
    series = _choose_series(folder, scan, series_uid, notes)
    for uid, path, problem in scan.corrupt:
        if uid == series.uid:
            raise VolumeError(path, f"truncated or corrupt DICOM file: {problem}")
    unknown = [(path, problem) for uid, path, problem in scan.corrupt if uid is None]
    for uid, path, problem in scan.corrupt:
        if uid is not None:
            notes.append(f"skipped truncated or corrupt file {path.relative_to(folder).as_posix()} ({problem})")
    if scan.non_dicom:
        shown = ", ".join(scan.non_dicom[:3]) + (" ..." if len(scan.non_dicom) > 3 else "")
        notes.append(f"skipped {len(scan.non_dicom)} non-DICOM file(s) of {scan.n_checked} checked: {shown}")
    for what, items in (("entries that are not regular files (pipes, sockets, devices)", scan.not_regular),
                        ("entries that cannot be read", scan.unreadable)):  # fmt: skip
        if items:
            notes.append(f"skipped {len(items)} {what}: {', '.join(items[:3])}" + (" ..." if len(items) > 3 else ""))
    if scan.non_image:
        kinds = ", ".join(f"{n} {m}" for m, n in sorted(scan.non_image.items()))
        notes.append(f"ignored DICOM files without image data ({kinds})")

    frames = series.frames
    localizers = [f for f in frames if f.localizer]
    if localizers and len(localizers) < len(frames):
        notes.append(f"skipped {len(localizers)} localizer image(s) in the series: {localizers[0].label} ...")
        frames = [f for f in frames if not f.localizer]
    # Copies of the same SOP instance (the same file twice): keep the first by path.
    seen: dict[tuple[str, int | None], _Frame] = {}
    copies = []
    for f in frames:
        key = (f.sop_uid, f.index)
        if key in seen:
            copies.append(f"{f.label} = {seen[key].label}")
        else:
            seen[key] = f
    if copies:
        notes.append(
            f"{len(copies)} duplicate file(s) of the same SOP instance skipped: "
            + ", ".join(copies[:5])
            + (" ..." if len(copies) > 5 else "")
        )
        frames = list(seen.values())
    for f in frames:
        if f.problem:
            geometry = f.problem.startswith(("ImagePositionPatient", "ImageOrientationPatient"))
            raise VolumeError(
                f.path, f"{f.problem}: cannot place the slice in patient space" if geometry else f.problem
            )
    _check_consistent(frames)

    pydicom_notes: dict[Path, list[str]] = {}
    reader = _PixelReader(pydicom_notes)
    plan = _plan_geometry(folder, frames, notes, reader.values)
    steps = plan.meta["slice_steps_mm"]
    if unknown and steps["max"] > 1.5 * steps["median"]:
        # A slice of the chosen series is missing, and a file whose header cannot be read is there: it is
        # probably the missing slice, so the series itself is damaged (3D Slicer's import refuses it too).
        path, problem = unknown[0]
        raise VolumeError(path, f"truncated or corrupt DICOM file: {problem} (the series misses a slice where "
                                "this file may belong)")  # fmt: skip
    for path, problem in unknown:  # not needed by the chosen series: reported, as 3D Slicer's DICOM import does
        notes.append(f"skipped unreadable file {path.relative_to(folder).as_posix()} ({problem}); the chosen "
                     "series has no gap it could fill (an end slice it might be is not known)")  # fmt: skip
    hu, pixel_meta = _fill(plan, reader, progress, notes)

    used_files = {f.path for f in plan.frames}
    for path in sorted((set(scan.pydicom_warnings) | set(pydicom_notes)) & used_files):
        for msg in dict.fromkeys(scan.pydicom_warnings.get(path, []) + pydicom_notes.get(path, [])):
            notes.append(f"pydicom: {msg} ({path.relative_to(folder).as_posix()})")
    notes = list(dict.fromkeys(notes))
    if len(notes) > 50:
        notes = notes[:50] + [f"... and {len(notes) - 50} more warnings"]

    has_rescale = all(f.has_rescale for f in plan.frames)
    if not has_rescale:
        notes.append(
            "no RescaleSlope/RescaleIntercept in some slices: values are stored units, not calibrated HU"
        )
    header = series.header
    used = plan.frames
    syntaxes = sorted({f.transfer_syntax.name for f in used})
    meta: dict[str, Any] = {
        "source": str(folder),
        "format": "dicom",
        "series_uid": series.uid,
        "study_uid": _text(header, "StudyInstanceUID") or None,
        "frame_of_reference_uid": _text(header, "FrameOfReferenceUID") or None,
        "modality": series.modality,
        "series_description": series.description,
        "patient_position": _text(header, "PatientPosition") or None,
        "manufacturer": _text(header, "Manufacturer") or None,
        "transfer_syntax": syntaxes[0] if len(syntaxes) == 1 else syntaxes,
        "n_files": len({f.path for f in used}),
        "n_slices": hu.shape[0],
        "other_series": [s.summary() for s in scan.series.values() if s is not series],
        "rescale": {
            "present": has_rescale,
            "slope": _summary([f.slope for f in used]),
            "intercept": _summary([f.intercept for f in used]),
            "per_slice": len({(f.slope, f.intercept) for f in used}) > 1,
        },
        **plan.meta,
        **pixel_meta,
        "warnings": notes,
    }
    return Volume(
        hu,
        plan.spacing,
        plan.origin,
        plan.direction,
        is_hu=series.modality == "CT" and has_rescale,
        meta=meta,
    )


# ----------------------------------------------------------------------------------------------------
# writer
# ----------------------------------------------------------------------------------------------------
def _ds(value: float) -> str:
    """A DS string (at most 16 characters) for `value`."""
    return format_number_as_ds(float(value))


def _quantization(hu: np.ndarray) -> tuple[float, float]:
    """RescaleSlope and RescaleIntercept so that every value fits a signed 16-bit sample."""
    if np.issubdtype(hu.dtype, np.floating) and not np.all(np.isfinite(hu)):
        raise ValueError("`volume.hu` must be finite to be written as DICOM, got NaN or infinite samples")
    lo, hi = float(hu.min()), float(hu.max())
    exact_ints = np.issubdtype(hu.dtype, np.integer) or bool(np.all(hu == np.rint(hu)))
    if exact_ints and lo >= -32768 and hi <= 32767:
        return 1.0, 0.0
    if hi == lo:
        return 1.0, float(_ds(lo))
    slope = float(_ds((hi - lo) / 65000.0))  # a little headroom for the DS rounding of slope and intercept
    intercept = float(_ds((hi + lo) / 2.0))
    return slope, intercept


def write_dicom_series(
    volume: Volume,
    folder: str | Path,
    *,
    series_uid: str | None = None,
    patient_name: str = "Phantom",
    modality: str = "CT",
) -> list[Path]:
    """Write `volume` as a single-frame DICOM series (Explicit VR Little Endian, signed 16-bit samples).

    One file per k slice, ``IM00001.dcm`` upwards. ImagePositionPatient is the LPS position of voxel
    (0, 0, k), ImageOrientationPatient the directions of the i axis (along a row) and the j axis (down a
    column), PixelSpacing ``[spacing_j, spacing_i]`` (row spacing first) and SliceThickness the k spacing.
    Integer samples that fit int16 are written exactly (slope 1, intercept 0); other volumes are quantised to
    16 bits over their range (step ``(max - min) / 65000``), so a float volume is written to within half that
    step.
    Each file is written to a temporary name and renamed, so a reader never sees half a file.

    Parameters
    ----------
    volume : Volume
        The volume; any orthonormal direction (if k runs against the slice normal, the positions decrease
        along it, which readers handle by sorting).
    folder : str or Path
        A new or empty folder (created if missing).
    series_uid : str, optional
        SeriesInstanceUID to use; a new UID by default.
    patient_name : str
        PatientName of every file.
    modality : {"CT", "MR"}
        Modality and SOP class (MR is meant for tests).

    Returns
    -------
    list of Path
        The files written, in k order.

    Raises
    ------
    VolumeError
        If `folder` exists and is not an empty folder.
    ValueError
        For a bad `modality`, `series_uid`, or non-finite samples.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"`volume` must be a Volume, got {type(volume).__name__}")
    sop_classes = {"CT": CTImageStorage, "MR": MRImageStorage}
    modality = str(modality).upper()
    if modality not in sop_classes:
        raise ValueError(f"`modality` must be 'CT' or 'MR', got {modality!r}")
    if series_uid is not None and not UID(series_uid).is_valid:
        raise ValueError(
            f"`series_uid` must be a valid DICOM UID (digits and dots, <= 64 chars), got {series_uid!r}"
        )
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise VolumeError(
            folder, "the output folder must be new or empty, so the series does not mix with others"
        )
    folder.mkdir(parents=True, exist_ok=True)

    slope, intercept = _quantization(volume.hu)
    series_uid = series_uid or generate_uid()
    study_uid, frame_uid = generate_uid(), generate_uid()
    now = datetime.now()
    row_dir, col_dir, k_dir = volume.direction[:, 0], volume.direction[:, 1], volume.direction[:, 2]
    n_k, n_j, n_i = volume.hu.shape
    orientation = [_ds(v) for v in (*row_dir, *col_dir)]
    pixel_spacing = [_ds(volume.spacing[1]), _ds(volume.spacing[0])]
    written: list[Path] = []
    for k in range(n_k):
        sop_uid = generate_uid()
        file_meta = FileMetaDataset()
        file_meta.MediaStorageSOPClassUID = sop_classes[modality]
        file_meta.MediaStorageSOPInstanceUID = sop_uid
        file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
        file_meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
        path = folder / f"IM{k + 1:05d}.dcm"
        ds = FileDataset(str(path), {}, file_meta=file_meta, preamble=b"\0" * 128)
        ds.SpecificCharacterSet = "ISO_IR 192"
        ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
        ds.SOPClassUID = sop_classes[modality]
        ds.SOPInstanceUID = sop_uid
        ds.StudyDate = ds.ContentDate = now.strftime("%Y%m%d")
        ds.StudyTime = ds.ContentTime = now.strftime("%H%M%S")
        ds.AccessionNumber = ""
        ds.Modality = modality
        ds.Manufacturer = "facerecon"
        ds.ReferringPhysicianName = ""
        ds.SeriesDescription = "facerecon export"
        ds.PatientName = patient_name
        ds.PatientID = ""
        ds.PatientBirthDate = ""
        ds.PatientSex = ""
        ds.SliceThickness = _ds(volume.spacing[2])
        ds.PatientPosition = str(volume.meta.get("patient_position") or "")
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.StudyID = "1"
        ds.SeriesNumber = 1
        ds.InstanceNumber = k + 1
        ds.ImagePositionPatient = [_ds(v) for v in volume.origin + k * volume.spacing[2] * k_dir]
        ds.ImageOrientationPatient = orientation
        ds.FrameOfReferenceUID = frame_uid
        ds.PositionReferenceIndicator = ""
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.Rows = n_j
        ds.Columns = n_i
        ds.PixelSpacing = pixel_spacing
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 1
        ds.RescaleIntercept = _ds(intercept)
        ds.RescaleSlope = _ds(slope)
        ds.RescaleType = "HU" if volume.is_hu else "US"
        values = volume.hu[k]
        if slope == 1.0 and intercept == 0.0:
            stored = values.astype("<i2")
        else:
            stored = np.clip(np.rint((values.astype(np.float64) - intercept) / slope), -32768, 32767).astype(
                "<i2"
            )
        ds.PixelData = stored.tobytes()
        tmp = folder / f".{path.name}.tmp"
        try:
            ds.save_as(tmp, enforce_file_format=True)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        written.append(path)
    return written
