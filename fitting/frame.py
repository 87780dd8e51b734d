"""A head frame from skull landmarks: left, anterior and superior unit axes in LPS.

Used to express the hint guides (frontal view: horizontal = left-right, vertical = superior) and to lay out the
automatic extra landmarks. Left comes from the bilateral pairs; anterior runs along the Frankfort horizontal
(supraglenoid points, just above the porions, to the suborbital points) when those are defined, else from the ear
region towards the nasion; superior is perpendicular to both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .landmarks import LandmarkSet


@dataclass(frozen=True)
class HeadFrame:
    origin: np.ndarray  # LPS mm (nasion when defined)
    left: np.ndarray
    anterior: np.ndarray
    superior: np.ndarray

    def coords(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) LPS → (N, 3) head coordinates (left, anterior, superior) in mm about `origin`."""
        d = np.atleast_2d(points) - self.origin
        return np.stack([d @ self.left, d @ self.anterior, d @ self.superior], axis=1)

    def point(self, coords: np.ndarray) -> np.ndarray:
        c = np.atleast_2d(coords)
        return self.origin + c[:, :1] * self.left + c[:, 1:2] * self.anterior + c[:, 2:3] * self.superior

    def direction(self, name: str) -> np.ndarray:
        """A unit direction by name; ``a+b`` adds directions (e.g. ``superior+posterior``)."""
        basis = {"left": self.left, "lateral_L": self.left, "lateral_R": -self.left, "right": -self.left,
                 "anterior": self.anterior, "posterior": -self.anterior, "superior": self.superior,
                 "inferior": -self.superior}  # fmt: skip
        v = sum(basis[p] for p in name.split("+"))
        return v / np.linalg.norm(v)


def head_frame(landmarks: LandmarkSet) -> HeadFrame:
    """Head frame from whatever bilateral pairs and midline landmarks are defined.

    Raises
    ------
    ValueError
        When no bilateral pair or no anterior midline landmark is defined.
    """
    pairs = [n[:-2] for n in landmarks.names if n.endswith("_L") and n in landmarks and n[:-2] + "_R" in landmarks]
    if not pairs:
        raise ValueError("a head frame needs at least one defined bilateral landmark pair (e.g. zy_L and zy_R)")
    diffs = np.array([landmarks[b + "_L"] - landmarks[b + "_R"] for b in pairs])
    left = (diffs / np.linalg.norm(diffs, axis=1, keepdims=True)).mean(0)
    left /= np.linalg.norm(left)
    front = next((n for n in ("n", "g", "na", "a", "pog") if n in landmarks), None)
    if front is None:
        raise ValueError("a head frame needs an anterior midline landmark (n, g, na, a or pog)")
    if all(n in landmarks for n in ("or_L", "or_R", "sg_L", "sg_R")):
        # Frankfort horizontal: orbitale (~ or) in front, porion just below the supraglenoid point (sg) behind.
        anterior = (landmarks["or_L"] + landmarks["or_R"] - landmarks["sg_L"] - landmarks["sg_R"]) / 2
    else:
        back_names = [f"{b}_{s}" for b in ("sg", "mp", "zy", "go") for s in "LR" if f"{b}_{s}" in landmarks]
        if back_names:
            centre = np.mean([landmarks[n] for n in back_names], axis=0)
        else:  # midpoints of whatever pairs exist lie behind the anterior midline landmarks
            centre = np.mean([(landmarks[b + "_L"] + landmarks[b + "_R"]) / 2 for b in pairs], axis=0)
        anterior = landmarks[front] - centre
    anterior -= (anterior @ left) * left
    anterior /= np.linalg.norm(anterior)
    superior = np.cross(anterior, left)
    return HeadFrame(landmarks[front].copy(), left, anterior, superior)
