"""The skull — cranium and mandible — apart from the other bone of a head-and-neck CT (cervical spine, hyoid,
what is left of the shoulders above the neck cut).

The reference skull is registered to the bone surface (cranium by a similarity, mandible rigidly about its hinge:
:func:`facerecon.fitting.autolandmarks.register_atlas`) and posed with it; it is a closed surface, so every bone
vertex has a signed distance to it. A vertex inside the posed reference (the skull's inner table, sinus walls,
teeth) or within `tolerance_mm` outside it belongs to the skull; the rest is other bone. Of what remains, the
pieces too small to be cranium or mandible (fragments cut off at the boundary) go with the other bone.

The tolerance (12 mm, scaled with the skull) is a judgement: wide enough for how one adult skull departs from
another after a similarity fit (the mastoids, the mandible's angle, the zygomatic arches differ most), narrow
against the vertebrae below the skull base. What it keeps of them is the top of the atlas' lateral masses, where
they touch the occipital condyles (see the renders of the sample and rt-head-chus082 in the tests' measurements).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from facerecon.volume.mesh import Mesh

from .autolandmarks import DetectOptions, Registration, register_atlas, registered_orientation
from .geometry import ClosestPoint
from .skull_atlas import MANDIBLE, SkullAtlas

TOLERANCE_MM = 12.0
PLAUSIBLE_SCALE = (0.75, 1.33)  # adult skulls against the reference: within about +-25 % in size
MIN_PIECE_FRACTION = 0.02


def _empty() -> Mesh:
    return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))


def posed_atlas(atlas: SkullAtlas, reg: Registration) -> Mesh:
    """The reference skull's surface in the CT, each part moved by its registered pose (no non-rigid field)."""
    v = atlas.mesh.vertices
    mandible = (atlas.part == MANDIBLE)[:, None]
    return Mesh(np.where(mandible, reg.mandible.apply(v), reg.cranium.apply(v)), atlas.mesh.faces)


def isolate_skull(skull: Mesh, atlas: SkullAtlas, *, axes_known: bool = True, tolerance_mm: float = TOLERANCE_MM,
                  registration: Registration | None = None,
                  progress=None) -> tuple[Mesh, Mesh, Registration, dict[str, Any]]:  # fmt: skip
    """Split `skull` (a bone surface) into the skull proper and the other bone (see the module's notes).

    Returns the skull, the other bone (possibly empty), the registration (reusable for the landmarks: the skull
    proper is the same surface where it counts) and a summary for the records. A `registration` given (one made
    on this very surface before, read back: see :func:`~facerecon.fitting.autolandmarks.made_on`) is used instead
    of registering again.

    Raises
    ------
    LandmarkError
        The bone surface is too small to register.
    """
    t0 = time.perf_counter()
    reg = registration or register_atlas(atlas, skull, DetectOptions(axes_known=axes_known), progress=progress)
    scale = float(reg.cranium.scale)
    if not PLAUSIBLE_SCALE[0] <= scale <= PLAUSIBLE_SCALE[1]:
        # Not a human skull at a plausible size (a phantom, or bone the registration could not make sense of):
        # nothing is taken away on the strength of that registration.
        return skull, _empty(), reg, {"skipped": f"the reference skull fits this bone only at scale {scale:.2f} "
                                              f"(plausible {PLAUSIBLE_SCALE[0]}-{PLAUSIBLE_SCALE[1]}); all bone kept",
                                   "registration_scale": round(scale, 4)}  # fmt: skip
    signed, _, _ = ClosestPoint(posed_atlas(atlas, reg)).signed(skull.vertices)
    keep_vertex = signed <= tolerance_mm * reg.cranium.scale
    keep_face = keep_vertex[skull.faces].all(axis=1)
    kept = skull.submesh(keep_face)
    regions = kept.face_regions()
    counts = np.bincount(regions)
    big = counts >= MIN_PIECE_FRACTION * counts.max()
    proper = kept.submesh(big[regions])
    rest_faces = ~keep_face
    rest_faces[np.flatnonzero(keep_face)[~big[regions]]] = True
    other = skull.submesh(rest_faces) if rest_faces.any() else _empty()
    info: dict[str, Any] = {
        "method": "reference skull registered to the bone surface; bone more than "
                  f"{tolerance_mm:g} mm outside it (scaled) is not skull",  # fmt: skip
        "tolerance_mm": tolerance_mm,
        "registration_scale": round(float(reg.cranium.scale), 4),
        "triangles_kept": int(proper.n_triangles),
        "triangles_other": int(other.n_triangles),
        "other_area_cm2": round(float(other.area()) / 100.0, 1) if other.n_triangles else 0.0,
        "orientation": registered_orientation(atlas, reg),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if registration is not None:
        info["registration"] = "read back: made on this bone surface before (same SHA-256, reference and options)"
    if other.n_triangles:
        lo, hi = other.vertices.min(0), other.vertices.max(0)
        info["other_extent_mm"] = [round(float(x), 1) for x in hi - lo]
        info["other_centroid_lps_mm"] = [round(float(x), 1) for x in other.vertices.mean(0)]
    return proper, other, reg, info


def mandible_faces(skull: Mesh, atlas: SkullAtlas, reg: Registration) -> np.ndarray:
    """(F,) bool: the triangles of `skull` (the CT's skull, in the CT frame) that are the mandible's, by the
    nearest vertex of the reference skull posed with `reg` (a triangle goes with two of its three corners)."""
    _, nearest = cKDTree(posed_atlas(atlas, reg).vertices).query(skull.vertices)
    return (atlas.part[nearest] == MANDIBLE)[skull.faces].sum(axis=1) >= 2


def condyles(atlas: SkullAtlas, reg: Registration) -> tuple[np.ndarray, np.ndarray]:
    """The tops of the CT's mandibular condyles (left, right; LPS mm): the reference skull's, through `reg`."""
    return tuple(reg.forward(atlas.landmarks[n][None], MANDIBLE)[0] for n in ("cd_L", "cd_R"))
