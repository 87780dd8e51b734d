"""The reference skull for automatic landmarks: a landmarked adult skull surface, cranium and mandible labelled.

It ships in ``resources/skull_atlas/`` (built by ``scripts/build_skull_atlas.py`` from
``../shared/data/skull-template``, the "Skull" mesh by YahooJAPAN, Thingiverse thing:182365, remeshed by
github.com/odedstein/meshes; CC BY 3.0) and holds

- the surface in LPS millimetres (``skull_atlas.npz``: vertices, faces, a part label per vertex: 0 cranium,
  1 mandible),
- the 38 catalogue skull landmarks plus helper points (porions for the Frankfort horizontal, condyles for the jaw
  hinge) in ``skull_landmarks.mrk.json``, and the hint-guide points in ``guides.json``,
- ``atlas.json``: version, source hashes, how it was converted and how its landmarks were placed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.fitting.landmarks import LandmarkSet, read_markups
from facerecon.resources import resource_path
from facerecon.volume.errors import FaceReconError
from facerecon.volume.mesh import Mesh

__all__ = ["SkullAtlas", "AtlasError", "load_atlas", "CRANIUM", "MANDIBLE", "MANDIBLE_LANDMARKS"]

CRANIUM, MANDIBLE = 0, 1
#: Catalogue landmarks on the mandible (they move with the jaw, not with the cranium).
MANDIBLE_LANDMARKS = frozenset({"id", "b", "pog", "me", "go_L", "go_R", "ol_L", "ol_R", "sbm2_L", "sbm2_R"})
#: Guide points on the mandible.
MANDIBLE_GUIDES = frozenset({"lower_cej", "lower_incisor_edge"})


class AtlasError(FaceReconError, ValueError):
    """A skull-atlas folder that is incomplete or inconsistent."""


@dataclass(eq=False)
class SkullAtlas:
    mesh: Mesh
    part: np.ndarray  # (V,) uint8: CRANIUM or MANDIBLE
    landmarks: LandmarkSet  # catalogue skull landmarks + helper points (po_L/R, cd_L/R)
    guides: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def part_of(self, name: str) -> int:
        return MANDIBLE if name in MANDIBLE_LANDMARKS or name in MANDIBLE_GUIDES or name.startswith("cd_") else CRANIUM


def load_atlas(folder: str | Path | None = None) -> SkullAtlas:
    """Read the reference skull (default: the one shipped in ``resources/skull_atlas``)."""
    folder = Path(folder) if folder is not None else resource_path("skull_atlas")
    try:
        info = json.loads((folder / "atlas.json").read_text())
        with np.load(folder / "skull_atlas.npz") as z:
            mesh = Mesh(z["vertices"].astype(np.float64), z["faces"].astype(np.int64))
            part = z["part"].astype(np.uint8)
        landmarks = read_markups(folder / "skull_landmarks.mrk.json")
        guides_doc = json.loads((folder / "guides.json").read_text())
    except (OSError, KeyError, ValueError) as exc:
        raise AtlasError(f"{folder}: not a usable skull atlas ({exc})") from exc
    if part.shape != (len(mesh.vertices),):
        raise AtlasError(f"{folder}: {len(part)} part labels for {len(mesh.vertices)} vertices")
    guides = {k: np.asarray(v, float) for k, v in guides_doc.get("points", {}).items()}
    return SkullAtlas(mesh, part, landmarks, guides, info)
