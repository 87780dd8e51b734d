"""Streaks from metal (dental fillings, crowns, implants) across the skin.

Metal throws bright and dark streaks, a voxel or two wide, radiating from it across the slices it lies in (beam
hardening and photon starvation along the rays through it). Where a dark streak crosses the lips or the cheeks the
soft tissue reads as air: the skin's isosurface gets a notch along it; a bright streak in the air beside the face
stands out of it as a fin.

In the slices the metal lies in (and one either side), every voxel of the body's outer layer (within OUTER_MM of
the air outside it) is compared with the median of the slice sampled across the streaks' direction there: along
the line through it at right angles to the ray from the metal's centre in that slice, MEDIAN_MM long. A streak is
a line along the ray, so at most a sample or two of that median; the skin, which the rays from the teeth cross
nearly at right angles, runs along it and keeps its place. Where the voxel and the median lie on different sides
of the skin level — and within BAND_MM of such places, where a streak shifted the skin's ramp without crossing the
level — the voxel takes the median's value; nothing at or above the bone level is changed or made.

Limits: streaks are taken as radiating from one centre per slice (several fillings far apart throw streaks between
them too); a streak that runs along the skin (a ray tangent to the face) is not told from it.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np
from scipy import ndimage as ndi

from .model import Volume

METAL_HU = 2500.0  # above cortical bone (<= ~2000 HU); enamel reaches it too (the sample's incisors, no streaks)
MIN_METAL_MM3 = 2.0  # a filling is tens of mm3; a lone voxel above the level is noise
MEDIAN_MM = 8.0  # streaks are 1-2 mm wide: at most a quarter of the samples
BAND_MM = 2.0  # the skin's partial-volume ramp, which a streak shifts without crossing the level
OUTER_MM = 15.0  # lips and cheeks; deeper the skin's surface is not made


def _across_streaks_median(plane: np.ndarray, centre: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """The median of `plane` (j, i) along the line through each pixel at right angles to the ray from `centre`
    (j, i, pixel units), MEDIAN_MM long, sampled a pixel apart (linear interpolation)."""
    jj, ii = np.meshgrid(np.arange(plane.shape[0]), np.arange(plane.shape[1]), indexing="ij")
    ray = np.stack([(jj - centre[0]) * spacing[0], (ii - centre[1]) * spacing[1]])  # mm
    across = np.stack([-ray[1], ray[0]]) / np.maximum(np.hypot(ray[0], ray[1]), 1e-6)
    step = float(spacing.min())
    n = int(np.floor(0.5 * MEDIAN_MM / step))
    samples = [ndi.map_coordinates(plane, [jj + t * step * across[0] / spacing[0], ii + t * step * across[1] /
                                           spacing[1]], order=1, mode="nearest")
               for t in range(-n, n + 1)]  # fmt: skip
    return np.median(np.stack(samples), axis=0)


def _flips(plane: np.ndarray, centre: np.ndarray, spacing: np.ndarray, skin_level: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(voxels of the body's outer layer on the other side of the skin level than the across-streaks median,
    that median, the outer layer) of one slice."""
    median = _across_streaks_median(plane, centre, spacing)
    inside = plane > skin_level
    labels, _ = ndi.label(~inside)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.isin(labels, border[border > 0])
    outer = ndi.distance_transform_edt(~outside, sampling=spacing) <= OUTER_MM
    return (inside != (median > skin_level)) & outer, median, outer


def calm_metal_streaks(volume: Volume, skin_level: float, bone_level: float) -> tuple[Volume, dict[str, Any]]:
    """`volume` with the skin level's notches and fins from metal streaks taken out (see the module's notes), and
    a summary. Slices are taken along the array's slowest axis (the acquisition's).

    Only slices that show streaks are changed: more voxels disagreeing with the median than twice as many as in
    the slices 2-4 beyond the metal (the scan's own noise, mask and edges), and than half a percent of the outer
    layer. The sample's enamel and rt-head-chus082's fillings (< 80 mm3) throw none that reach the skin."""
    t0 = time.perf_counter()
    hu = volume.hu
    metal = hu > METAL_HU
    voxel_mm3 = float(np.prod(volume.spacing))
    info: dict[str, Any] = {"metal_hu": METAL_HU, "median_mm": MEDIAN_MM, "band_mm": BAND_MM, "outer_mm": OUTER_MM}
    if metal.sum() * voxel_mm3 < MIN_METAL_MM3:
        return volume, info | {"metal_found": False}
    slices = np.flatnonzero(metal.any(axis=(1, 2)))
    spacing = np.asarray(volume.spacing, float)[:2][::-1]  # (j, i) mm
    band = np.ones(tuple(2 * int(np.ceil(BAND_MM / s)) + 1 for s in spacing), bool)

    def flips(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        centre = np.argwhere(metal[slices[np.argmin(np.abs(slices - k))]]).mean(0)  # its own, or the nearest's
        return _flips(hu[k].astype(np.float32), centre, spacing, skin_level)

    near = np.arange(max(slices.min() - 4, 0), min(slices.max() + 5, hu.shape[0]))
    gap = np.abs(near[:, None] - slices[None]).min(1)
    reference = [int(flips(int(k))[0].sum()) for k in near[gap >= 2]]
    noise = float(np.median(reference)) if reference else 0.0
    out = hu.copy()
    changed, treated, counts = 0, [], {}
    for k in near[gap <= 1]:
        flip, median, outer = flips(int(k))
        counts[int(k)] = int(flip.sum())
        if flip.sum() <= max(2.0 * noise, 0.005 * outer.sum()):
            continue
        take = ndi.binary_dilation(flip, structure=band) & outer & (hu[k] < bone_level) & (median < bone_level)
        out[k][take] = np.round(median[take]).astype(hu.dtype)
        changed += int(take.sum())
        treated.append(int(k))
    info |= {
        "metal_found": True,
        "metal_mm3": round(float(metal.sum()) * voxel_mm3, 1),
        "streaks_found": bool(treated),
        "disagreeing_voxels": {"per_slice": counts, "beyond_the_metal_median": noise},
        "slices_changed": treated,
        "voxels_changed": changed,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return (replace(volume, hu=out) if treated else volume), info
