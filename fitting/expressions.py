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
from scipy.spatial import cKDTree

from facerecon.resources import resource_path
from facerecon.volume.errors import FaceReconError
from facerecon.volume.mesh import Mesh
from facerecon.volume.model import Volume

from .geometry import ClosestPoint, smoothed_normals
from .reconstruct import ct_signed, folded
from .template import lps_document, require_files
from .warp import ThinPlateWarp

__all__ = ["PRESETS", "BoneGuard", "Expressions", "ExpressionError", "Globe", "Hinge", "Poser", "carried", "carry",
           "jacobians", "load_expressions", "parse_weights", "rest_lids", "shipped_expressions"]  # fmt: skip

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
#: Rounds of one-ring averaging of the fit's Jacobians before they carry a shape (:func:`carry`): about 2 cm at the
#: mouth (19 mm rms about a mouth corner of the template).
JACOBIAN_SMOOTHING = 100
MAX_WEIGHT = 1.5  # a weight beyond the capture's extent by half is refused: the skin would tear through itself
#: The shape that opens the jaw (AU26/AU27): posed as a rotation about this skull's condyles (:class:`Poser`).
JAW_SHAPE = "jawOpen"
#: The regions that make faces; skin farther than STILL_RAMP_MM from them (neck, back of the head, ears) stays put,
#: with a smooth (cosine) fade in between.
MOVING_REGIONS = ("face", "lips", "nose", "eyebrows", "eyelids")
STILL_RAMP_MM = 30.0
#: The forehead moves with its own muscles only: frontalis (AU1, AU2) and the brow lowerers (AU4: corrugator,
#: procerus, depressor supercilii). Every other shape's motion fades out (cosine) from the eyebrows' top to
#: FOREHEAD_RAMP_MM above them, where orbicularis oculi's orbital part ends and frontalis alone lies under the skin.
FOREHEAD_AUS = ("AU1", "AU2", "AU4")
FOREHEAD_RAMP_MM = 15.0
#: Rings over which the skin around a vertex pushed out of the bone follows it, each ring at PUSH_DECAY of the last
PUSH_RINGS = 20
PUSH_DECAY = 0.95
PUSH_DEPTH_MM = 2.0
PUSH_ROUNDS = 3
#: Motion that would drive skin deeper than PUSH_DEPTH_MM - CLEARANCE_MM into the bone keeps the share that stops
#: short of it, found to 1/2**HOLD_BISECTIONS, in at most HOLD_ROUNDS rounds (Poser._hold_back).
HOLD_BISECTIONS, HOLD_ROUNDS = 6, 8
#: Skin kept this far outside the bone in every expression (pushed out where it is not: BoneGuard.signed's direction).
CLEARANCE_MM = 0.5
ON_BONE_MM = 0.02  # nearer than this to the bone, a point is pushed along the bone's normal
#: The eyelids rest on the eyeballs: lid skin within half of LID_REACH_MM of a globe's front is set LID_MM off its
#: surface (the lid's thickness over the tear film), no skin lies inside a globe, and the skin around follows over
#: LID_RINGS rings (each LID_DECAY of the last).
LID_MM = 1.0
LID_REACH_MM = 6.0
LID_RINGS = 8
LID_DECAY = 0.85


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
    2 cm at the mouth): the warp bends sharply where targets crowd (the lips over the teeth), and a centimetre-long
    move such as the jaw's drop or the smile's would be torn by a Jacobian that changes across the lip (averaged
    over ~4 mm, as before, the smile turned 374 triangles of the sample's head by over 60°, the capture itself
    26; over ~2 cm 111). A constant Jacobian stays what it is, so an affine fit still carries exactly. Made once
    per fit, they carry any number of shapes (:func:`carried`)."""
    jac = warp.jacobian(aligned).reshape(-1, 9)
    if faces is not None:
        mean = _one_ring_mean(faces, len(aligned))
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


def _one_ring_mean(faces: np.ndarray, n: int) -> sparse.csr_matrix:
    """The (n, n) operator that averages each vertex's value with its one-ring neighbours' (each once)."""
    f = np.asarray(faces)
    rows = np.r_[f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0], np.arange(n)]
    cols = np.r_[f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2], np.arange(n)]
    adj = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    adj.data[:] = 1.0  # each neighbour once, however many triangles share the edge
    return sparse.diags(1.0 / np.asarray(adj.sum(1)).ravel()) @ adj


def _spread(mean: sparse.csr_matrix, delta: np.ndarray, fixed: np.ndarray, rings: int, decay: float) -> np.ndarray:
    """A displacement field that is `delta` on the `fixed` vertices and fades over `rings` rings of the mesh
    around them (`mean`: :func:`_one_ring_mean`), each ring `decay` of the last."""
    field_ = delta.copy()
    for _ in range(rings):
        field_ = decay * (mean @ field_)
        field_[fixed] = delta[fixed]
    return field_


@dataclass(frozen=True)
class Hinge:
    """The jaw's hinge axis: through `centre` (LPS mm), along the unit `axis` (right condyle -> left)."""

    centre: np.ndarray
    axis: np.ndarray
    source: str

    @classmethod
    def through(cls, left: np.ndarray, right: np.ndarray, source: str) -> Hinge:
        left, right = np.asarray(left, float), np.asarray(right, float)
        axis = left - right
        if not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1.0:
            raise ExpressionError(f"the condyles {left.round(1)} and {right.round(1)} make no hinge axis")
        return cls(0.5 * (left + right), axis / np.linalg.norm(axis), source)

    def rotate(self, points: np.ndarray, angles: np.ndarray | float) -> np.ndarray:
        """`points` (N, 3) turned about the axis by `angles` (radians, one per point or one for all; Rodrigues)."""
        p = np.atleast_2d(points) - self.centre
        a = np.broadcast_to(np.asarray(angles, float), (len(p),))[:, None]
        k = self.axis
        return (p * np.cos(a) + np.cross(k, p) * np.sin(a) + np.outer(p @ k, k) * (1 - np.cos(a))) + self.centre


class BoneGuard:
    """The skull a posed head must stay out of: the cranium where it is, the mandible turned with the jaw.

    The inside test is the CT's, as :func:`~facerecon.fitting.reconstruct.skin_skull_check` asks it
    (:func:`~facerecon.fitting.reconstruct.ct_signed`), made per part: a point is in the cranium's bone where the
    cranium is the nearer part and the CT there is bone; in the mandible's where, turned back by the jaw's angle,
    it is nearer the mandible and in bone there. More than PUSH_DEPTH_MM off the part's surface the surface must
    have the point inside too (dense CT there is not this skull's bone: a bite block, a calcified cartilage).
    Without the CT the sign of the distance to each part decides.
    """

    def __init__(self, skull: Mesh, mandible_faces: np.ndarray, hinge: Hinge | None, *, volume: Volume | None = None,
                 bone_level: float | None = None):  # fmt: skip
        self.parts = {"cranium": skull.submesh(~mandible_faces), "mandible": skull.submesh(mandible_faces)}
        self.closest = {k: ClosestPoint(m) for k, m in self.parts.items() if len(m.faces)}
        self.hinge, self.volume, self.bone_level = hinge, volume, bone_level
        self._normal_parts: dict[str, tuple[cKDTree, np.ndarray]] = {}  # per part, once asked: for smoothed normals

    def _smoothed_normals(self, part: str, points: np.ndarray) -> np.ndarray:
        if part not in self._normal_parts:  # the triangles' tree and normals, built once (most of a pose's time)
            mesh = self.parts[part]
            self._normal_parts[part] = (cKDTree(mesh.vertices[mesh.faces].mean(1)), mesh.face_normals(unit=False))
        tree, face_normals = self._normal_parts[part]
        return smoothed_normals(self.parts[part], points, radius_mm=3.0, tree=tree, face_normals=face_normals)

    def signed(self, points: np.ndarray, jaw_angle: float = 0.0, *,
               normals_within_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Per point, the signed distance to the skull posed with the jaw at `jaw_angle` (radians; < 0 inside the
        bone) and, where that is under `normals_within_mm`, the outward unit direction there (N, 3; zero
        elsewhere): away from the bone's nearest point, or the bone's smoothed normal within ON_BONE_MM of it and
        where, inside, the nearest point lies against that normal. (The smoothed normal alone, over 3 mm, misses
        the way out between teeth: a push along it left half the points of the sample's smiling mouth corners
        short of the clearance.)"""
        points = np.atleast_2d(points)
        turned = self.hinge is not None and bool(jaw_angle)
        at = {"cranium": points, "mandible": self.hinge.rotate(points, -jaw_angle) if turned else points}
        found = {k: self.closest[k].signed(at[k]) for k in self.closest}
        dist = {k: np.abs(f[0]) for k, f in found.items()}
        out = np.full(len(points), np.inf)
        part = np.full(len(points), "", dtype=object)
        closest = np.zeros((len(points), 3))
        for k, (s, nearest, _) in found.items():
            # The nearer part answers (at its own pose's point): the other's bone is elsewhere.
            mine = np.all([dist[k] <= dist[o] for o in found if o != k], axis=0) if len(found) > 1 else True
            if self.volume is not None and self.bone_level is not None:
                # The CT's bone farther than PUSH_DEPTH_MM off the skull's surface counts only where the surface
                # has the point inside too: dense CT millimetres outside the skull is not its bone (on
                # rt-head-chus082 the bite block between the teeth, ~450 HU 5-7 mm off the bone, held the
                # smile's lips back; a ~400 HU voxel 4 mm off the nasal bone flipped sign as the skin moved).
                ct = ct_signed(self.volume, self.bone_level, at[k], dist[k])
                s = np.where((ct < 0) & (s > 0) & (dist[k] > PUSH_DEPTH_MM), dist[k], ct)
            take = mine & (s < out)
            out[take], part[take], closest[take] = s[take], k, nearest[take]
        normal = np.zeros((len(points), 3))
        for k in self.closest:
            near = (part == k) & (out < normals_within_mm)
            if near.any():
                # Away from the bone's nearest point (outwards), which a push along it reaches at once; the bone's
                # smoothed normal where the point all but lies on the bone, or where, inside it, the nearest point
                # lies against that normal (a thin plate's other side).
                n = self._smoothed_normals(k, closest[near])
                off = np.sign(out[near])[:, None] * (at[k][near] - closest[near])
                off_bone = (np.abs(out[near]) > ON_BONE_MM) & ((out[near] > 0) | (np.einsum("ij,ij->i", off, n) > 0))
                n[off_bone] = off[off_bone] / np.linalg.norm(off[off_bone], axis=1)[:, None]
                normal[near] = self.hinge.rotate(n + self.hinge.centre, jaw_angle) - self.hinge.centre \
                    if k == "mandible" and turned else n
        return out, normal


@dataclass(frozen=True)
class Globe:
    """An eyeball the lids rest on: its centre (LPS mm), radius (mm) and gaze (unit, towards the corneal apex)."""

    centre: np.ndarray
    radius: float
    gaze: np.ndarray


def rest_lids(vertices: np.ndarray, lids: np.ndarray, globes: list[Globe],
              mean: sparse.csr_matrix) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """`vertices` (V, 3) with the eyelids resting on the eyeballs: each lid vertex in front of a globe's equator
    and within half of LID_REACH_MM of its surface is moved (radially) to LID_MM off it, as is any vertex inside
    a globe; the skin around follows over LID_RINGS rings of the mesh (`mean`: the one-ring average,
    :func:`_one_ring_mean`), each ring LID_DECAY of the last. Returns them and what moved."""
    info: dict[str, Any] = {"lid_mm": LID_MM, "reach_mm": 0.5 * LID_REACH_MM, "set": 0, "inside_before": 0}
    delta = np.zeros_like(vertices)
    fixed = np.zeros(len(vertices), bool)
    for g in globes:
        r = vertices - g.centre
        dist = np.linalg.norm(r, axis=1)
        unit = r / np.maximum(dist, 1e-9)[:, None]
        gap = dist - g.radius
        inside = gap < 0.5 * LID_MM
        mine = (lids & (unit @ g.gaze > 0.0) & (gap < 0.5 * LID_REACH_MM)) | inside
        delta[mine] = (LID_MM - gap[mine])[:, None] * unit[mine]
        fixed |= mine
        info["set"] += int(mine.sum())
        info["inside_before"] += int((gap < 0).sum())
    if not fixed.any():
        return vertices, info
    field_ = _spread(mean, delta, fixed, LID_RINGS, LID_DECAY)
    info["max_moved_mm"] = round(float(np.linalg.norm(field_, axis=1).max()), 2)
    return vertices + field_, info


@dataclass
class Posed:
    """A head with an expression: its vertices and what posing it did."""

    vertices: np.ndarray
    info: dict[str, Any]


class Poser:
    """Expressions on one fitted head (see the module's notes), with anatomy deciding three things:

    - **The jaw opens about this skull's hinge** (`hinge`, through the CT's condyles). The carried ``jawOpen``
      is split into a turn about the hinge and what remains: its angle at weight 1 is the least-squares turn of
      the chin and lower lip (the skin that moves most), each vertex follows the turn by its share of it (the
      carried motion along the turn's direction over the full turn's, averaged over the one-ring, 0 to 1); the
      rest of the capture's motion (its condyles' glide, the skin's stretch) is kept in proportion to what does
      not follow the jaw. A weight turns each vertex by its share of the weight's angle, so the chin and the lower
      lip (share 1) move on the arc about this skull's condyles, not the template's: a pure hinge, as the jaw
      opens for the first two to three centimetres before the condyles glide forward.
    - **The neck and the back of the head stay put**: every move fades to nothing over STILL_RAMP_MM from the
      regions that make faces (the captures move the neck and ears by ~1 mm; a head turned in a portrait would
      not).
    - **The forehead moves with its own muscles**: only the shapes of FOREHEAD_AUS move it; the others fade out
      over FOREHEAD_RAMP_MM above the eyebrows (the capture's AU6, cheekSquint, slides the whole forehead down and
      back by 0.75 mm: no muscle of the cheek or the eye's orbit reaches that high).
    - **The eyelids rest on the eyes** (`globes`, :func:`rest_lids`), open or closed as the shapes move them.
    - **No skin enters the bone**: with a :class:`BoneGuard`, every vertex (the neck region aside, as in the skin
      check) closer than CLEARANCE_MM to the posed skull is pushed out along the bone's normal, its neighbours
      following over a few rings (PUSH_ROUNDS rounds); a vertex still inside after them (its neighbours' spread
      pulled it back in) is pushed out on its own.
    """

    def __init__(self, head: Mesh, maps: np.ndarray, expressions: Expressions, region: np.ndarray,
                 region_names: dict[int, str], template_vertices: np.ndarray, hinge: Hinge | None = None,
                 guard: BoneGuard | None = None, globes: list[Globe] | None = None):  # fmt: skip
        self.head, self.maps, self.ex, self.hinge, self.guard = head, maps, expressions, hinge, guard
        self.globes = list(globes or [])
        self.lids = np.isin(region, [c for c, name in region_names.items() if name == "eyelids"])
        n = len(head.vertices)
        self.mean = _one_ring_mean(head.faces, n)
        codes = [c for c, name in region_names.items() if name in MOVING_REGIONS]
        moving = np.isin(region, codes)
        far = cKDTree(template_vertices[moving]).query(template_vertices)[0] if moving.any() else np.zeros(n)
        self.still = 0.5 * (1 + np.cos(np.pi * np.clip(far / STILL_RAMP_MM, 0.0, 1.0)))  # 1 on the face, 0 far off
        self.neck = np.isin(region, [c for c, name in region_names.items() if name == "neck"])
        self.brow_shapes = {s for au in FOREHEAD_AUS for s in expressions.facs.get(au, [])}
        brows = np.isin(region, [c for c, name in region_names.items() if name == "eyebrows"])
        up = template_vertices[:, 2] - (template_vertices[brows, 2].max() if brows.any() else np.inf)
        self.below_forehead = 0.5 * (1 + np.cos(np.pi * np.clip(up / FOREHEAD_RAMP_MM, 0.0, 1.0)))
        self.jaw = self._jaw() if hinge is not None and JAW_SHAPE in expressions.names else None
        self._neutral_signed: np.ndarray | None = None  # the neutral head against the bone, once asked

    def _jaw(self) -> dict[str, Any]:
        x = self.head.vertices
        d = carried(self.maps, self.ex.shapes[self.ex.names.index(JAW_SHAPE)])
        r = x - self.hinge.centre
        radial = r - np.outer(r @ self.hinge.axis, self.hinge.axis)
        rho = np.linalg.norm(radial, axis=1)
        tangent = np.cross(self.hinge.axis, radial) / np.maximum(rho, 1e-9)[:, None]
        along = np.einsum("ij,ij->i", d, tangent)
        size = np.linalg.norm(d, axis=1)
        chin = size >= 0.8 * size.max()
        angle = float((along[chin] * rho[chin]).sum() / (rho[chin] ** 2).sum())
        share = np.clip(along / np.maximum(angle * rho, 1e-9), 0.0, 1.0)
        for _ in range(5):
            share = self.mean @ share
        turned = self.hinge.rotate(x, share * angle) - x
        return {"angle": angle, "share": share, "rest": d - turned}

    def pose(self, weights: dict[str, float], *, clear_bone: bool = True) -> Posed:
        """The head with the shapes' `weights` (:meth:`Expressions.shape_weights`); the skin kept out of the bone
        if the poser has a :class:`BoneGuard` and `clear_bone` (the workstation's sliders skip it while they
        move: 0.4-1.1 s a preset on the sample, against ~5 ms without; `facerecon bench`)."""
        x = self.head.vertices
        rest = {s: w for s, w in weights.items() if not (self.jaw is not None and s == JAW_SHAPE)}
        brow = {s: w for s, w in rest.items() if s in self.brow_shapes}
        other = {s: w for s, w in rest.items() if s not in self.brow_shapes}
        moved = carried(self.maps, self.ex.displacement(brow) +
                        self.below_forehead[:, None] * self.ex.displacement(other))  # fmt: skip
        info: dict[str, Any] = {"still_ramp_mm": STILL_RAMP_MM,
                                "forehead": f"moved by {', '.join(FOREHEAD_AUS)} only; other shapes fade out from the "
                                            f"eyebrows to {FOREHEAD_RAMP_MM:g} mm above them"}  # fmt: skip
        jaw_angle = 0.0
        if self.jaw is not None and weights.get(JAW_SHAPE):
            w = weights[JAW_SHAPE]
            jaw_angle = w * self.jaw["angle"]
            share = self.jaw["share"]
            moved += self.hinge.rotate(x, share * jaw_angle) - x + (w * (1.0 - share))[:, None] * self.jaw["rest"]
            info["jaw"] = {"hinge": self.hinge.source, "angle_deg": round(float(np.degrees(jaw_angle)), 2),
                           "hinge_centre_lps_mm": self.hinge.centre.round(2).tolist(),
                           "hinge_axis": self.hinge.axis.round(4).tolist()}  # fmt: skip
        elif weights.get(JAW_SHAPE):
            info["jaw"] = {"hinge": "none (no condyles): the template's own jaw motion, carried"}
        motion = self.still[:, None] * moved
        held = None
        if self.guard is not None and clear_bone:
            motion, held = self._hold_back(x, motion, jaw_angle)
        posed = x + motion
        if self.globes:
            posed, info["eyelids"] = rest_lids(posed, self.lids, self.globes, self.mean)
        if self.guard is not None and clear_bone:
            posed, info["bone"] = self._clear(posed, jaw_angle)
            info["bone"]["held_back"] = held
        return Posed(posed, info)

    def _hold_back(self, x: np.ndarray, motion: np.ndarray, jaw_angle: float) -> tuple[np.ndarray, dict[str, Any]]:
        """The motion, held back where it would drive skin more than PUSH_DEPTH_MM (less the clearance, a margin
        for the push) into the bone (a captured mouth corner driven through the teeth of a skull it was not
        captured on): bone stops it there. Each such vertex keeps the largest share of its motion that stops
        short of that depth (found by bisection, to 1/2**HOLD_BISECTIONS), the cut fading over the rings around
        it, and again for what the fading drove in, at most HOLD_ROUNDS times; the shallower rest is pushed out
        by :meth:`_clear` (whose `before_clearance` is then what the holding left). Where the neutral head
        itself lies that deep the motion is not to blame and is left alone."""
        if self._neutral_signed is None:
            self._neutral_signed = self.guard.signed(x)[0]
        # No deeper than that, nor (where the neutral head lies deeper, up to PUSH_DEPTH_MM) than the neutral head.
        limit = np.minimum(CLEARANCE_MM - PUSH_DEPTH_MM, self._neutral_signed)
        keep = np.ones(len(x))
        held = np.zeros(len(x), bool)
        for _ in range(HOLD_ROUNDS):
            s, _ = self.guard.signed(x + keep[:, None] * motion, jaw_angle)
            # (A vertex held back to the neutral head and still that deep is in the jaw's way as the jaw turns:
            # the push sees to it.)
            deep = np.flatnonzero((s < limit - 1e-6) & (self._neutral_signed > -PUSH_DEPTH_MM) & ~self.neck
                                  & (keep > 0.0))  # fmt: skip
            if not len(deep):
                break
            held[deep] = True
            # Between none of its motion (the neutral head, not that deep) and what it keeps now.
            lo, hi = np.zeros(len(deep)), keep[deep].copy()
            for _ in range(HOLD_BISECTIONS):
                mid = 0.5 * (lo + hi)
                ok = self.guard.signed(x[deep] + mid[:, None] * motion[deep], jaw_angle)[0] >= limit[deep]
                lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
            cut = np.zeros((len(x), 1))
            cut[deep, 0] = 1.0 - lo / keep[deep]
            keep *= 1.0 - _spread(self.mean, cut, deep, PUSH_RINGS, PUSH_DECAY)[:, 0]
        return keep[:, None] * motion, {"vertices": int(held.sum()), "least_share_kept": round(float(keep.min()), 3),
                                        "rule": f"motion driving skin over {PUSH_DEPTH_MM - CLEARANCE_MM:g} mm "
                                                f"into the bone keeps the largest share that stops short of it, "
                                                f"the cut fading over {PUSH_RINGS} rings"}  # fmt: skip

    def _clear(self, posed: np.ndarray, jaw_angle: float) -> tuple[np.ndarray, dict[str, Any]]:
        before = None
        start = posed
        pushed = np.zeros(len(posed), bool)
        for _ in range(PUSH_ROUNDS):
            s, n = self.guard.signed(posed, jaw_angle)
            close = (s < CLEARANCE_MM) & (s > -PUSH_DEPTH_MM) & ~self.neck
            if before is None:
                before = self._inside(s)
            if not close.any():
                break
            pushed |= close
            push = np.zeros_like(posed)
            push[close] = (CLEARANCE_MM - s[close])[:, None] * n[close]
            posed = posed + _spread(self.mean, push, close, PUSH_RINGS, PUSH_DECAY) * ~self.neck[:, None]
        # What the rounds left inside (a vertex its neighbours' spread pulls back in, if need be deeper than
        # PUSH_DEPTH_MM) goes out on its own; one deeper than that all along stays (the rounds never pushed it).
        for _ in range(PUSH_ROUNDS):
            s, n = self.guard.signed(posed, jaw_angle)
            last = (s < 0.0) & ((s > -PUSH_DEPTH_MM) | pushed) & ~self.neck
            if not last.any():
                break
            pushed |= last
            posed = posed.copy()
            posed[last] += (CLEARANCE_MM - s[last])[:, None] * n[last]
        after = self._inside(self.guard.signed(posed, jaw_angle)[0])
        return posed, {"before_clearance": before, "clearance_mm": CLEARANCE_MM, "vertices_pushed": int(pushed.sum()),
                       "triangles_turned_by_push": int(folded(Mesh(start, self.head.faces),
                                                              Mesh(posed, self.head.faces)).sum()), **after}

    def _inside(self, signed: np.ndarray) -> dict[str, Any]:
        """How many vertices (the neck aside) lie inside the bone, and how deep the deepest."""
        return {"vertices_inside_bone": int(((signed < 0) & ~self.neck).sum()),
                "max_depth_inside_bone_mm": round(float(max(0.0, -signed[~self.neck].min(initial=0.0))), 2)}
