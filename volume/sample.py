"""Slices of a volume in the radiological planes, values at LPS points, and meshes cut by those planes.

Everything is in patient LPS millimetres. The three standard planes are shown as radiologists (and 3D Slicer,
ITK-SNAP) show them: patient left on the screen's right in axial and coronal views, anterior up in axial,
superior up in coronal and sagittal, anterior to the left in sagittal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .mesh import Mesh
from .model import Volume

L, P, S = np.eye(3)


@dataclass(frozen=True)
class Plane:
    """A radiological slice plane: normal to LPS axis `axis`; `right` and `down` are the LPS directions of the
    screen's +x and +y; `letters` the patient directions at the screen's left, right, top and bottom edges."""

    name: str
    axis: int
    right: np.ndarray
    down: np.ndarray
    letters: tuple[str, str, str, str]


PLANES = {
    "axial": Plane("axial", 2, L, P, ("R", "L", "A", "P")),
    "coronal": Plane("coronal", 1, L, -S, ("R", "L", "S", "I")),
    "sagittal": Plane("sagittal", 0, P, -S, ("A", "P", "S", "I")),
}


@dataclass(frozen=True)
class Slice:
    """An (H, W) image of a plane: pixel (row r, column c) is the LPS point ``origin + c * du + r * dv``."""

    values: np.ndarray
    origin: np.ndarray  # LPS mm of pixel (0, 0)'s centre
    du: np.ndarray  # LPS mm per column (along the plane's `right`)
    dv: np.ndarray  # LPS mm per row (along the plane's `down`)

    def lps(self, col: float, row: float) -> np.ndarray:
        return self.origin + col * self.du + row * self.dv

    def pixel(self, points_lps: np.ndarray) -> np.ndarray:
        """(N, 2) (column, row) of LPS points projected onto the plane."""
        p = np.atleast_2d(points_lps) - self.origin
        return np.stack([p @ self.du / (self.du @ self.du), p @ self.dv / (self.dv @ self.dv)], axis=1)


def _axis_permutation(volume: Volume) -> tuple[np.ndarray, np.ndarray] | None:
    """For a volume whose voxel axes run along the patient axes: which voxel axis (i, j, k) runs along each of
    L, P, S and with which sign; None for an oblique grid."""
    d = volume.direction
    idx = np.argmax(np.abs(d), axis=1)  # for each LPS row, the voxel axis along it
    if len(set(idx.tolist())) != 3 or np.any(np.abs(d[np.arange(3), idx]) < 1 - 1e-4):
        return None
    return idx, np.sign(d[np.arange(3), idx])


def reslice(volume: Volume, plane: Plane, position_mm: float) -> Slice:
    """The plane through LPS coordinate `position_mm` along the plane's axis, at the volume's own resolution.

    Axis-aligned grids (the usual CT) give a view of the array itself (nearest slice, no interpolation, no copy);
    an oblique grid is resampled (trilinear) on a grid of its finest spacing over its bounding box.
    """
    perm = _axis_permutation(volume)
    if perm is not None:
        idx, sign = perm
        n_axis = idx[plane.axis]  # the voxel axis along the plane's normal
        # The voxel index of the slice nearest to position_mm along the plane's normal.
        m = volume.ijk_to_lps
        ijk0 = volume.lps_to_index(np.where(np.arange(3) == plane.axis, position_mm, m[:3, 3])[None])[0]
        k = int(np.clip(np.rint(ijk0[n_axis]), 0, volume.shape_ijk[n_axis] - 1))
        # hu is [k, j, i]: voxel axis v is numpy axis 2 - v; the slice keeps the other two, in that order.
        img = np.take(volume.hu, k, axis=2 - n_axis)
        axes_voxel = [v for v in (2, 1, 0) if v != n_axis]  # the voxel axes of img's numpy axes 0 and 1
        r_lps, d_lps = int(np.argmax(np.abs(plane.right))), int(np.argmax(np.abs(plane.down)))
        col_voxel, row_voxel = idx[r_lps], idx[d_lps]
        if axes_voxel[0] != row_voxel:
            img = img.T
        # Voxel index grows along sign * LPS axis; flip where the screen direction is the other way.
        if sign[r_lps] * plane.right[r_lps] < 0:
            img = img[:, ::-1]
        if sign[d_lps] * plane.down[d_lps] < 0:
            img = img[::-1, :]
        n_col, n_row = volume.shape_ijk[col_voxel], volume.shape_ijk[row_voxel]
        first = np.zeros(3)
        first[n_axis] = k
        first[col_voxel] = 0 if sign[r_lps] * plane.right[r_lps] > 0 else n_col - 1
        first[row_voxel] = 0 if sign[d_lps] * plane.down[d_lps] > 0 else n_row - 1
        origin = volume.index_to_lps(first[None])[0]
        du = plane.right * volume.spacing[col_voxel]
        dv = plane.down * volume.spacing[row_voxel]
        return Slice(img, origin, du, dv)
    # Oblique grid: trilinear samples over the plane's extent of the volume's bounding box.
    step = float(volume.spacing.min())
    lo, hi = volume.bounds_lps()
    r_lps, d_lps = int(np.argmax(np.abs(plane.right))), int(np.argmax(np.abs(plane.down)))
    n_col = int(np.ceil((hi[r_lps] - lo[r_lps]) / step)) + 1
    n_row = int(np.ceil((hi[d_lps] - lo[d_lps]) / step)) + 1
    origin = np.zeros(3)
    origin[plane.axis] = position_mm
    origin[r_lps] = lo[r_lps] if plane.right[r_lps] > 0 else hi[r_lps]
    origin[d_lps] = lo[d_lps] if plane.down[d_lps] > 0 else hi[d_lps]
    du, dv = plane.right * step, plane.down * step
    rows, cols = np.mgrid[0:n_row, 0:n_col]
    pts = origin + cols.reshape(-1, 1) * du + rows.reshape(-1, 1) * dv
    vals = interpolated(volume, pts)
    return Slice(vals.reshape(n_row, n_col).astype(volume.hu.dtype, copy=False), origin, du, dv)


def interpolated(volume: Volume, points_lps: np.ndarray, *, beyond: str = "lowest") -> np.ndarray:
    """(N,) trilinear values at LPS points; beyond the volume its lowest value (air), or with ``beyond="nearest"``
    the nearest edge voxel's."""
    ijk = volume.lps_to_index(np.atleast_2d(points_lps))[:, ::-1].T
    if beyond == "nearest":
        return ndimage.map_coordinates(volume.hu, ijk, order=1, mode="nearest")
    return ndimage.map_coordinates(volume.hu, ijk, order=1, mode="constant", cval=float(volume.hu.min()))


def value_at(volume: Volume, points_lps: np.ndarray) -> np.ndarray:
    """(N,) nearest-voxel values at LPS points (NaN outside the volume)."""
    ijk = np.rint(volume.lps_to_index(np.atleast_2d(points_lps))).astype(int)
    inside = np.all((ijk >= 0) & (ijk < np.array(volume.shape_ijk)), axis=1)
    out = np.full(len(ijk), np.nan)
    i = ijk[inside]
    out[inside] = volume.hu[i[:, 2], i[:, 1], i[:, 0]]
    return out


class MeshSections:
    """A mesh cut by planes normal to an LPS axis, fast: the triangles are sorted once into slabs along each axis
    (default 1 mm), so a cut tests only the triangles of one slab.
    """

    def __init__(self, mesh: Mesh, *, slab_mm: float = 1.0) -> None:
        self.mesh = mesh
        self.slab_mm = slab_mm
        self._tri = mesh.vertices[mesh.faces]  # (F, 3 corners, 3)
        self._index: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}

    def _slabs(self, axis: int) -> tuple[float, np.ndarray, np.ndarray]:
        if axis not in self._index:
            c = self._tri[:, :, axis]
            base = float(c.min()) if c.size else 0.0
            lo = np.floor((c.min(1) - base) / self.slab_mm).astype(np.int64)
            hi = np.floor((c.max(1) - base) / self.slab_mm).astype(np.int64)
            count = hi - lo + 1
            tri = np.repeat(np.arange(len(c)), count)
            slab = np.repeat(lo, count) + (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count))
            order = np.argsort(slab, kind="stable")
            tri, slab = tri[order], slab[order]
            n = int(slab.max()) + 1 if slab.size else 0
            starts = np.searchsorted(slab, np.arange(n + 1))
            self._index[axis] = (base, starts, tri)
        return self._index[axis]

    def cut(self, axis: int, position_mm: float) -> np.ndarray:
        """(M, 2, 3) LPS line segments where the plane ``x[axis] = position_mm`` cuts the mesh."""
        base, starts, tri = self._slabs(axis)
        s = int(np.floor((position_mm - base) / self.slab_mm))
        if s < 0 or s >= len(starts) - 1:
            return np.zeros((0, 2, 3))
        cand = self._tri[tri[starts[s]:starts[s + 1]]]
        d = cand[:, :, axis] - position_mm
        d = np.where(d == 0.0, 1e-9, d)  # a corner on the plane counts as just above it
        pos = d > 0
        crossing = pos.any(1) & ~pos.all(1)
        cand, d, pos = cand[crossing], d[crossing], pos[crossing]
        if not len(cand):
            return np.zeros((0, 2, 3))
        # The corner alone on its side, and the two edges from it.
        lone = np.where(pos.sum(1) == 1, np.argmax(pos, 1), np.argmax(~pos, 1))
        rows = np.arange(len(cand))
        a = cand[rows, lone]
        da = d[rows, lone]
        ends = []
        for k in (1, 2):
            j = (lone + k) % 3
            b, db = cand[rows, j], d[rows, j]
            t = (da / (da - db))[:, None]
            ends.append(a + t * (b - a))
        return np.stack(ends, axis=1)
