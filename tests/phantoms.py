"""Synthetic CT phantoms with analytic answers, shared by the tests.

The "head" is an ellipsoid of soft tissue with an ellipsoidal bone shell inside (cranium), a separate smaller
bone shell below it (mandible), a few bone-dense specks (debris), a soft-tissue slab behind it (scanner
table) and air around. Values ramp linearly over one voxel across every boundary, so a linear-interpolating
isosurface at the mid value lies on the analytic boundary up to second-order terms (well under 0.1 voxel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facerecon.volume import Volume

AIR_HU = -1000.0
SOFT_HU = 40.0
BONE_HU = 1200.0


def rotation(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    """Rotation matrix about `axis` by `degrees` (right-handed)."""
    a = np.asarray(axis, float)
    a /= np.linalg.norm(a)
    t = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


OBLIQUE = rotation((1.0, 2.0, 0.5), 17.0)


@dataclass(frozen=True)
class Ellipsoid:
    center: np.ndarray  # LPS mm
    axes: np.ndarray  # semi-axes along L, P, S in mm

    def distance(self, points_lps: np.ndarray, *, band: float = 8.0) -> np.ndarray:
        """Signed distance in mm (negative inside): exact (closest point by bisection) within `band` mm of the
        surface, first order farther away, where only its sign matters."""
        p = np.asarray(points_lps, float) - self.center
        shape = p.shape[:-1]
        p = p.reshape(-1, 3)
        a2 = self.axes**2
        q = p / self.axes
        rho = np.sqrt(np.einsum("ij,ij->i", q, q))
        grad = q / (self.axes * np.maximum(rho, 1e-12)[:, None])
        d = (rho - 1.0) / np.maximum(np.linalg.norm(grad, axis=1), 1e-12)
        near = np.abs(d) < band
        pn = p[near]
        # Closest point x = a^2 p / (a^2 + t) with sum((a p / (a^2 + t))^2) = 1; f(t) decreases on t > -min(a^2).
        lo = np.full(len(pn), -a2.min() * (1 - 1e-12))
        hi = np.full(len(pn), np.linalg.norm(pn, axis=1) * self.axes.max() + 1e-9)
        for _ in range(80):
            t = 0.5 * (lo + hi)
            f = np.sum((self.axes * pn / (a2 + t[:, None])) ** 2, axis=1) - 1.0
            lo = np.where(f > 0, t, lo)
            hi = np.where(f > 0, hi, t)
        t = 0.5 * (lo + hi)
        closest = a2 * pn / (a2 + t[:, None])
        d[near] = np.sign(t) * np.linalg.norm(pn - closest, axis=1)
        return d.reshape(shape)


@dataclass(frozen=True)
class HeadPhantom:
    volume: Volume
    skin: Ellipsoid
    skull_outer: Ellipsoid
    skull_inner: Ellipsoid
    jaw_outer: Ellipsoid
    jaw_inner: Ellipsoid


def _ramp(d: np.ndarray, width: float) -> np.ndarray:
    """1 inside, 0 outside, linear over `width` mm centred on the boundary."""
    return np.clip(0.5 - d / width, 0.0, 1.0)


def head_phantom(
    *,
    spacing: tuple[float, float, float] = (1.5, 1.3, 2.2),
    direction: np.ndarray = OBLIQUE,
    scale: float = 1.0,
    air_hu: float = AIR_HU,
    table: bool = True,
    debris: bool = True,
    wire: bool = False,
    dtype: type = np.int16,
) -> HeadPhantom:
    """Build the phantom on an (optionally oblique, anisotropic) grid; `scale` shrinks it for fast tests."""
    centre = np.array([10.0, -20.0, 300.0])
    skin = Ellipsoid(centre, np.array([62.0, 75.0, 80.0]) * scale)
    skull_outer = Ellipsoid(centre + np.array([0, 0, 20.0]) * scale, np.array([52.0, 62.0, 52.0]) * scale)
    skull_inner = Ellipsoid(skull_outer.center, skull_outer.axes - 7.0 * scale)
    jaw_outer = Ellipsoid(centre + np.array([0, -25.0, -52.0]) * scale, np.array([34.0, 20.0, 14.0]) * scale)
    jaw_inner = Ellipsoid(jaw_outer.center, jaw_outer.axes - 5.0 * scale)

    spacing_arr = np.asarray(spacing, float)
    half = np.array([95.0, 120.0, 100.0]) * scale  # half extent of the field of view around the centre (mm)
    # Grid in its own frame: choose a box that covers the field of view after rotation.
    extent = np.abs(direction.T) @ half
    n = np.ceil(2 * extent / spacing_arr).astype(int) + 1
    origin = centre - direction @ (spacing_arr * (n - 1) / 2)
    vol_geom = Volume(np.zeros((2, 2, 2), np.int16), spacing_arr, origin, direction)

    kk, jj, ii = np.meshgrid(np.arange(n[2]), np.arange(n[1]), np.arange(n[0]), indexing="ij")
    ijk = np.stack([ii, jj, kk], axis=-1).astype(float)
    pts = vol_geom.index_to_lps(ijk.reshape(-1, 3)).reshape(ijk.shape)
    # Ramps two voxels wide: both ends of every grid edge that crosses a boundary lie on the linear part.
    w = 2.0 * float(spacing_arr.max())

    values = air_hu + (SOFT_HU - air_hu) * _ramp(skin.distance(pts), w)
    for outer, inner in ((skull_outer, skull_inner), (jaw_outer, jaw_inner)):
        shell = _ramp(outer.distance(pts), w) * (1.0 - _ramp(inner.distance(pts), w))
        values += (BONE_HU - SOFT_HU) * shell
    if table:
        # A 12 mm soft-tissue slab 15 mm behind the head (posterior = +P), as a scanner table would be.
        back = skin.center[1] + skin.axes[1] + 15.0 * scale
        slab = _ramp(back - pts[..., 1], w) * _ramp(pts[..., 1] - (back + 12.0 * scale), w)
        values += (SOFT_HU - air_hu) * slab * (values < SOFT_HU)
    if debris:
        rng = np.random.default_rng(7)
        for _ in range(6):
            c = centre + rng.uniform(-0.5, 0.5, 3) * skin.axes
            bones = (skull_outer, skull_inner, jaw_outer, jaw_inner)
            if min(abs(e.distance(c[None])[0]) for e in bones) < 10.0 * scale:
                continue  # keep specks clear of the bone surfaces
            if skin.distance(c[None])[0] > -6 * scale:
                continue  # specks sit inside the head, as bone fragments or calcifications would
            speck = _ramp(np.linalg.norm(pts - c, axis=-1) - 2.5 * scale, w)
            values = np.where(speck > 0, np.maximum(values, SOFT_HU + (BONE_HU - SOFT_HU) * speck), values)
    if wire:
        # A 2.4 mm metal wire lying on the skin along the left side of the head, as on the VHF scalp.
        from scipy.spatial import cKDTree

        t = np.linspace(-0.9, 0.9, 4000) * np.pi / 2
        u = np.stack([np.cos(t) * 0.8, -np.cos(t) * 0.6, np.sin(t)], axis=1)  # directions on the left-front side
        u /= np.linalg.norm(u / skin.axes, axis=1, keepdims=True)  # scaled onto the ellipsoid
        normals = u / skin.axes**2
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        curve = skin.center + u + 1.2 * scale * normals  # the wire's axis, one radius outside the skin
        d_skin = skin.distance(pts)
        near = np.abs(d_skin) < 8.0 * scale
        dist, _ = cKDTree(curve).query(pts[near])
        tube = _ramp(dist - 1.2 * scale, w)
        values[near] = np.maximum(values[near], air_hu + (2500.0 - air_hu) * tube)
    values = np.rint(values).astype(dtype) if np.issubdtype(dtype, np.integer) else values.astype(dtype)
    vol = Volume(values, spacing_arr, origin, direction, meta={"source": "head_phantom", "format": "phantom"})
    return HeadPhantom(vol, skin, skull_outer, skull_inner, jaw_outer, jaw_inner)
