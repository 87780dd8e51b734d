"""One entry point for every CT input: a DICOM folder (or a file in it), MetaImage, NRRD, NIfTI."""

from __future__ import annotations

import stat
from pathlib import Path

import numpy as np

from .errors import VolumeError
from .model import MAX_PIXEL_MM, MIN_PIXEL_MM, Volume
from .progress import Progress

_SUFFIXES = {
    ".mha": "metaimage",
    ".mhd": "metaimage",
    ".nrrd": "nrrd",
    ".nhdr": "nrrd",
    ".nii": "nifti",
    ".nii.gz": "nifti",
}


def detect_format(path: str | Path) -> str:
    """Name the format of `path`: ``dicom``, ``metaimage``, ``nrrd`` or ``nifti``.

    Raises
    ------
    VolumeError
        If the path does not exist or its type is not recognised.
    """
    path = Path(path)
    if not path.exists():
        raise VolumeError(path, "no such file or folder")
    if path.is_dir():
        return "dicom"
    name = path.name.lower()
    for suffix, fmt in sorted(_SUFFIXES.items(), key=lambda kv: -len(kv[0])):
        if name.endswith(suffix):
            return fmt
    if name.endswith(".dcm") or _has_dicom_preamble(path):
        return "dicom"
    raise VolumeError(
        path,
        "not a recognised CT volume (expected a DICOM folder or file, .mha/.mhd, .nrrd/.nhdr, .nii/.nii.gz)",
    )


def _has_dicom_preamble(path: Path) -> bool:
    try:
        with path.open("rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def load_volume(path: str | Path, *, series_uid: str | None = None, progress: Progress | None = None) -> Volume:
    """Load a CT into a :class:`Volume` (samples ``hu[k, j, i]``, geometry in LPS mm).

    Parameters
    ----------
    path : str or Path
        A DICOM folder (searched recursively) or one file of the series, or a ``.mha``/``.mhd``,
        ``.nrrd``/``.nhdr`` or ``.nii``/``.nii.gz`` file. NIfTI's RAS axes are flipped to LPS here.
    series_uid : str, optional
        For DICOM: the SeriesInstanceUID to load; by default the largest CT series.
    progress : callable, optional
        Called as ``progress(fraction, message)`` during long reads.

    Raises
    ------
    VolumeError
        One line naming the file and the problem, for anything that is not a readable CT.
    """
    path = Path(path)
    if path.exists() and not path.is_dir() and not stat.S_ISREG(path.stat().st_mode):
        raise VolumeError(path, "not a regular file (a named pipe, socket or device would block the read)")
    fmt = detect_format(path)
    try:
        if fmt == "dicom":
            from .dicom import read_dicom_series

            folder = path if path.is_dir() else path.parent
            volume = read_dicom_series(folder, series_uid=series_uid, progress=progress)
        else:
            if series_uid is not None:
                raise VolumeError(path, "`series_uid` applies to DICOM folders only")
            from . import formats

            read = {"metaimage": formats.read_metaimage, "nrrd": formats.read_nrrd, "nifti": formats.read_nifti}[fmt]
            volume = read(path)
    except VolumeError:
        raise
    except ValueError as exc:  # the Volume model's own checks (spacing, direction, shape) on a damaged header
        raise VolumeError(path, str(exc).splitlines()[0]) from None
    spacing = volume.spacing
    if np.any((spacing < MIN_PIXEL_MM) | (spacing > MAX_PIXEL_MM)):
        raise VolumeError(path, f"voxel size {np.round(spacing, 6).tolist()} mm (i, j, k) is outside "
                                f"{MIN_PIXEL_MM:g}-{MAX_PIXEL_MM:g} mm: no CT has such voxels, the header is "
                                "damaged")  # fmt: skip
    return volume
