"""Skin and skull surfaces from a CT: thresholds from the histogram, flying edges, pieces, decimation.

Isosurfaces are computed in index space (VTK filters ignore direction cosines) and mapped to LPS mm through
the volume's affine, then oriented so that normals point outwards (towards lower HU).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy import ndimage

from . import _vtk
from .errors import SurfaceError
from .mask import skin_under_mask
from .mesh import Mesh
from .metal import calm_metal_streaks
from .model import Volume
from .progress import Progress, tick
from .sample import interpolated

#: Bone level as a fraction of the soft-tissue/air gap above the soft-tissue mode. On a calibrated scanner the
#: gap is ~1000 HU and this gives ~+400 HU, the usual level for skulls that keeps thin orbital and nasal bone
#: (domain notes §4: +200..+400 HU). Expressing it through the gap scales it with a linearly mis-calibrated series.
BONE_FRACTION_OF_GAP = 0.36

DEFAULT_TARGET_TRIANGLES = 200_000
DEFAULT_MIN_PIECE_FRACTION = 0.05


@dataclass(frozen=True)
class Thresholds:
    """Iso-levels for skin and bone, in the volume's units, with how they were found."""

    skin: float
    bone: float
    air_mode: float | None
    soft_mode: float | None
    skin_method: str
    bone_method: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "skin_hu": round(float(self.skin), 2),
            "bone_hu": round(float(self.bone), 2),
            "air_mode_hu": None if self.air_mode is None else round(float(self.air_mode), 2),
            "soft_tissue_mode_hu": None if self.soft_mode is None else round(float(self.soft_mode), 2),
            "skin_method": self.skin_method,
            "bone_method": self.bone_method,
        }


def _otsu(values: np.ndarray) -> float:
    hist, edges = np.histogram(values, bins=1024)
    centres = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(hist).astype(float)
    w1 = w0[-1] - w0
    m = np.cumsum(hist * centres)
    mu0 = m / np.maximum(w0, 1)
    mu1 = (m[-1] - m) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(centres[int(np.argmax(between[:-1]))])


def histogram_modes(volume: Volume, *, max_samples: int = 4_000_000) -> tuple[float, float]:
    """Air and soft-tissue modes of the volume's histogram.

    The voxels are split into air and tissue by Otsu's threshold. Voxels at the exact minimum value are left
    out when that value is an isolated spike with real air above it (scanners pad outside the field of view
    with one value, e.g. -2000 or -3024). Air is the median of the voxels below the split; soft tissue is the
    highest peak of the smoothed histogram above it (brain and muscle outweigh fat in a head CT).

    Returns
    -------
    air_mode, soft_mode : float
        In the volume's units.
    """
    step = max(1, int(np.ceil((volume.hu.size / max_samples) ** (1 / 3))))
    sample = volume.hu[::step, ::step, ::step].astype(np.float32).ravel()
    lowest = sample.min()
    if np.ptp(sample) == 0:
        raise SurfaceError(f"{volume.meta.get('source', 'volume')}: every voxel has the same value {lowest}")
    split = _otsu(sample)
    # Padding: one value far below everything else (e.g. -3024 around -1000 air). Drop it when almost nothing
    # lies just above it and a real air population remains below the split without it.
    at_lowest = np.count_nonzero(sample == lowest)
    rest = sample[sample > lowest]
    if rest.size and np.ptp(rest) > 0:
        rest_split = _otsu(rest)
        window = lowest + 0.05 * (rest_split - lowest)
        isolated = np.count_nonzero(rest <= window) < 0.01 * at_lowest
        if isolated and np.count_nonzero(rest < rest_split) >= 0.25 * at_lowest:
            sample, split = rest, rest_split
    below, above = sample[sample < split], sample[sample >= split]
    if below.size == 0 or above.size == 0:
        raise SurfaceError("the histogram has no air/tissue split; set `skin_hu` and `bone_hu`")
    air = float(np.median(below))
    hi = float(np.percentile(above, 99.5))
    bins = max(64, int(min(1024, (hi - split) / max(1.0, (hi - split) / 1024))))
    hist, edges = np.histogram(above, bins=bins, range=(split, hi))
    smooth = ndimage.gaussian_filter1d(hist.astype(float), sigma=max(1.0, bins / 256))
    peak = int(np.argmax(smooth))
    soft = float(0.5 * (edges[peak] + edges[peak + 1]))
    return air, soft


def soft_tissue_mode(hu: np.ndarray, *, low: float, high: float, max_samples: int = 4_000_000) -> float | None:
    """The highest peak of the smoothed histogram of `hu` (voxels of one region, e.g. the head) between `low` and
    `high`; None when fewer than 1000 voxels lie there."""
    values = hu[(hu > low) & (hu < high)]
    if values.size < 1000:
        return None
    values = values[:: max(1, values.size // max_samples)].astype(np.float32)
    bins = 512
    hist, edges = np.histogram(values, bins=bins, range=(low, high))
    smooth = ndimage.gaussian_filter1d(hist.astype(float), sigma=2.0)
    peak = int(np.argmax(smooth))
    return float(0.5 * (edges[peak] + edges[peak + 1]))


def choose_thresholds(volume: Volume, *, skin_hu: float | None = None, bone_hu: float | None = None) -> Thresholds:
    """Skin and bone iso-levels from the air and soft-tissue modes, unless given.

    skin = midway between the air and soft-tissue modes; bone = soft + 0.36 × (soft − air), about +400 HU on a
    calibrated scanner. Both follow the scanner's own scale, so a series whose air reads −500 still works.
    The modes are found even when both levels are given: the extraction's wire-and-pin erasing needs the
    soft-tissue mode (without it, given levels silently switched that step off).
    """
    both_given = skin_hu is not None and bone_hu is not None
    try:
        air, soft = histogram_modes(volume)
        if soft - air <= 0:
            raise SurfaceError(f"histogram modes air {air:.0f} and soft tissue {soft:.0f} are not ordered")
    except SurfaceError:
        if not both_given:
            raise
        air = soft = None
    if skin_hu is None:
        skin = 0.5 * (air + soft)
        skin_method = f"histogram: midway between air mode {air:.0f} and soft-tissue mode {soft:.0f}"
    else:
        skin, skin_method = float(skin_hu), "given (`skin_hu`)"
    if bone_hu is None:
        bone = soft + BONE_FRACTION_OF_GAP * (soft - air)
        bone_method = (
            f"histogram: soft-tissue mode {soft:.0f} + {BONE_FRACTION_OF_GAP} x (soft - air gap {soft - air:.0f})"
        )
    else:
        bone, bone_method = float(bone_hu), "given (`bone_hu`)"
    if bone <= skin:
        raise SurfaceError(f"bone level {bone:.0f} must lie above skin level {skin:.0f}")
    return Thresholds(skin, bone, air, soft, skin_method, bone_method)


def isosurface(volume: Volume, level: float) -> Mesh:
    """Flying-edges isosurface at `level`, vertices in LPS mm, normals pointing to lower values."""
    lo, hi = float(volume.hu.min()), float(volume.hu.max())
    if not lo < level < hi:
        raise SurfaceError(f"iso-level {level:.1f} lies outside the data range [{lo:.0f}, {hi:.0f}]")
    verts_ijk, faces = _vtk.flying_edges(volume.hu, level)
    if faces.size == 0:
        raise SurfaceError(f"no surface at iso-level {level:.1f}")
    mesh = Mesh(volume.index_to_lps(verts_ijk), faces)
    return orient_outward(mesh, volume)


def outward_fraction(mesh: Mesh, volume: Volume, *, samples: int = 4000, seed: int = 0) -> float:
    """Fraction of sampled triangles whose normal points towards lower values of `volume`."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(mesh.n_triangles, size=min(samples, mesh.n_triangles), replace=False)
    tri = mesh.vertices[mesh.faces[idx]]
    centre = tri.mean(axis=1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    delta = 0.5 * float(volume.spacing.min())

    outside = interpolated(volume, centre + delta * normal, beyond="nearest")
    inside = interpolated(volume, centre - delta * normal, beyond="nearest")
    decided = outside != inside
    if not np.any(decided):
        return 1.0
    return float(np.mean(outside[decided] < inside[decided]))


def orient_outward(mesh: Mesh, volume: Volume) -> Mesh:
    """Flip every face if most normals point into the material (isosurface orientation is global)."""
    if outward_fraction(mesh, volume) < 0.5:
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1], dict(mesh.info))
    return mesh


def decimate(mesh: Mesh, target_triangles: int) -> Mesh:
    """Quadric-error decimation (fast-simplification) to about `target_triangles`; no-op if already smaller."""
    if target_triangles <= 0:
        raise ValueError(f"`target_triangles` must be positive, got {target_triangles}")
    if mesh.n_triangles <= target_triangles:
        return mesh
    import fast_simplification

    reduction = 1.0 - target_triangles / mesh.n_triangles
    # Aggressiveness 8 (library default 7): measured on the VHF skull (812k -> 200k triangles), same distance to the
    # full-resolution surface (mean 0.20 mm, p99 0.62 mm) and 25 % less time.
    verts, faces = fast_simplification.simplify(
        mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32), target_reduction=reduction, agg=8
    )
    return Mesh(verts.astype(np.float64), faces.astype(np.int64), dict(mesh.info))


def smooth(mesh: Mesh, *, iterations: int, passband: float = 0.1) -> Mesh:
    """Windowed-sinc smoothing (shrink-free); `iterations` 0 leaves the mesh as it is."""
    if iterations < 0:
        raise ValueError(f"`iterations` must be >= 0, got {iterations}")
    if iterations == 0:
        return mesh
    return Mesh(_vtk.windowed_sinc_smooth(mesh.vertices, mesh.faces, iterations=iterations, passband=passband),
                mesh.faces, dict(mesh.info))  # fmt: skip


def _pieces_summary(mesh: Mesh, regions: np.ndarray, keep: np.ndarray, *, top: int = 12) -> list[dict[str, Any]]:
    """Triangles, centroid, extent and fate of the largest pieces (by triangle count)."""
    counts = np.bincount(regions)
    ids = np.argsort(-counts, kind="stable")[:top]
    out = []
    for r, piece in zip(ids, _split_pieces(mesh, regions, ids), strict=True):
        out.append({
            "triangles": int(counts[r]),
            "centroid_lps_mm": piece.vertices.mean(0).round(1).tolist(),
            "extent_mm": np.ptp(piece.vertices, axis=0).round(1).tolist(),
            "kept": bool(keep[r]),
        })  # fmt: skip
    return out


def piece_volumes(mesh: Mesh, regions: np.ndarray) -> np.ndarray:
    """Volume (mm³) enclosed by each piece, by the divergence theorem about the piece's own centroid.

    A closed surface gets its true volume; a surface cut open by the edge of the field of view (the skin at the
    neck) nearly so; an open sheet such as one face of a scanner table gets almost nothing, whatever its area.
    """
    n = regions.max() + 1
    v = mesh.vertices - mesh.vertices.mean(0)  # centred for round-off
    v0, v1, v2 = v[mesh.faces[:, 0]], v[mesh.faces[:, 1]], v[mesh.faces[:, 2]]
    normal2 = np.cross(v1 - v0, v2 - v0)  # twice the area vector
    weights = np.linalg.norm(normal2, axis=1)
    centroid3 = v0 + v1 + v2
    centre = np.stack([np.bincount(regions, weights * centroid3[:, c], n) for c in range(3)], axis=1)
    centre /= 3.0 * np.maximum(np.bincount(regions, weights, n), 1e-300)[:, None]
    # det(v0 - c, v1 - c, v2 - c) = det(v0, v1, v2) - c . normal2, summed per piece.
    det = np.einsum("ij,ij->i", v0, np.cross(v1, v2))
    summed_normal = np.stack([np.bincount(regions, normal2[:, c], n) for c in range(3)], axis=1)
    signed = (np.bincount(regions, det, n) - np.einsum("ij,ij->i", centre, summed_normal)) / 6.0
    return np.abs(signed)


def keep_largest(mesh: Mesh) -> tuple[Mesh, dict[str, Any]]:
    """The piece enclosing the most volume: the outer skin, without scanner table, loose wires or noise."""
    regions = mesh.face_regions()
    volumes = piece_volumes(mesh, regions)
    best = int(np.argmax(volumes))
    keep = np.zeros(regions.max() + 1, bool)
    keep[best] = True
    info = {
        "pieces_found": int(keep.size),
        "pieces_kept": 1,
        "kept_by": "largest enclosed volume",
        "kept_volume_ml": round(float(volumes[best]) / 1000.0, 1),
        "pieces": _pieces_summary(mesh, regions, keep),
    }
    return mesh.submesh(regions == best), info


def keep_large_pieces(
    mesh: Mesh, *, min_fraction: float, min_volume_fraction: float = 0.005
) -> tuple[Mesh, dict[str, Any], list[Mesh]]:
    """Bulky pieces: at least `min_fraction` of the largest piece's triangles and `min_volume_fraction` of the
    largest enclosed volume (cranium, a separate mandible). A wire has many triangles but encloses almost nothing.

    Returns the kept mesh, a summary, and the dropped pieces (largest first, at most 50) for later use.
    """
    regions = mesh.face_regions()
    counts = np.bincount(regions)
    volumes = piece_volumes(mesh, regions)
    keep = (counts >= min_fraction * counts[0]) & (volumes >= min_volume_fraction * volumes.max())
    keep[int(np.argmax(counts))] |= not keep.any()
    info = {
        "pieces_found": int(counts.size),
        "pieces_kept": int(keep.sum()),
        "min_piece_fraction": min_fraction,
        "min_volume_fraction": min_volume_fraction,
        "pieces": _pieces_summary(mesh, regions, keep),
    }
    dropped_ids = [r for r in np.argsort(-counts, kind="stable") if not keep[r]][:50]
    return mesh.submesh(keep[regions]), info, _split_pieces(mesh, regions, np.array(dropped_ids, dtype=np.int64))


def _split_pieces(mesh: Mesh, regions: np.ndarray, wanted: np.ndarray) -> list[Mesh]:
    """Sub-meshes of the pieces `wanted` (ids), in one pass over the faces."""
    order = np.argsort(regions, kind="stable")
    starts = np.searchsorted(regions[order], wanted)
    ends = np.searchsorted(regions[order], wanted, side="right")
    out = []
    for a, b in zip(starts, ends, strict=True):
        faces = mesh.faces[order[a:b]]
        used, inverse = np.unique(faces, return_inverse=True)
        out.append(Mesh(mesh.vertices[used], inverse.reshape(-1, 3)))
    return out


def inpaint_foreign_objects(
    volume: Volume, pieces: list[Mesh], *, skin_level: float, radius_mm: float = 3.0, min_triangles: int = 200
) -> tuple[Volume, dict[str, Any]]:
    """Erase dense objects lying on the skin (wires, electrodes, pins) before the skin is extracted.

    Each candidate is a bone-dense piece that is not part of the skull. Its voxels, grown by `radius_mm`, are
    replaced by a normalised Gaussian average of the voxels around them when that region touches outside air
    (values below `skin_level`); pieces deep inside the body (calcifications) are left alone. The skin then runs
    smoothly beneath where the object lay, instead of bulging over it.
    """
    hu = None
    changed, objects = 0, []
    sigma = radius_mm / volume.spacing
    margin = np.ceil(radius_mm / volume.spacing + 3 * sigma).astype(int) + 1
    shape = np.array(volume.shape_ijk)
    for piece in pieces:
        if piece.n_triangles < min_triangles:
            continue
        ijk = np.rint(volume.lps_to_index(piece.vertices)).astype(int)
        lo = np.maximum(ijk.min(0) - margin, 0)
        hi = np.minimum(ijk.max(0) + margin + 1, shape)
        box = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        block = (volume.hu if hu is None else hu)[box].astype(np.float32)
        seed = np.zeros(block.shape, bool)
        local = np.clip(ijk - lo, 0, np.array(block.shape[::-1]) - 1)
        seed[local[:, 2], local[:, 1], local[:, 0]] = True
        grown = ndimage.distance_transform_edt(~seed, sampling=volume.spacing[::-1]) <= radius_mm
        air_fraction = float(np.mean(block[grown] < skin_level))
        if air_fraction < 0.05:
            continue  # inside the body
        keep = (~grown).astype(np.float32)
        weight = ndimage.gaussian_filter(keep, sigma[::-1], mode="nearest")
        total = ndimage.gaussian_filter(block * keep, sigma[::-1], mode="nearest")
        fill = np.where(weight > 1e-3, total / np.maximum(weight, 1e-3), float(block.min()))
        if hu is None:
            hu = volume.hu.copy()
        target = hu[box]
        target[grown] = np.rint(fill[grown]).astype(hu.dtype) if np.issubdtype(hu.dtype, np.integer) else fill[grown]
        changed += int(grown.sum())
        objects.append({
            "triangles": piece.n_triangles,
            "centroid_lps_mm": piece.vertices.mean(0).round(1).tolist(),
            "extent_mm": np.ptp(piece.vertices, axis=0).round(1).tolist(),
            "air_fraction_around": round(air_fraction, 3),
        })  # fmt: skip
    info = {"objects_removed": len(objects), "voxels_replaced": changed, "radius_mm": radius_mm, "objects": objects}
    return (volume if hu is None else volume.with_values(hu)), info


@dataclass
class Surfaces:
    """Result of :func:`extract_surfaces`."""

    skin: Mesh
    skull: Mesh
    thresholds: Thresholds
    info: dict[str, Any] = field(default_factory=dict)
    other_bone: Mesh | None = None  # bone that is not cranium or mandible, when it was told apart


def _head_bone_level(volume: Volume, head: np.ndarray, thresholds: Thresholds) -> Thresholds:
    """The bone level from the soft-tissue mode of the head alone (the body above the neck): the whole scan's
    histogram also counts couch, holders, masks and the torso's fat, which can outweigh brain and muscle (a
    planning CT down to the chest: -110 HU against +31 HU in the head of rt-head-chus082)."""
    air, soft = thresholds.air_mode, thresholds.soft_mode
    found = soft_tissue_mode(volume.hu[head], low=thresholds.skin, high=air + 1.6 * (soft - air))
    if found is None or found <= thresholds.skin:
        return thresholds
    bone = found + BONE_FRACTION_OF_GAP * (found - air)
    method = (f"histogram of the head (the body above the neck): soft-tissue mode {found:.0f} + "
              f"{BONE_FRACTION_OF_GAP} x (soft - air gap {found - air:.0f})")  # fmt: skip
    return replace(thresholds, bone=bone, soft_mode=found, bone_method=method)


def _isolate_body(volume: Volume, thresholds: Thresholds) -> tuple[Volume, Volume, np.ndarray, dict[str, Any],
                                                                   np.ndarray]:  # fmt: skip
    """The CT for the skin (air outside the patient's body) and for the bone (also nothing below the neck), the
    head's voxels (the body above the neck), the summary, and the free mask's voxels (LPS mm)."""
    from .body import below, find_body, neck_cut

    found = find_body(volume, thresholds.skin)
    body, info = found.voxels, found.info
    air = np.asarray(min(float(volume.hu.min()), thresholds.skin - 1.0)).astype(volume.hu.dtype)
    # Only what was left out changes: the voxels just outside the body keep their values, so the skin's iso-level
    # crossing stays where it was (air there would pull it outwards by up to a voxel).
    skin_hu = volume.hu.copy()
    skin_hu[~body & (volume.hu > thresholds.skin)] = air
    bone_hu = skin_hu
    cut, info["neck"] = neck_cut(volume, body)
    head = body
    if cut is not None:
        bone_hu = skin_hu.copy()
        region = below(volume, cut, info["neck"])
        head = body.copy()
        head[region] = False
        spacing = np.asarray(volume.spacing, float)
        dropped = bone_hu[region] > thresholds.bone
        info["neck"]["bone_below_ml"] = round(float(dropped.sum()) * float(np.prod(spacing)) / 1000.0, 1)
        bone_hu[region] = np.minimum(bone_hu[region], air)
    return replace(volume, hu=skin_hu), replace(volume, hu=bone_hu), head, info, found.mask_points


def extract_surfaces(
    volume: Volume,
    *,
    skin_hu: float | None = None,
    bone_hu: float | None = None,
    target_triangles: int = DEFAULT_TARGET_TRIANGLES,
    smooth_iterations: int = 0,
    min_piece_fraction: float = DEFAULT_MIN_PIECE_FRACTION,
    remove_foreign_objects: bool = True,
    isolate_body: bool = True,
    calm_streaks: bool = True,
    progress: Progress | None = None,
) -> Surfaces:
    """Skin (outer surface, one piece) and skull (cranium and mandible, debris dropped) of a head CT.

    Parameters
    ----------
    volume : Volume
        The CT.
    skin_hu, bone_hu : float, optional
        Iso-levels; chosen from the histogram by :func:`choose_thresholds` when omitted.
    target_triangles : int
        Each surface is decimated to about this many triangles (the paper used 50-250k).
    smooth_iterations : int
        Windowed-sinc iterations after decimation; 0 (default) keeps the surface as extracted.
    min_piece_fraction : float
        Skull pieces smaller than this fraction of the largest are dropped as debris.
    remove_foreign_objects : bool
        Erase dense non-skull objects touching the skin (wires, pins) before extracting the skin
        (:func:`inpaint_foreign_objects`).
    isolate_body : bool
        Leave out what is not the patient — a thermoplastic mask, couch, head holder, bite block — and the bone
        below the neck when the scan reaches the shoulders (:mod:`facerecon.volume.body`).
    calm_streaks : bool
        Take the notches and fins that streaks from dental metal make in the skin out of the slices that show
        them (:mod:`facerecon.volume.metal`).

    Raises
    ------
    SurfaceError
        When a level lies outside the data or yields no surface.
    """
    report = functools.partial(tick, progress)

    timings: dict[str, float] = {}
    t = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t
        now = time.perf_counter()
        timings[name] = round(now - t, 4)
        t = now

    report(0.0, "choosing thresholds")
    thresholds = choose_thresholds(volume, skin_hu=skin_hu, bone_hu=bone_hu)
    lap("thresholds")
    info: dict[str, Any] = {}
    if calm_streaks:
        report(0.01, "looking for streaks from metal")
        volume, info["metal_streaks"] = calm_metal_streaks(volume, thresholds.skin, thresholds.bone)
        lap("metal_streaks")
    results = {}
    skin_volume = bone_volume = volume
    mask_points = np.zeros((0, 3))
    if isolate_body:
        report(0.02, "finding the patient's body (mask, couch, holders left out)")
        skin_volume, bone_volume, head, info["body"], mask_points = _isolate_body(volume, thresholds)
        if bone_hu is None and thresholds.soft_mode is not None:
            thresholds = _head_bone_level(volume, head, thresholds)
        lap("body")
    # Skull first: its dropped dense pieces tell where wires or pins lie on the skin.
    for n, (name, level) in enumerate((("skull", thresholds.bone), ("skin", thresholds.skin))):
        base = 0.05 + 0.45 * n
        report(base, f"{name}: isosurface at {level:.0f}")
        raw = isosurface(skin_volume if name == "skin" else bone_volume, level)
        lap(f"{name}_isosurface")
        report(base + 0.1, f"{name}: connected pieces")
        if name == "skin":
            piece, pieces = keep_largest(raw)
        else:
            piece, pieces, dropped = keep_large_pieces(raw, min_fraction=min_piece_fraction)
        lap(f"{name}_pieces")
        report(base + 0.2, f"{name}: decimating {piece.n_triangles:,} triangles to {target_triangles:,}")
        small = decimate(piece, target_triangles)
        lap(f"{name}_decimate")
        if smooth_iterations:
            report(base + 0.35, f"{name}: smoothing")
            small = smooth(small, iterations=smooth_iterations)
            lap(f"{name}_smooth")
        small = orient_outward(small, volume)
        lap(f"{name}_orient")
        under_mask = None
        if name == "skin" and len(mask_points):
            report(base + 0.38, "skin: taking the mask's lattice off where it lies on the skin")
            small, under_mask = skin_under_mask(small, mask_points)
            lap("skin_under_mask")
        info[name] = {
            "level": round(float(level), 2),
            "triangles_isosurface": raw.n_triangles,
            "triangles_piece": piece.n_triangles,
            "triangles": small.n_triangles,
            "vertices": len(small.vertices),
            "area_mm2": round(small.area(), 1),
            "outward_normal_fraction": round(outward_fraction(small, volume), 4),
            **pieces,
            **({"under_mask": under_mask} if under_mask is not None else {}),
        }
        results[name] = small
        if name == "skull" and remove_foreign_objects:
            report(base + 0.4, "erasing wires and pins on the skin")
            # Thin wires break into fragments at the bone level (partial volume); midway between soft tissue and
            # bone they are whole, while the skull is still one large piece.
            dense_level = 0.5 * (thresholds.soft_mode + level) if thresholds.soft_mode is not None else level
            if dense_level != level:
                dense = isosurface(volume, dense_level)
                regions = dense.face_regions()
                counts = np.bincount(regions)
                volumes = piece_volumes(dense, regions)
                bulky = volumes >= 0.005 * volumes.max()
                small = [r for r in np.argsort(-counts, kind="stable") if not bulky[r]][:50]
                dropped = _split_pieces(dense, regions, np.array(small, dtype=np.int64))
            skin_volume, info["foreign_objects"] = inpaint_foreign_objects(
                skin_volume, dropped, skin_level=thresholds.skin
            )
            info["foreign_objects"]["detection_level"] = round(float(dense_level), 1)
            lap("foreign_objects")
    report(1.0, "surfaces done")
    info["timings_s"] = timings
    info["parameters"] = {
        "target_triangles": target_triangles,
        "smooth_iterations": smooth_iterations,
        "min_piece_fraction": min_piece_fraction,
        "remove_foreign_objects": remove_foreign_objects,
        "isolate_body": isolate_body,
        "calm_streaks": calm_streaks,
        "bone_fraction_of_gap": BONE_FRACTION_OF_GAP,
    }
    return Surfaces(results["skin"], results["skull"], thresholds, info)
