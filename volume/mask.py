"""The skin under a thermoplastic mask pressed onto it.

Where a radiotherapy mask lies on the skin the two are one solid at the skin's level: the surface found there is
the mask's outer side, a lattice of bars (up to the mask's thickness, ~1-2 mm, out) with its perforations between
them, whose bottoms reach the skin. On this scale density does not tell mask from skin (on a 1.2 mm grid the mask
is a voxel or two thick and its partial-volume values overlap the skin's own edge), the shape does: the skin is
smooth over a few millimetres, the lattice is not.

So, within reach of the mask found standing off the head (:func:`facerecon.volume.body.find_body`; its pressed
parts lie between its free ones), the skin is taken as the surface's morphological *opening* at the lattice's
scale: the surface's height over a smooth copy of itself is eroded (least height within `radius_mm`) and dilated
again (greatest of that within `radius_mm`), and every vertex is lowered to that, never raised and never by more
than `max_mm`. Bumps narrower than twice the radius (the bars) go; the perforations' bottoms, and every feature
wider than that (nose, lips, chin, brows), stay where they are. Neighbours count only when they face the same way
(the two sides of an ear, a lip or a nostril's wall are not one height field). A scan without a mask found is left
as it is.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from . import _vtk
from .mesh import Mesh

RADIUS_MM = 3.0  # a mask's bars are 1-3 mm wide with 2-4 mm perforations: its lattice repeats every ~5 mm
MAX_MM = 3.0  # a thermoplastic mask is 1.5-3 mm thick once stretched over the face
REACH_MM = 50.0  # the pressed parts lie between the free ones (forehead: ~40 mm from the nearest)
SAME_SIDE_COS = 0.5  # neighbours whose smooth normals differ by more than 60 degrees are not one height field
REFERENCE_ITERATIONS, REFERENCE_PASSBAND = 30, 0.01  # the smooth copy: nothing of the lattice left in it
SLIVER_ITERATIONS, SLIVER_PASSBAND = 10, 0.1


def _neighbour_lists(points: np.ndarray, normals: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(starts, columns) of every point's neighbours within `radius` facing its way, the point itself included,
    in the layout ``np.minimum.reduceat(values[columns], starts)`` takes."""
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    pairs = pairs[(normals[pairs[:, 0]] * normals[pairs[:, 1]]).sum(1) > SAME_SIDE_COS]
    n = len(points)
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    order = np.argsort(rows, kind="stable")
    rows, cols = rows[order], cols[order]
    return np.flatnonzero(np.r_[True, np.diff(rows) > 0]), cols


def skin_under_mask(skin: Mesh, mask_points: np.ndarray, *, radius_mm: float = RADIUS_MM,
                    max_mm: float = MAX_MM, reach_mm: float = REACH_MM) -> tuple[Mesh, dict[str, Any]]:  # fmt: skip
    """The skin mesh (outward normals) with the mask's lattice taken off where it lies within `reach_mm` of
    `mask_points` (the free mask's voxels, patient mm), and a summary of how far it was lowered."""
    t0 = time.perf_counter()
    v = skin.vertices
    info: dict[str, Any] = {"method": f"morphological opening of the surface's height, radius {radius_mm:g} mm, "
                                      f"within {reach_mm:g} mm of the free mask; lowered at most {max_mm:g} mm",
                            "radius_mm": radius_mm, "max_mm": max_mm, "reach_mm": reach_mm}  # fmt: skip
    if len(mask_points) == 0 or len(v) == 0:
        return skin, info | {"applied": False, "reason": "no free mask to tell where the mask lies"}
    near, _ = cKDTree(mask_points).query(v, distance_upper_bound=reach_mm)
    zone = np.isfinite(near)
    if not zone.any():
        return skin, info | {"applied": False, "reason": f"no skin within {reach_mm:g} mm of the mask"}
    reference = _vtk.windowed_sinc_smooth(v, skin.faces, iterations=REFERENCE_ITERATIONS,
                                          passband=REFERENCE_PASSBAND)  # fmt: skip
    normals = Mesh(reference, skin.faces).vertex_normals()
    height = ((v - reference) * normals).sum(1)
    starts, cols = _neighbour_lists(v, normals, radius_mm)
    eroded = np.minimum.reduceat(height[cols], starts)
    opened = np.maximum.reduceat(eroded[cols], starts)
    lowered = np.where(zone, np.clip(height - opened, 0.0, max_mm), 0.0)
    moved = v - lowered[:, None] * normals
    # The bars' walls, lowered with their tops, leave slivers folded over: the lowered vertices and two rings
    # round them are smoothed a little (within +-0.3 mm along the normal on rt-head-chus082), which leaves fewer
    # triangles facing inwards than the lattice had.
    near = lowered > 0
    for _ in range(2):
        near[skin.faces[near[skin.faces].any(1)].ravel()] = True
    smoothed = _vtk.windowed_sinc_smooth(moved, skin.faces, iterations=SLIVER_ITERATIONS, passband=SLIVER_PASSBAND)
    out = Mesh(np.where(near[:, None], smoothed, moved), skin.faces, dict(skin.info))
    area = skin.vertex_areas()
    info |= {
        "applied": True,
        "zone_area_cm2": round(float(area[zone].sum()) / 100.0, 1),
        "lowered_more_than_0.5mm_cm2": round(float(area[lowered > 0.5].sum()) / 100.0, 1),
        "lowered_mm": {"median_in_zone": round(float(np.median(lowered[zone])), 2),
                       "p90_in_zone": round(float(np.percentile(lowered[zone], 90)), 2),
                       "max": round(float(lowered.max()), 2)},  # fmt: skip
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return out, info
