"""The generic head template: the skin of the ICT Face Model Light in LPS mm, with regions and skin landmarks.

The template is the mesh that the landmark warp deforms onto a skull (Kähler et al. 2003, §4). It ships in
``resources/template/`` (built by ``scripts/build_template.py`` from ``../shared/data/template-ict-head``; MIT,
(c) 2020 USC Institute for Creative Technologies) and holds

- the skin (face, scalp, ears, neck; no eyeballs, teeth or gums) as triangles in LPS millimetres,
- the UV table and per-corner UV indices of the source (seams kept),
- one region code per vertex (face, lips, eyebrows, nose, scalp, neck, eyelids, ears; codes in ``template.json``),
- one skin landmark per catalogue id (``skin_landmarks.mrk.json``),
- five expression shapes as per-vertex displacements (jawOpen, mouthSmile_L/R, eyeBlink_L/R).

References
----------
Kähler K, Haber J, Seidel H-P (2003). Reanimating the dead: reconstruction of expressive faces from skull data.
ACM Trans Graph 22(3):554-561. https://doi.org/10.1145/882262.882307

Li R, Bladin K, Zhao Y, et al. (2020). Learning formation of physically-based face attributes. CVPR 2020
(the ICT Face Model). https://doi.org/10.1109/CVPR42600.2020.00347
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

__all__ = ["Template", "TemplateError", "load_template"]

_ARRAYS = ("vertices_lps", "faces", "uv", "face_uv", "region", "ict_index", "mirror_index")


class TemplateError(FaceReconError, ValueError):
    """A template folder that is incomplete or inconsistent (missing file, wrong shapes, unknown version)."""


@dataclass(eq=False)
class Template:
    """The head template in LPS millimetres.

    Parameters
    ----------
    mesh : Mesh
        Skin triangles: ``(V, 3)`` vertices in LPS mm, ``(F, 3)`` faces, counter-clockwise seen from outside.
    uv : (T, 2) ndarray of float32
        Texture coordinates of the source model (U spans tiles 0-2, V up).
    face_uv : (F, 3) ndarray of int32
        Row of `uv` for every triangle corner (a vertex on a UV seam has several rows).
    region : (V,) ndarray of int8
        Region code per vertex; `region_names` maps codes to names.
    region_names : dict of int to str
        ``{0: 'face', 1: 'lips', 2: 'eyebrows', 3: 'nose', 4: 'scalp', 5: 'neck', 6: 'eyelids', 7: 'ears'}``.
    landmarks : LandmarkSet
        One skin landmark per catalogue id, on the surface, LPS mm.
    expressions : dict of str to (V, 3) ndarray
        Displacement per vertex in mm for a full (weight 1) expression.
    ict_index : (V,) ndarray of int32
        The source (ICT) vertex number of every vertex.
    mirror_index : (V,) ndarray of int32
        The vertex nearest to the mirror image (L -> -L) of every vertex.
    info : dict
        ``template.json``: version, frame, units, source hashes, region and landmark placement rules.
    """

    mesh: Mesh
    uv: np.ndarray
    face_uv: np.ndarray
    region: np.ndarray
    region_names: dict[int, str]
    landmarks: LandmarkSet
    expressions: dict[str, np.ndarray] = field(default_factory=dict)
    ict_index: np.ndarray | None = None
    mirror_index: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def version(self) -> str:
        return str(self.info.get("version", ""))

    def region_mask(self, *names: str) -> np.ndarray:
        """(V,) bool mask of the vertices in any of the named regions.

        Raises
        ------
        ValueError
            A name that is not a region of this template.
        """
        codes = {n: c for c, n in self.region_names.items()}
        unknown = [n for n in names if n not in codes]
        if unknown:
            raise ValueError(f"unknown region {', '.join(map(repr, unknown))}; the template has {', '.join(codes)}")
        return np.isin(self.region, [codes[n] for n in names])

    def expression_vertices(self, weights: dict[str, float]) -> np.ndarray:
        """(V, 3) vertices in LPS mm of the blend ``neutral + sum(weight * delta)``.

        Raises
        ------
        ValueError
            An expression name the template does not have.
        """
        unknown = [n for n in weights if n not in self.expressions]
        if unknown:
            raise ValueError(f"unknown expression {', '.join(map(repr, unknown))}; have {', '.join(self.expressions)}")
        out = self.mesh.vertices.copy()
        for name, w in weights.items():
            out += float(w) * self.expressions[name]
        return out


def require_files(paths, what: str, script: str, error: type[Exception]) -> None:
    """Raise `error` naming the first of `paths` that is not a file, and the script that builds it."""
    for p in paths:
        if not Path(p).is_file():
            raise error(f"{what} file {p} is missing; build it with {script}")


def lps_document(path: Path, error: type[Exception]) -> dict:
    """A resource's JSON description, which must say its coordinates are LPS millimetres."""
    info = json.loads(Path(path).read_text(encoding="utf-8"))
    if info.get("frame") != "LPS" or info.get("units") != "mm":
        raise error(f"{path}: frame/units must be LPS/mm, got {info.get('frame')}/{info.get('units')}")
    return info


def load_template(*, folder: str | Path | None = None) -> Template:
    """Load the head template shipped in ``facerecon.resources`` (or from `folder`, e.g. a fresh build).

    Parameters
    ----------
    folder : path, optional
        A folder holding ``ict_head_skin.npz``, ``template.json`` and ``skin_landmarks.mrk.json``; default the
        installed ``resources/template``.

    Returns
    -------
    Template
        Vertices, landmarks and expression displacements in LPS millimetres.

    Raises
    ------
    FileNotFoundError
        The folder or one of its files is missing.
    TemplateError
        The files are inconsistent (missing arrays, wrong shapes, a frame other than LPS mm).
    """
    if folder is None:
        npz_path = resource_path("template", "ict_head_skin.npz")
        json_path = resource_path("template", "template.json")
        mrk_path = resource_path("template", "skin_landmarks.mrk.json")
    else:
        folder = Path(folder)
        npz_path, json_path, mrk_path = (folder / n for n in ("ict_head_skin.npz", "template.json",
                                                              "skin_landmarks.mrk.json"))  # fmt: skip
        require_files((npz_path, json_path, mrk_path), "template", "scripts/build_template.py", FileNotFoundError)
    info = lps_document(json_path, TemplateError)
    with np.load(npz_path, allow_pickle=False) as npz:
        missing = [k for k in _ARRAYS if k not in npz.files]
        if missing:
            raise TemplateError(f"{npz_path}: missing arrays {', '.join(missing)}")
        arrays = {k: npz[k] for k in npz.files}
    vertices, faces = arrays["vertices_lps"], arrays["faces"]
    n_v, n_f = len(vertices), len(faces)
    expected = {"vertices_lps": (n_v, 3), "faces": (n_f, 3), "face_uv": (n_f, 3), "region": (n_v,),
                "ict_index": (n_v,), "mirror_index": (n_v,)}  # fmt: skip
    bad = [f"{k} {arrays[k].shape} (expected {s})" for k, s in expected.items() if arrays[k].shape != s]
    if arrays["uv"].ndim != 2 or arrays["uv"].shape[1] != 2:
        bad.append(f"uv {arrays['uv'].shape} (expected (T, 2))")
    elif arrays["face_uv"].size and arrays["face_uv"].max() >= len(arrays["uv"]):
        bad.append("face_uv indexes beyond uv")
    expressions = {}
    for k, a in arrays.items():
        if k.startswith("delta_"):
            if a.shape != (n_v, 3):
                bad.append(f"{k} {a.shape} (expected {(n_v, 3)})")
            expressions[k[len("delta_") :]] = a.astype(np.float64)
    if bad:
        raise TemplateError(f"{npz_path}: inconsistent arrays: {'; '.join(bad)}")
    region_names = {int(c): str(n) for c, n in info["regions"]["codes"].items()}
    mesh = Mesh(vertices, faces, {"frame": "LPS", "units": "mm", "template_version": info.get("version", "")})
    landmarks = read_markups(mrk_path)
    landmarks.info.update({"frame": "LPS", "units": "mm", "template_version": info.get("version", "")})
    return Template(mesh=mesh, uv=arrays["uv"], face_uv=arrays["face_uv"], region=arrays["region"],
                    region_names=region_names, landmarks=landmarks, expressions=expressions,
                    ict_index=arrays["ict_index"], mirror_index=arrays["mirror_index"], info=info)  # fmt: skip
