"""Expressions on the fitted head: the template's FACS-coded blendshapes carried through the fit.

The paper (Kähler et al. 2003 §4-5) animates the fitted head with its 24 warped muscles and a mass-spring skin. Here
the expressions are the ICT Face Model's 55 scanned blendshapes (53 ARKit-named shapes, the jaw's and the lips',
from light-stage captures of real people), coded by upstream's FACS table (`facs.csv`: AU12 lip corner puller =
mouthSmile_L + mouthSmile_R, ...): a real person's movement rather than a simulated one. What a muscle model
would add: movement that follows this skull's own muscle attachments and this face's tissue thickness (a thick
cheek bulges differently), and expressions no capture holds; what the shapes keep is how skin really folds.

A shape is a displacement per template vertex at weight 1. It is carried to the fitted head by the fit's own
local deformation (deformation transfer, Sumner & Popović 2004): each displacement is mapped by the Jacobian of
the map from the template to the fitted head at its vertex — the similarity's scale and rotation, then the
thin-plate warp's derivative — so a face the fit made broader gets a proportionally broader smile. (With the
face prior, the identity morph is taken as additive, as the ICT model itself combines identity and expression.)
Under an affine fit the carried shape is the affinely mapped shape, exactly.

References
----------
Sumner RW, Popović J (2004). Deformation transfer for triangle meshes. ACM TOG 23(3):399-405.
https://doi.org/10.1145/1015706.1015736
Ekman P, Friesen WV, Hager JC (2002). Facial Action Coding System: the manual. Research Nexus.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy import sparse

from facerecon.resources import resource_path
from facerecon.volume.errors import FaceReconError

from .template import lps_document, require_files
from .warp import ThinPlateWarp

__all__ = ["PRESETS", "Expressions", "ExpressionError", "carried", "carry", "jacobians", "load_expressions",
           "parse_weights", "shipped_expressions"]  # fmt: skip

#: The presets by their action units (weight 1: the shape's full extent as captured). AU23 (lip tightener) has
#: no shape in the model; anger takes its nearest, AU24 (lip pressor). Surprise's jaw drop is AU27 at 0.4 (the
#: full mouth stretch opens the chin by 4 cm).
PRESETS: dict[str, dict[str, float]] = {
    "neutral": {},
    "smile": {"AU6": 1.0, "AU12": 1.0},
    "worried": {"AU1": 1.0, "AU4": 1.0},
    "sad": {"AU1": 1.0, "AU4": 1.0, "AU15": 1.0},
    "surprise": {"AU1": 1.0, "AU2": 1.0, "AU5": 1.0, "AU27": 0.4},
    "anger": {"AU4": 1.0, "AU5": 1.0, "AU7": 1.0, "AU24": 1.0},
    "disgust": {"AU9": 1.0, "AU10": 1.0},
}
#: Rounds of one-ring averaging of the fit's Jacobians before they carry a shape (:func:`carry`).
JACOBIAN_SMOOTHING = 10
MAX_WEIGHT = 1.5  # a weight beyond the capture's extent by half is refused: the skin would tear through itself


class ExpressionError(FaceReconError, ValueError):
    """An unknown expression, action unit or shape, a bad weight, or a missing expression file."""


@dataclass(eq=False)
class Expressions:
    """The template's expression shapes: ``shapes[k]`` is the (V, 3) displacement (LPS mm, template frame) of
    ``names[k]`` at weight 1; ``facs`` maps an action unit ("AU12") to its shapes."""

    names: list[str]
    shapes: np.ndarray  # (E, V, 3)
    facs: dict[str, list[str]]
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def version(self) -> str:
        return str(self.info.get("version", ""))

    def shape_weights(self, preset: str | None = None, *, au: dict[str, float] | None = None,
                      shapes: dict[str, float] | None = None) -> dict[str, float]:  # fmt: skip
        """The weight of each shape for a preset and/or action units and/or shapes (added up in that order).

        Raises
        ------
        ExpressionError
            An unknown preset, action unit or shape, or a weight outside [-MAX_WEIGHT, MAX_WEIGHT].
        """
        out: dict[str, float] = {}
        if preset is not None and preset not in PRESETS:
            raise ExpressionError(f"unknown expression {preset!r}; the presets are {', '.join(PRESETS)}")
        for unit, w in {**(PRESETS[preset] if preset else {}), **(au or {})}.items():
            if unit not in self.facs:
                raise ExpressionError(f"unknown action unit {unit!r}; the model has {', '.join(self.facs)}")
            for s in self.facs[unit]:
                out[s] = out.get(s, 0.0) + float(w)
        for s, w in (shapes or {}).items():
            if s not in self.names:
                raise ExpressionError(f"unknown expression shape {s!r}; the model has {', '.join(self.names)}")
            out[s] = out.get(s, 0.0) + float(w)
        bad = {s: w for s, w in out.items() if not (np.isfinite(w) and abs(w) <= MAX_WEIGHT)}
        if bad:
            raise ExpressionError(f"expression weights must lie in [-{MAX_WEIGHT}, {MAX_WEIGHT}]; got {bad}")
        return {s: w for s, w in out.items() if w != 0.0}

    def displacement(self, weights: dict[str, float]) -> np.ndarray:
        """(V, 3) displacement in the template frame of the shapes' `weights`."""
        out = np.zeros(self.shapes.shape[1:])
        for s, w in weights.items():
            out += w * self.shapes[self.names.index(s)]
        return out


def parse_weights(text: str, what: str) -> dict[str, float]:
    """``"AU12=0.8,AU6=0.5"`` as ``{"AU12": 0.8, "AU6": 0.5}``; `what` names the option in the error."""
    out: dict[str, float] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, sep, value = item.partition("=")
        try:
            if not sep or not key.strip():
                raise ValueError
            out[key.strip()] = float(value)
        except ValueError:
            raise ExpressionError(f"{what}: expected NAME=WEIGHT[,NAME=WEIGHT...], got {item!r}") from None
    return out


def load_expressions(n_vertices: int, *, path: str | Path | None = None) -> Expressions:
    """The expression shapes shipped in ``resources/template`` (``ict_expressions.npz``, ``expressions.json``).

    Raises
    ------
    ExpressionError
        A missing file, shapes of another vertex count than the template's, another frame.
    """
    npz = Path(path) if path is not None else resource_path("template", "ict_expressions.npz")
    meta = npz.with_name("expressions.json")
    require_files((npz, meta), "expression", "scripts/build_face_model.py", ExpressionError)
    info = lps_document(meta, ExpressionError)
    with np.load(npz, allow_pickle=False) as data:
        shapes = data["shapes"].astype(np.float64)
    names = list(info["names"])
    if shapes.shape != (len(names), n_vertices, 3):
        raise ExpressionError(f"{npz}: shapes {shapes.shape} do not fit {len(names)} names on {n_vertices} vertices")
    facs = {au: list(v["shapes"]) for au, v in info["facs"].items() if all(s in names for s in v["shapes"])}
    return Expressions(names, shapes, facs, info)


@lru_cache(maxsize=2)
def shipped_expressions(n_vertices: int) -> Expressions:
    """The shipped shapes, loaded once per process."""
    return load_expressions(n_vertices)


def jacobians(warp: ThinPlateWarp, linear: np.ndarray, aligned: np.ndarray,
              faces: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Per vertex (V, 3, 3), the map that carries a template-frame displacement onto the fitted head: `linear`
    (the similarity's scale times rotation, template frame -> CT), then the warp's Jacobian at the `aligned`
    template's vertices (V, 3), the points the warp took to the fitted head. With the mesh's `faces`, the warp's
    Jacobians are averaged over each vertex's neighbourhood (JACOBIAN_SMOOTHING rounds over the one-ring, about
    1 cm): the warp bends sharply where targets crowd (the lips over the teeth), and a centimetre-long move such
    as the jaw's drop would be torn by a Jacobian that changes across the lip. A constant Jacobian stays what it
    is, so an affine fit still carries exactly. Made once per fit, they carry any number of shapes
    (:func:`carried`)."""
    jac = warp.jacobian(aligned).reshape(-1, 9)
    if faces is not None:
        f = np.asarray(faces)
        n = len(aligned)
        rows = np.r_[f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0], np.arange(n)]
        cols = np.r_[f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2], np.arange(n)]
        adj = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
        adj.data[:] = 1.0  # each neighbour once, however many triangles share the edge
        mean = sparse.diags(1.0 / np.asarray(adj.sum(1)).ravel()) @ adj
        for _ in range(JACOBIAN_SMOOTHING):
            jac = mean @ jac
    return jac.reshape(-1, 3, 3) @ np.asarray(linear)


def carried(maps: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """The template-frame `displacement` (V, 3) on the fitted head, by the per-vertex `maps` of
    :func:`jacobians`."""
    return np.einsum("vab,vb->va", maps, displacement)


def carry(warp: ThinPlateWarp, linear: np.ndarray, aligned: np.ndarray, displacement: np.ndarray,
          faces: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """One displacement carried onto the fitted head (:func:`jacobians`, then :func:`carried`)."""
    return carried(jacobians(warp, linear, aligned, faces), displacement)
