"""The :class:`Volume` data model: a CT as HU samples on a grid placed in patient LPS millimetres."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: The voxel sizes accepted from a file (mm): clinical and micro-CT voxels lie between 0.005 mm and a few mm;
#: anything outside is a damaged header (0, negative, 1e-30 and 1e30 have all been seen to end deep in the
#: extraction, or to be read as 1 mm).
MIN_PIXEL_MM, MAX_PIXEL_MM = 0.001, 100.0


@dataclass(frozen=True, eq=False)
class Volume:
    """A scalar volume on a regular grid in patient space.

    Parameters
    ----------
    hu : (K, J, I) ndarray
        Samples, indexed ``hu[k, j, i]`` (slice, row, column); C-contiguous, so the fastest axis ``i`` is VTK's x.
        Hounsfield units when ``is_hu`` is true, scanner units otherwise.
    spacing : (3,) ndarray
        Voxel size in mm along i, j, k.
    origin : (3,) ndarray
        LPS position in mm of the centre of voxel (0, 0, 0).
    direction : (3, 3) ndarray
        Orthonormal; column c is the unit LPS direction of index axis c (i, j, k).
    is_hu : bool
        Whether the values are calibrated Hounsfield units.
    meta : dict
        Provenance: ``source`` (path), ``format``, ``warnings`` (list of str) and format-specific entries
        (series UID, modality, ...). Recorded into every output file.
    """

    hu: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    is_hu: bool = True
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        hu = np.asarray(self.hu)
        if hu.ndim != 3:
            raise ValueError(f"`hu` must be a 3-D array (K, J, I), got shape {hu.shape}")
        if min(hu.shape) < 2:
            raise ValueError(f"`hu` needs at least 2 samples along every axis, got shape {hu.shape}")
        spacing = np.asarray(self.spacing, dtype=float).reshape(-1)
        if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
            raise ValueError(f"`spacing` must be 3 positive finite mm values (i, j, k), got {self.spacing!r}")
        origin = np.asarray(self.origin, dtype=float).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"`origin` must be 3 finite mm values, got {self.origin!r}")
        direction = np.asarray(self.direction, dtype=float)
        if direction.shape != (3, 3) or not np.allclose(direction.T @ direction, np.eye(3), atol=1e-4):
            raise ValueError(f"`direction` must be an orthonormal 3x3 matrix, got {direction.tolist()!r}")
        object.__setattr__(self, "hu", np.ascontiguousarray(hu))
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "direction", direction)
        object.__setattr__(self, "meta", dict(self.meta))
        self.meta.setdefault("warnings", [])

    # -- geometry ---------------------------------------------------------------------------------------------
    @property
    def shape_ijk(self) -> tuple[int, int, int]:
        """Number of samples along i, j, k (the reverse of ``hu.shape``)."""
        k, j, i = self.hu.shape
        return (i, j, k)

    @property
    def ijk_to_lps(self) -> np.ndarray:
        """(4, 4) affine from continuous voxel indices (i, j, k, 1) to LPS mm."""
        m = np.eye(4)
        m[:3, :3] = self.direction * self.spacing[None, :]
        m[:3, 3] = self.origin
        return m

    @property
    def lps_to_ijk(self) -> np.ndarray:
        """(4, 4) inverse of :attr:`ijk_to_lps`."""
        return np.linalg.inv(self.ijk_to_lps)

    def index_to_lps(self, ijk: np.ndarray) -> np.ndarray:
        """Map (N, 3) continuous indices (i, j, k) to (N, 3) LPS mm."""
        ijk = np.asarray(ijk, dtype=float)
        return ijk @ (self.direction * self.spacing[None, :]).T + self.origin

    def lps_to_index(self, points_lps: np.ndarray) -> np.ndarray:
        """Map (N, 3) LPS mm to (N, 3) continuous indices (i, j, k)."""
        points_lps = np.asarray(points_lps, dtype=float)
        return ((points_lps - self.origin) @ self.direction) / self.spacing[None, :]

    def bounds_lps(self) -> np.ndarray:
        """(2, 3) min and max LPS corners of the voxel-centre grid."""
        n = np.array(self.shape_ijk) - 1
        corners = np.array([[a, b, c] for a in (0, n[0]) for b in (0, n[1]) for c in (0, n[2])], dtype=float)
        pts = self.index_to_lps(corners)
        return np.stack([pts.min(0), pts.max(0)])

    def with_values(self, hu: np.ndarray, **meta: Any) -> Volume:
        """A copy on the same grid with other samples (e.g. a shifted calibration)."""
        if hu.shape != self.hu.shape:
            raise ValueError(f"`hu` must keep shape {self.hu.shape}, got {hu.shape}")
        return dataclasses.replace(self, hu=hu, meta={**self.meta, **meta, "warnings": list(self.meta["warnings"])})

    def describe(self) -> dict[str, Any]:
        """JSON-ready summary of the grid (for provenance records)."""
        return {
            "shape_ijk": list(self.shape_ijk),
            "spacing_mm": self.spacing.round(6).tolist(),
            "origin_lps_mm": self.origin.round(6).tolist(),
            "direction": self.direction.round(8).tolist(),
            "ijk_to_lps": self.ijk_to_lps.round(8).tolist(),
            "dtype": str(self.hu.dtype),
            "values": "HU" if self.is_hu else "scanner units (not calibrated HU)",
            "frame": "LPS",
            "units": "mm",
        }


def available_memory_bytes() -> int | None:
    """The memory a new allocation can have without swapping (Linux MemAvailable), or None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import os

        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(path, shape: tuple[int, ...], itemsize: int, what: str = "the volume") -> None:
    """Refuse, in one line naming `path`, an array that cannot fit in memory (before allocating it: a damaged
    header asking for hundreds of GiB must not start swapping or be killed)."""
    from .errors import VolumeError

    need = int(np.prod(np.asarray(shape, dtype=np.float64)) * itemsize)
    have = available_memory_bytes()
    if have is not None and need > have:
        dims = " x ".join(str(int(n)) for n in shape)
        raise VolumeError(path, f"{what} would need {need / 2**30:.1f} GiB ({dims} samples) but only "
                                f"{have / 2**30:.1f} GiB of memory are available: a damaged header?")  # fmt: skip
