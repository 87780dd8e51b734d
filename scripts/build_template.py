#!/usr/bin/env python
"""Build the template head in ``resources/template/`` from the ICT Face Model Light.

Reads ``../shared/data/template-ict-head`` (MIT, (c) 2020 USC Institute for Creative Technologies): the neutral mesh,
the five expression shapes with the same topology, the 68 Multi-PIE landmark vertices and the upstream vertex-range
index. Writes

- ``ict_head_skin.npz``   skin triangles in LPS mm, UVs with per-corner indices, region labels, the map back to ICT
  vertex numbers, the mirror partner of every vertex and the expression displacements,
- ``template.json``       version, frame, units, counts, region codes, source SHA-256s, every placement rule,
- ``skin_landmarks.mrk.json``  one skin landmark per catalogue id (3D Slicer markups, LPS mm),
- ``LICENSE`` / ``CREDIT.md``  the ICT license and what was changed.

The output is a pure function of the source files (no dates, no random numbers): running the script twice gives
byte-identical files. ``--docs DIR`` also renders the close-up pictures of the landmarks and regions (needs pyvista).

Usage::

    python scripts/build_template.py [--source DIR] [--out DIR] [--docs DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import Delaunay, cKDTree

from facerecon.fitting.geometry import ClosestPoint, ray_triangles
from facerecon.fitting.landmarks import LandmarkSet, load_catalogue, write_markups
from facerecon.volume.files import atomic_write_bytes
from facerecon.volume.mesh import Mesh

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SOURCE = REPO / ".." / "shared" / "data" / "template-ict-head"
DEFAULT_OUT = REPO / "resources" / "template"

TEMPLATE_VERSION = "ict-skin-1.1"
SKIN_VERTEX_END = 11248  # ICT: face 0-9408, head and neck 9409-11247; mouth socket, eyes, gums, teeth... follow
FACE_VERTEX_END = 9409  # material M_Face; 9409-11247 is M_BackHead
EXPRESSIONS = ("jawOpen", "mouthSmile_L", "mouthSmile_R", "eyeBlink_L", "eyeBlink_R")
SOURCE_FILES = ("generic_neutral_mesh.obj", *(f"{e}.obj" for e in EXPRESSIONS), "landmarks_from_readme.json",
                "vertex_indices.json", "LICENSE")  # fmt: skip

#: ICT (x, y up, z anterior; cm) -> LPS (x patient left, y posterior, z superior; mm): L = x, P = -z, S = y.
#: A proper rotation (det +1) times 10. The 68 Multi-PIE points show ICT's +x is the subject's left (checked below).
ICT_TO_LPS = 10.0 * np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

#: Region codes (int8 per vertex). The first six are the ones the issue asks for; eyelids and ears are split off the
#: face because a reconstruction cannot predict them from the skull (evaluation may exclude them).
REGIONS = {0: "face", 1: "lips", 2: "eyebrows", 3: "nose", 4: "scalp", 5: "neck", 6: "eyelids", 7: "ears"}
CODE = {name: code for code, name in REGIONS.items()}

# Multi-PIE 68 indices (0-based) per side of the subject. In the 68-point convention 36-41 is the subject's right eye.
MP = {
    "R": {"eye": list(range(36, 42)), "brow": list(range(17, 22)), "en": 39, "ex": 36, "ch": 48, "alar_base": 31},
    "L": {"eye": list(range(42, 48)), "brow": list(range(22, 27)), "en": 42, "ex": 45, "ch": 54, "alar_base": 35},
}
SIGN = {"L": 1.0, "R": -1.0}

# Anatomical constants used by the placement rules (judgement values, recorded in template.json).
ORBIT_HALF_HEIGHT_MM = 17.5  # adult orbital height ~35 mm, centred on the eye fissure's centre
NASAL_BONE_FRACTION = 0.5  # skin rhinion: halfway down the dorsum from nasion to pronasale
LO_LATERAL_MM = 5.0  # the lateral orbital margin lies ~5 mm lateral of the exocanthion
LO_BELOW_OR_MM = 10.0  # "about 10 mm below the orbit"
IM_BELOW_OR_MM = 20.0  # lower part of the zygoma, about the level of the alae
SPM2_ABOVE_OCCLUSAL_MM = 10.0  # alveolar bone above the upper 2nd molar crown
MOLAR_FRACTION = 0.35  # 2nd molars: 35 % of the way from the mouth corner back to the gonion (side view)
OL_FRACTION = 0.5  # occlusal-line marker on the masseter, halfway from mouth corner to gonion
SG_FORWARD_MM, SG_ABOVE_MM = 10.0, 10.0  # supraglenoid: above and slightly forward of the ear canal
MP_BEHIND_MM = 12.0  # mastoid: behind the ear canal, at the level of the ear lobe's lowest point


# ----------------------------------------------------------------------------------------------------------- reading
@dataclass
class Obj:
    positions: np.ndarray  # (N, 3) float64, ICT cm
    uv: np.ndarray  # (T, 2) float64
    polygons: list[tuple[int, ...]]  # 0-based vertex indices
    polygon_uv: list[tuple[int, ...]]  # 0-based vt indices per corner
    materials: list[str] = field(default_factory=list)


def read_obj(path: Path) -> Obj:
    """Read positions, UVs and polygons (``f v/vt[/vn]``) of a Wavefront OBJ; materials from ``usemtl``."""
    positions, uv, polygons, polygon_uv, materials = [], [], [], [], []
    material = ""
    with path.open(encoding="ascii") as fh:
        for line in fh:
            if line.startswith("v "):
                positions.append([float(t) for t in line.split()[1:4]])
            elif line.startswith("vt "):
                uv.append([float(t) for t in line.split()[1:3]])
            elif line.startswith("usemtl"):
                material = line.split()[1]
            elif line.startswith("f "):
                corners = [t.split("/") for t in line.split()[1:]]
                polygons.append(tuple(int(c[0]) - 1 for c in corners))
                polygon_uv.append(tuple(int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in corners))
                materials.append(material)
    return Obj(np.array(positions, float), np.array(uv, float).reshape(-1, 2), polygons, polygon_uv, materials)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---------------------------------------------------------------------------------------------------------- geometry
class RayCaster:
    """Nearest ray-triangle intersections (Moeller-Trumbore) with a per-triangle bounding-box prefilter."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.v, self.f = vertices, faces
        corners = vertices[faces]
        self.lo, self.hi = corners.min(axis=1), corners.max(axis=1)

    def first_hit(self, origin, direction, face_mask: np.ndarray | None = None) -> np.ndarray | None:
        """Nearest point ``origin + t direction`` (t > 0) on a triangle (of `face_mask`), or None."""
        origin, d = np.asarray(origin, float), np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        cand = np.ones(len(self.f), bool) if face_mask is None else face_mask.copy()
        for k in range(3):
            if abs(d[k]) < 1e-12:  # the ray keeps this coordinate: the triangle's box must span it
                cand &= (self.lo[:, k] <= origin[k] + 1e-9) & (self.hi[:, k] >= origin[k] - 1e-9)
        f = self.f[cand]
        v0 = self.v[f[:, 0]]
        t, _, _, hit = ray_triangles(origin, d, v0, self.v[f[:, 1]] - v0, self.v[f[:, 2]] - v0, eps=1e-9)
        if not hit.any():
            return None
        return origin + t[hit].min() * d


def point_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) bool: 2-D points inside a closed polygon (even-odd rule)."""
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    x0, y0 = polygon[:, 0][None], polygon[:, 1][None]
    x1, y1 = np.roll(polygon[:, 0], -1)[None], np.roll(polygon[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (crosses & (x < xint)).sum(axis=1) % 2 == 1


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(N,) distance of points to an open polyline (any dimension)."""
    a, b = polyline[:-1][None], polyline[1:][None]
    ab = b - a
    t = np.clip(np.einsum("nkd,nkd->nk", points[:, None] - a, ab) / np.einsum("nkd,nkd->nk", ab, ab), 0, 1)
    proj = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - proj, axis=2).min(axis=1)


def edge_graph(vertices: np.ndarray, faces: np.ndarray) -> sparse.csr_matrix:
    edges = np.unique(np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    w = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    n = len(vertices)
    g = sparse.coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n))
    return (g + g.T).tocsr()


def shortest_path(graph: sparse.csr_matrix, stops: list[int]) -> list[int]:
    """Vertex path along mesh edges through `stops` in order (Dijkstra between consecutive stops)."""
    path = [stops[0]]
    for a, b in zip(stops[:-1], stops[1:], strict=True):
        _, pred = csgraph.dijkstra(graph, indices=a, return_predecessors=True)
        seg = [b]
        while seg[-1] != a:
            seg.append(int(pred[seg[-1]]))
        path += seg[::-1][1:]
    return path


def triangulate(polygons, polygon_uv):
    """Fan-split every polygon from its first corner: a quad (a, b, c, d) -> (a, b, c), (a, c, d)."""
    tri, tri_uv = [], []
    for poly, puv in zip(polygons, polygon_uv, strict=True):
        for k in range(1, len(poly) - 1):
            tri.append((poly[0], poly[k], poly[k + 1]))
            tri_uv.append((puv[0], puv[k], puv[k + 1]))
    return np.array(tri, np.int64), np.array(tri_uv, np.int64)


# ------------------------------------------------------------------------------------------------------ the template
class Head:
    """The converted skin mesh plus the anchors the rules need (all LPS mm)."""

    def __init__(self, vertices, faces, face_material_mask, multipie, jawline, ict_index):
        self.v, self.f = vertices, faces
        self.ict_index = ict_index
        self.mesh = Mesh(vertices, faces)
        self.closest = ClosestPoint(self.mesh)
        self.normals = self.mesh.vertex_normals()
        self.is_face_material = face_material_mask  # (V,) bool, ICT material M_Face
        self.mp = multipie  # (68,) vertex indices into self.v
        self.jawline = jawline  # {"L": [...], "R": [...]} vertex indices (ICT jawline, chin -> ear)
        self.graph = edge_graph(vertices, faces)
        self.rays = RayCaster(vertices, faces)
        self.midline = np.flatnonzero(np.abs(vertices[:, 0]) < 1e-6)
        self.rules: dict[str, dict] = {}
        self.points: dict[str, np.ndarray] = {}
        self.ear_anchor: dict[str, dict[str, int]] = {}
        self.jaw: dict[str, tuple[list[int], int]] = {}

    # --- anchors
    def mpv(self, k: int) -> np.ndarray:
        return self.v[self.mp[k]]

    def eye_centre(self, side: str) -> np.ndarray:
        return self.v[self.mp[MP[side]["eye"]]].mean(axis=0)

    # --- midline profile (the symmetry plane L = 0 runs along mesh edges, so every midline vertex and every point
    # on a midline edge lies exactly on the surface)
    def profile_window(self, s_lo: float, s_hi: float, *, anterior_of: float = -80.0) -> np.ndarray:
        m = self.midline
        sel = (self.v[m, 2] >= s_lo) & (self.v[m, 2] <= s_hi) & (self.v[m, 1] < anterior_of)
        return m[sel]

    def profile_most_anterior(self, s_lo: float, s_hi: float) -> int:
        w = self.profile_window(s_lo, s_hi)
        return int(w[np.argmin(self.v[w, 1])])

    def profile_deepest(self, a: np.ndarray, b: np.ndarray) -> int:
        """Midline vertex between heights of `a` and `b` lying farthest behind (posterior of) the chord a-b."""
        lo, hi = sorted((a[2], b[2]))
        w = self.profile_window(lo + 1e-6, hi - 1e-6)
        w = w[self.normals[w, 1] < 0]  # outer profile only (faces anterior), not the inner lip surfaces
        ab = (b - a)[1:]
        nrm = np.array([ab[1], -ab[0]])  # perpendicular in the (P, S) plane
        if nrm[0] < 0:
            nrm = -nrm  # pointing posterior (+P)
        depth = (self.v[w][:, 1:] - a[1:]) @ (nrm / np.linalg.norm(nrm))
        return int(w[np.argmax(depth)])

    def profile_at_height(self, s: float) -> np.ndarray:
        """The most anterior point of the midline profile at height `s` (on a midline edge)."""
        m = set(self.midline.tolist())
        coo = sparse.triu(self.graph).tocoo()
        best = None
        for i, j in zip(coo.row, coo.col, strict=True):
            if i in m and j in m:
                si, sj = self.v[i, 2], self.v[j, 2]
                if (si - s) * (sj - s) <= 0 and si != sj:
                    t = (s - si) / (sj - si)
                    p = self.v[i] + t * (self.v[j] - self.v[i])
                    if best is None or p[1] < best[1]:
                        best = p
        if best is None:
            raise RuntimeError(f"the midline profile does not reach S = {s:.1f} mm")
        best[0] = 0.0
        return best

    # --- rays
    def anterior_ray(self, l_mm: float, s_mm: float) -> np.ndarray:
        hit = self.rays.first_hit([l_mm, -400.0, s_mm], [0.0, 1.0, 0.0])
        if hit is None:
            raise RuntimeError(f"anterior ray at L={l_mm:.1f}, S={s_mm:.1f} misses the template")
        return hit

    def lateral_ray(self, side: str, p_mm: float, s_mm: float, *, skip_ears: np.ndarray | None = None) -> np.ndarray:
        sgn = SIGN[side]
        mask = None if skip_ears is None else ~skip_ears[self.f].any(axis=1)
        hit = self.rays.first_hit([sgn * 400.0, p_mm, s_mm], [-sgn, 0.0, 0.0], mask)
        if hit is None or hit[0] * sgn <= 0:
            raise RuntimeError(f"lateral ray ({side}) at P={p_mm:.1f}, S={s_mm:.1f} misses the {side} side")
        return hit

    def put(self, name: str, point: np.ndarray, rule: str, method: str, vertex: int | None = None) -> None:
        self.points[name] = np.asarray(point, float).copy()
        rec = {"rule": rule, "method": method}
        if vertex is not None:
            rec["vertex"] = int(vertex)
            rec["ict_vertex"] = int(self.ict_index[vertex])
        self.rules[name] = rec


def detect_ears(head: Head) -> tuple[np.ndarray, dict]:
    """Ear vertices: inside the side-view hull of the auricle's overhang, lateral of the head.

    The overhang is the set of face-material vertices that a ray from the symmetry plane outwards reaches only after
    crossing the head's skin (the helix rim, tragus and lobe stand off the head); its convex hull in the (P, S)
    plane, widened by 3 mm, outlines the auricle seen from the side.
    """
    v = head.v
    ears = np.zeros(len(v), bool)
    info = {}
    for side, sgn in SIGN.items():
        cand = np.flatnonzero(head.is_face_material & (sgn * v[:, 0] > 55.0))
        over = []
        for i in cand:
            hit = head.rays.first_hit([0.0, v[i, 1], v[i, 2]], [sgn, 0.0, 0.0])
            if hit is not None and sgn * hit[0] < sgn * v[i, 0] - 1.0:
                over.append(i)
        over = np.array(over)
        ps = v[over][:, 1:]
        hull = Delaunay(ps)
        outline = ps[np.unique(hull.convex_hull)]
        order = np.argsort(np.arctan2(*(outline - outline.mean(0)).T[::-1]))
        outline = np.vstack([outline[order], outline[order][:1]])
        lateral = head.is_face_material & (sgn * v[:, 0] > (sgn * v[over, 0]).min() - 8.0)
        inside = (hull.find_simplex(v[:, 1:]) >= 0) | (distance_to_polyline(v[:, 1:], outline) < 3.0)
        ears |= lateral & inside
        info[side] = {"overhang_vertices": int(len(over)), "min_lateral_mm": round(float((sgn * v[over, 0]).min()), 2)}
    return ears, info


def ear_canal(head: Head, ears: np.ndarray, side: str) -> tuple[int, int]:
    """(ear canal vertex, lowest ear vertex) on one side: the most medial ear vertex in the middle 40 % of the
    auricle's height (the floor of the concha at the meatus), and the lowest point of the lobe."""
    sgn = SIGN[side]
    e = np.flatnonzero(ears & (sgn * head.v[:, 0] > 0))
    lo, hi = head.v[e, 2].min(), head.v[e, 2].max()
    mid = e[(head.v[e, 2] > lo + 0.3 * (hi - lo)) & (head.v[e, 2] < lo + 0.7 * (hi - lo))]
    return int(mid[np.argmin(sgn * head.v[mid, 0])]), int(e[np.argmin(head.v[e, 2])])


def jaw_path(head: Head, side: str) -> tuple[list[int], int]:
    """The jaw line from the chin (Multi-PIE 8) along ICT's jawline to the ear, and its corner (gonion).

    The corner is the path vertex farthest from the chord chin -> upper end in the side view (P, S)."""
    path = shortest_path(head.graph, [int(head.mp[8]), *head.jawline[side]])
    ps = head.v[path][:, 1:]
    a, b = ps[0], ps[-1]
    ab = (b - a) / np.linalg.norm(b - a)
    dist = np.abs((ps - a) @ np.array([ab[1], -ab[0]]))
    return path, int(path[int(np.argmax(dist))])


def place_landmarks(head: Head, ears: np.ndarray) -> None:
    v = head.v
    mpv = head.mpv
    # ---------------------------------------------------------------- midline, skin-only (Farkas) and Multi-PIE
    prn = head.midline[np.argmin(v[head.midline, 1])]
    head.put("prn", v[prn], "most anterior (min P) vertex of the midline profile", "profile-extreme", prn)
    head.put("sn", mpv(33), "Multi-PIE 33 (nose bottom centre: columella-lip junction)", "multipie-vertex", head.mp[33])
    head.put("ls", mpv(51), "Multi-PIE 51 (upper vermilion line, midline)", "multipie-vertex", head.mp[51])
    head.put("li", mpv(57), "Multi-PIE 57 (lower vermilion line, midline)", "multipie-vertex", head.mp[57])
    sto_mid = 0.5 * (mpv(62) + mpv(66))
    sto = head.closest.query(sto_mid[None])[1][0]
    sto[0] = 0.0
    head.put("sto", sto, "midpoint of Multi-PIE 62 and 66 (inner lip contour, midline), snapped to the surface",
             "multipie-midpoint-snapped")  # fmt: skip
    head.put(
        "me", mpv(8), "Multi-PIE 8 (lowest point of the chin outline, frontal view)", "multipie-vertex", head.mp[8]
    )
    # ---------------------------------------------------------------- midline skin partners of skull landmarks
    brow_top = max(mpv(k)[2] for k in range(17, 27))
    g = head.profile_most_anterior(mpv(27)[2], brow_top + 5.0)
    head.put("g", v[g], "most anterior midline vertex between Multi-PIE 27 (nasal root) and 5 mm above the highest "
             "eyebrow point (17-26)", "profile-extreme", g)  # fmt: skip
    n = head.profile_deepest(v[g], v[prn])
    head.put("n", v[n], "deepest midline vertex behind the chord g-prn (the nasofrontal angle)", "profile-deepest", n)
    # Facial-thirds canon, as on the skull (scripts/place_vhf_landmarks.py): hairline-glabella = glabella-subnasale.
    s_tr = v[g, 2] + (v[g, 2] - head.points["sn"][2])
    mid = head.midline
    front_seam = mid[~head.is_face_material[mid] & (v[mid, 1] < 0) & (v[mid, 2] > v[n, 2])]
    seam_above_n = v[front_seam, 2].min() - v[n, 2]
    head.put("tr", head.profile_at_height(s_tr), "midline profile at the height S(g) + (S(g) - S(sn)): upper facial "
             "third = middle third (facial-thirds canon, the same rule as on the sample skull; the bald template has "
             f"no hairline, the ICT texture seam lies {seam_above_n:.0f} mm above n)", "profile-height")  # fmt: skip
    s_na = v[n, 2] + NASAL_BONE_FRACTION * (v[prn, 2] - v[n, 2])
    head.put("na", head.profile_at_height(s_na), f"nasal dorsum at {NASAL_BONE_FRACTION:.0%} of the height from n to "
             "prn (end of the nasal bones)", "profile-height")  # fmt: skip
    a = head.profile_deepest(head.points["sn"], head.points["ls"])
    head.put("a", v[a], "deepest midline vertex behind the chord sn-ls (soft-tissue A point, mid-philtrum)",
             "profile-deepest", a)  # fmt: skip
    head.put("sd", head.profile_at_height(0.5 * (head.points["ls"][2] + head.points["sto"][2])),
             "upper lip in the midline at half the height between ls and sto (in front of the upper incisor crowns; "
             "not on ls, which would coincide)", "profile-height")  # fmt: skip
    head.put("id", head.profile_at_height(0.5 * (head.points["sto"][2] + head.points["li"][2])),
             "lower lip in the midline at half the height between sto and li (in front of the lower incisor "
             "crowns; not on li)", "profile-height")  # fmt: skip
    b = head.profile_deepest(head.points["li"], head.points["me"])
    head.put("b", v[b], "deepest midline vertex behind the chord li-me (labiomental fold)", "profile-deepest", b)
    pog = head.profile_most_anterior(head.points["me"][2], v[b, 2])
    head.put("pog", v[pog], "most anterior midline vertex between b and me", "profile-extreme", pog)

    # ---------------------------------------------------------------- bilateral
    for side, sgn in SIGN.items():
        ids = MP[side]
        eye = head.eye_centre(side)
        ex, en, ch = mpv(ids["ex"]), mpv(ids["en"]), mpv(ids["ch"])
        head.put(f"en_{side}", en, f"Multi-PIE {ids['en']} (inner eye corner)", "multipie-vertex", head.mp[ids["en"]])
        head.put(f"ex_{side}", ex, f"Multi-PIE {ids['ex']} (outer eye corner)", "multipie-vertex", head.mp[ids["ex"]])
        head.put(f"ch_{side}", ch, f"Multi-PIE {ids['ch']} (mouth corner)", "multipie-vertex", head.mp[ids["ch"]])
        eye_txt = f"eye centre (mean of Multi-PIE {ids['eye'][0]}-{ids['eye'][-1]})"
        # Nose wing: the most lateral vertex of the ala between sn and prn heights whose normal faces laterally.
        sel = np.flatnonzero((v[:, 2] >= head.points["sn"][2]) & (v[:, 2] <= head.points["prn"][2])
                             & (sgn * v[:, 0] > 0) & (sgn * v[:, 0] < abs(ch[0])) & (v[:, 1] < -95.0)
                             & (sgn * head.normals[:, 0] > 0.5))  # fmt: skip
        al = int(sel[np.argmax(sgn * v[sel, 0])])
        head.put(f"al_{side}", v[al], "most lateral vertex between the heights of sn and prn, anterior of P = -95 mm, "
                 "medial of the mouth corner, whose normal faces laterally (n_L > 0.5): the alar contour",
                 "extreme-vertex", al)  # fmt: skip
        head.put(f"sci_{side}", head.anterior_ray(eye[0], eye[2] + ORBIT_HALF_HEIGHT_MM),
                 f"anterior ray at the {eye_txt} L, {ORBIT_HALF_HEIGHT_MM:g} mm above it (upper orbital margin of a "
                 "35 mm high orbit)", "anterior-ray")  # fmt: skip
        s_or = eye[2] - ORBIT_HALF_HEIGHT_MM
        head.put(f"or_{side}", head.anterior_ray(eye[0], s_or),
                 f"anterior ray at the {eye_txt} L, {ORBIT_HALF_HEIGHT_MM:g} mm below it (lower orbital margin)",
                 "anterior-ray")  # fmt: skip
        s_fe = 0.5 * (head.points["g"][2] + head.points["tr"][2])
        head.put(
            f"fe_{side}",
            head.anterior_ray(eye[0], s_fe),
            f"anterior ray at the {eye_txt} L, halfway between the heights of g and tr",
            "anterior-ray",
        )
        head.put(f"lo_{side}", head.anterior_ray(ex[0] + sgn * LO_LATERAL_MM, s_or - LO_BELOW_OR_MM),
                 f"anterior ray {LO_LATERAL_MM:g} mm lateral of ex, {LO_BELOW_OR_MM:g} mm below the height of or",
                 "anterior-ray")  # fmt: skip
        head.put(f"im_{side}", head.anterior_ray(0.5 * (eye[0] + ex[0]), s_or - IM_BELOW_OR_MM),
                 f"anterior ray midway between the eye centre and ex, {IM_BELOW_OR_MM:g} mm below the height of or",
                 "anterior-ray")  # fmt: skip
        canal, lobe = ear_canal(head, ears, side)
        head.ear_anchor[side] = {"canal": canal, "lobe": lobe}
        c = v[canal]
        head.put(f"zy_{side}", head.lateral_ray(side, 0.5 * (ex[1] + c[1]), 0.5 * (head.points[f"or_{side}"][2] + c[2]),
                 skip_ears=ears),
                 "lateral ray midway (P) between ex and the ear canal, on the line or - ear canal (Frankfort level)",
                 "lateral-ray")  # fmt: skip
        head.put(f"sg_{side}", head.lateral_ray(side, c[1] - SG_FORWARD_MM, c[2] + SG_ABOVE_MM, skip_ears=ears),
                 f"lateral ray {SG_FORWARD_MM:g} mm in front of and {SG_ABOVE_MM:g} mm above the ear canal (ears "
                 "ignored)", "lateral-ray")  # fmt: skip
        head.put(f"mp_{side}", head.lateral_ray(side, c[1] + MP_BEHIND_MM, v[lobe, 2], skip_ears=ears),
                 f"lateral ray {MP_BEHIND_MM:g} mm behind the ear canal at the height of the lowest ear-lobe point "
                 "(ears ignored)", "lateral-ray")  # fmt: skip
        path, go = jaw_path(head, side)
        head.jaw[side] = (path, go)
        head.put(f"go_{side}", v[go], "corner of the jaw line (chin, Multi-PIE 8, along ICT's jawline to the ear): the "
                 "vertex farthest from the chord of that line in the side view", "jaw-corner", go)  # fmt: skip
        s_occ = ch[2]
        p_m2 = ch[1] + MOLAR_FRACTION * (v[go, 1] - ch[1])
        p_ol = ch[1] + OL_FRACTION * (v[go, 1] - ch[1])
        head.put(f"spm2_{side}", head.lateral_ray(side, p_m2, s_occ + SPM2_ABOVE_OCCLUSAL_MM),
                 f"lateral ray {MOLAR_FRACTION:.0%} of the way (P) from ch to go, {SPM2_ABOVE_OCCLUSAL_MM:g} mm above "
                 "the occlusal level (height of ch)", "lateral-ray")  # fmt: skip
        head.put(f"ol_{side}", head.lateral_ray(side, p_ol, s_occ),
                 f"lateral ray {OL_FRACTION:.0%} of the way (P) from ch to go at the occlusal level (height of ch)",
                 "lateral-ray")  # fmt: skip
        s_border = jaw_border_height(head, side, p_m2)
        head.put(f"sbm2_{side}", head.lateral_ray(side, p_m2, 0.5 * (s_occ + s_border)),
                 f"lateral ray {MOLAR_FRACTION:.0%} of the way (P) from ch to go, halfway between the occlusal level "
                 "and the jaw line below", "lateral-ray")  # fmt: skip


def jaw_border_height(head: Head, side: str, p_mm: np.ndarray | float) -> np.ndarray:
    """Height S of the jaw line at anterior-posterior position `p_mm`: linear between the chin (Multi-PIE 8), the ICT
    jawline points in front of the gonion and the gonion; constant beyond the ends."""
    _, go = head.jaw[side]
    chain = [int(head.mp[8]), *head.jawline[side]]
    seg = np.array([i for i in chain if head.v[i, 1] < head.v[go, 1]] + [go])
    order = np.argsort(head.v[seg, 1])
    return np.interp(p_mm, head.v[seg[order], 1], head.v[seg[order], 2])


def nose_polygon(head: Head) -> np.ndarray:
    """Closed frontal (L, S) outline of the nose: nasal root, inner eye corners, alae, alar bases, subnasale."""
    pts = head.points
    left = [(6.0, pts["n"][2]), (0.6 * pts["en_L"][0], pts["en_L"][2]),
            (pts["al_L"][0] + 1.0, pts["al_L"][2] + 3.0), (pts["al_L"][0] + 0.5, pts["al_L"][2] - 3.0),
            (head.mpv(35)[0], head.mpv(35)[2] - 2.0)]  # fmt: skip
    right = [(-x, s) for x, s in left]
    loop = [(0.0, pts["n"][2] + 2.0), *left, (0.0, pts["sn"][2] - 1.0), *right[::-1]]
    return np.array(loop)


def label_regions(head: Head, ears: np.ndarray) -> tuple[np.ndarray, dict]:
    """(V,) int8 region code per vertex and the rule of each region (later rules override earlier ones)."""
    v, pts = head.v, head.points
    region = np.full(len(v), CODE["face"], np.int8)
    rules = {"face": "every ICT M_Face vertex (0-9408) not in another region"}
    front = head.is_face_material & (v[:, 1] < -60.0)

    eyelids = np.zeros(len(v), bool)
    brows = np.zeros(len(v), bool)
    for side in ("R", "L"):
        ids = MP[side]
        p_ex = pts[f"ex_{side}"][1]
        eye = np.array([head.mpv(k)[[0, 2]] for k in ids["eye"]])
        centre = eye.mean(axis=0)
        grown = []
        for p in eye:
            d = p - centre
            grown.append(p + ([0.0, 9.0] if d[1] > 0.5 else [0.0, -6.0] if d[1] < -0.5 else [np.sign(d[0]) * 3.0, 0.0]))
        eyelids |= front & point_in_polygon(v[:, [0, 2]], np.array(grown)) & (v[:, 1] < p_ex + 10.0)
        top = np.array([head.mpv(k)[[0, 2]] for k in ids["brow"]])
        top = top[np.argsort(np.abs(top[:, 0]))]  # medial -> lateral
        drop = np.linspace(10.0, 6.0, len(top))
        poly = np.vstack([top + [0.0, 1.5], (top - np.c_[np.zeros_like(drop), drop])[::-1]])
        brows |= front & point_in_polygon(v[:, [0, 2]], poly) & (v[:, 1] < p_ex + 10.0)
    rules["eyelids"] = (
        "inside the Multi-PIE eye contour (36-41, 42-47) widened 9 mm up (upper lid), 6 mm down "
        "(lower lid) and 3 mm outwards at the corners, frontal view, anterior of P(ex) + 10 mm"
    )
    rules["eyebrows"] = (
        "between the Multi-PIE eyebrow contour (17-21, 22-26: the upper edge) raised 1.5 mm and a line "
        "10 mm (medial end) to 6 mm (lateral end) below it, frontal view, anterior of P(ex) + 10 mm"
    )
    nose = front & point_in_polygon(v[:, [0, 2]], nose_polygon(head)) & (v[:, 1] < pts["al_L"][1] + 6.0)
    rules["nose"] = (
        "inside the frontal outline n + 2 mm, (±6 mm, S(n)), (0.6 L(en), S(en)), al + 1 mm at +3 mm and "
        "+0.5 mm at -3 mm, alar base (Multi-PIE 31/35) - 2 mm, sn - 1 mm; anterior of P(al) + 6 mm"
    )
    lip_poly = np.array([head.mpv(k)[[0, 2]] for k in range(48, 60)])
    on_contour = distance_to_polyline(v[:, [0, 2]], np.vstack([lip_poly, lip_poly[:1]])) < 1.0
    lips = front & (point_in_polygon(v[:, [0, 2]], lip_poly) | on_contour) & (v[:, 1] < pts["ch_L"][1] + 15.0)
    rules["lips"] = (
        "inside or within 1 mm of the outer lip contour Multi-PIE 48-59 in the frontal view (vermilion "
        "and the inner lip surfaces), anterior of P(ch) + 15 mm"
    )
    rules["ears"] = (
        "M_Face vertices inside the side-view (P, S) convex hull, widened by 3 mm, of the auricle's "
        "overhang (vertices a ray from the symmetry plane outwards reaches only after crossing the "
        "head), and at most 8 mm medial of the overhang"
    )
    # Neck: below the jaw line in front of the gonion, below the gonion's height behind it (the nape line).
    s_jaw = np.minimum(jaw_border_height(head, "L", v[:, 1]), jaw_border_height(head, "R", v[:, 1]))
    neck = v[:, 2] < s_jaw
    rules["neck"] = (
        "below the jaw line seen from the side (Multi-PIE 8 along ICT's jawline to go, then the height "
        "of go towards the back: the nape)"
    )
    scalp = ~head.is_face_material & ~neck
    rules["scalp"] = "ICT material M_BackHead (vertices 9409-11247) above the neck line"
    for name, mask in (("eyelids", eyelids), ("eyebrows", brows), ("nose", nose), ("lips", lips), ("ears", ears),
                       ("scalp", scalp), ("neck", neck)):  # fmt: skip
        region[mask] = CODE[name]
    return region, rules


# ------------------------------------------------------------------------------------------------------------- build
@dataclass
class Built:
    arrays: dict[str, np.ndarray]
    info: dict
    landmarks: LandmarkSet
    head: Head


def build(source: Path) -> Built:
    """Convert the ICT model in `source` into the template arrays, metadata and landmarks (nothing is written)."""
    source = Path(source)
    missing = [f for f in SOURCE_FILES if not (source / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{source}: missing {', '.join(missing)} (the ICT Face Model Light folder)")
    neutral = read_obj(source / "generic_neutral_mesh.obj")
    mp_json = json.loads((source / "landmarks_from_readme.json").read_text())
    ranges = json.loads((source / "vertex_indices.json").read_text())  # read for the record (hash) and a sanity check
    if "expressions" not in ranges:
        raise ValueError(f"{source / 'vertex_indices.json'}: not the ICT vertex index file")

    # --- skin selection, triangles, compaction
    keep = [k for k, poly in enumerate(neutral.polygons) if max(poly) < SKIN_VERTEX_END]
    polys = [neutral.polygons[k] for k in keep]
    if any(len(p) not in (3, 4) for p in polys):
        raise ValueError("skin polygons must be triangles or quads")
    tri_ict, tri_uv_ict = triangulate(polys, [neutral.polygon_uv[k] for k in keep])
    used, faces = np.unique(tri_ict, return_inverse=True)
    faces = faces.reshape(-1, 3).astype(np.int32)
    used_uv, face_uv = np.unique(tri_uv_ict, return_inverse=True)
    face_uv = face_uv.reshape(-1, 3).astype(np.int32)
    if used_uv.min() < 0:
        raise ValueError("a skin polygon corner has no UV")
    vertices = neutral.positions[used] @ ICT_TO_LPS.T
    uv = neutral.uv[used_uv].astype(np.float32)
    ict_index = used.astype(np.int32)
    remap = {int(i): k for k, i in enumerate(used)}
    materials = sorted({neutral.materials[k] for k in keep})

    # --- left/right check (Multi-PIE 68: 36-41 right eye, 42-47 left eye, 48 right / 54 left mouth corner)
    mp68 = [remap[i] for i in mp_json["multi_pie_68"]]
    left_eye = vertices[mp68[42:48], 0].mean()
    right_eye = vertices[mp68[36:42], 0].mean()
    if not (left_eye > right_eye and vertices[mp68[54], 0] > vertices[mp68[48], 0]):
        raise RuntimeError("the ICT model came out mirrored: the subject's left eye has the smaller L")

    # --- expressions (same topology; displacements in LPS mm)
    deltas, expr_info = {}, {}
    for name in EXPRESSIONS:
        e = read_obj(source / f"{name}.obj")
        if e.positions.shape != neutral.positions.shape or e.polygons != neutral.polygons:
            raise ValueError(f"{name}.obj does not share the neutral mesh's topology")
        d = (e.positions[used] - neutral.positions[used]) @ ICT_TO_LPS.T
        deltas[f"delta_{name}"] = d.astype(np.float32)
        norm = np.linalg.norm(d, axis=1)
        moved = norm > 0.1
        expr_info[name] = {"max_displacement_mm": round(float(norm.max()), 2),
                           "vertices_moved_over_0.1mm": int(moved.sum()),
                           "mean_L_of_moved_vertices_mm": round(float(vertices[moved, 0].mean()), 2)}  # fmt: skip
    smile_ok = (expr_info["mouthSmile_L"]["mean_L_of_moved_vertices_mm"] > 0
                > expr_info["mouthSmile_R"]["mean_L_of_moved_vertices_mm"])  # fmt: skip
    blink_ok = (expr_info["eyeBlink_L"]["mean_L_of_moved_vertices_mm"] > 0
                > expr_info["eyeBlink_R"]["mean_L_of_moved_vertices_mm"])  # fmt: skip

    # --- symmetry: the mirror partner of each vertex
    tree = cKDTree(vertices)
    mirror_dist, mirror = tree.query(vertices * [-1.0, 1.0, 1.0])
    mirror = mirror.astype(np.int32)

    # ICT's jawlines substitute Multi-PIE 0-7 (right: ear -> chin) and 9-16 (left: chin -> ear); run both chin -> ear.
    jaw = {"R": [remap[i] for i in mp_json["right_jawline"]][::-1], "L": [remap[i] for i in mp_json["left_jawline"]]}
    for side, chain in jaw.items():
        chin = vertices[mp68[8]]
        if np.linalg.norm(vertices[chain[0]] - chin) > np.linalg.norm(vertices[chain[-1]] - chin):
            raise ValueError(f"ICT {side} jawline does not run from the chin to the ear as expected")
    head = Head(vertices, faces.astype(np.int64), ict_index < FACE_VERTEX_END, np.array(mp68), jaw, ict_index)
    ears, ear_info = detect_ears(head)
    place_landmarks(head, ears)
    region, region_rules = label_regions(head, ears)

    # --- landmarks in catalogue order
    catalogue = load_catalogue()
    names = list(catalogue)
    lm_points = np.array([head.points[k] for k in names])
    dist = head.closest.query(lm_points)[0]
    for k, d in zip(names, dist, strict=True):
        head.rules[k]["surface_distance_mm"] = round(float(d), 4)
    landmarks = LandmarkSet(names, lm_points, ["defined"] * len(names), [catalogue[k].name for k in names])
    mirror_err = {}
    for k in names:
        if k.endswith("_L"):
            base = k[:-2]
            mirror_err[base] = round(float(np.linalg.norm(head.points[k] - head.points[base + "_R"] * [-1, 1, 1])), 4)
    midline_l = {k: round(float(abs(head.points[k][0])), 4) for k in names if catalogue[k].side == "midline"}

    sizes = {REGIONS[c]: int((region == c).sum()) for c in REGIONS}
    arrays = {
        "vertices_lps": vertices.astype(np.float64),
        "faces": faces,
        "uv": uv,
        "face_uv": face_uv,
        "region": region,
        "ict_index": ict_index,
        "mirror_index": mirror,
        **deltas,
    }
    hashes = {f: sha256(source / f) for f in SOURCE_FILES}
    info = {
        "name": "facerecon template head: skin of the ICT Face Model Light",
        "version": TEMPLATE_VERSION,
        "frame": "LPS",
        "units": "mm",
        "counts": {"vertices": int(len(vertices)), "faces": int(len(faces)), "uv": int(len(uv))},
        "source": {
            "name": "ICT Face Model Light (ICT-FaceKit), generic neutral mesh",
            "url": "https://github.com/ICT-VGL/ICT-FaceKit",
            "license": "MIT, (c) 2020 USC Institute for Creative Technologies (LICENSE)",
            "sha256": hashes,
        },
        "conversion": {
            "skin_selection": f"OBJ polygons whose vertices are all < {SKIN_VERTEX_END} (face 0-9408, head and neck "
            f"9409-11247): materials {materials}; mouth socket, eye sockets, gums, tongue, teeth, "
            "eyeballs, lacrimal fluid, eye blend/occlusion and eyelashes dropped",
            "triangulation": "every quad (a, b, c, d) -> (a, b, c), (a, c, d), in OBJ order; winding kept "
            "(counter-clockwise seen from outside)",
            "vertices": "unused vertices dropped; `ict_index` maps each vertex to its 0-based ICT vertex number",
            "uv": "OBJ vt values unchanged (U spans tiles 0-2 as in the ICT layout: face in 0-1, scalp and neck in "
            "1-2; V up); `face_uv` gives the per-corner row of `uv`, so seams are kept",
            "axes": "L = 10 x, P = -10 z, S = 10 y (ICT: cm, y up, +z anterior); a proper rotation (det +1) times 10, "
            "origin kept (ICT origin, in mm)",
            "left_right_check": {
                "rule": "the subject's left eye (Multi-PIE 42-47) and left mouth corner (54) must have the larger L",
                "mean_L_left_eye_mm": round(float(left_eye), 2),
                "mean_L_right_eye_mm": round(float(right_eye), 2),
                "L_mouth_corner_54_mm": round(float(vertices[mp68[54], 0]), 2),
                "L_mouth_corner_48_mm": round(float(vertices[mp68[48], 0]), 2),
                "expressions_agree": bool(smile_ok and blink_ok),
                "result": "not mirrored: ICT +x is the subject's left",
            },
        },
        "symmetry": {
            "plane": "L = 0 (ICT x = 0)",
            "midline_vertices": int(len(head.midline)),
            "max_mirror_mismatch_mm": round(float(mirror_dist.max()), 4),
            "mirror_index": "npz `mirror_index`: the vertex nearest to each vertex's mirror image",
        },
        "regions": {
            "codes": {str(c): n for c, n in REGIONS.items()},
            "sizes": sizes,
            "rules": region_rules,
            "ears": ear_info,
        },  # fmt: skip
        "expressions": {
            "names": list(EXPRESSIONS),
            "arrays": "npz `delta_<name>`: (V, 3) float32 displacement in LPS mm, vertex = neutral + weight * delta",
            "stats": expr_info,
        },  # fmt: skip
        "landmarks": {
            "file": "skin_landmarks.mrk.json",
            "catalogue": "resources/landmarks/catalogue.csv",
            "count": len(names),
            "rules": {k: head.rules[k] for k in names},
            "constants": {
                "orbit_half_height_mm": ORBIT_HALF_HEIGHT_MM,
                "nasal_bone_fraction": NASAL_BONE_FRACTION,
                "lo_lateral_of_ex_mm": LO_LATERAL_MM,
                "lo_below_or_mm": LO_BELOW_OR_MM,
                "im_below_or_mm": IM_BELOW_OR_MM,
                "spm2_above_occlusal_mm": SPM2_ABOVE_OCCLUSAL_MM,
                "molar_fraction_ch_to_go": MOLAR_FRACTION,
                "ol_fraction_ch_to_go": OL_FRACTION,
                "sg_forward_of_canal_mm": SG_FORWARD_MM,
                "sg_above_canal_mm": SG_ABOVE_MM,
                "mp_behind_canal_mm": MP_BEHIND_MM,
            },
            "mirror_error_mm": mirror_err,
            "midline_abs_L_mm": midline_l,
            "ear_anchors": {s: {k: int(i) for k, i in a.items()} for s, a in head.ear_anchor.items()},
        },
        "files": {"ict_head_skin.npz": sorted(arrays)},
        "build": {"script": "scripts/build_template.py", "command": "python scripts/build_template.py"},
    }
    return Built(arrays, info, landmarks, head)


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def write(built: Built, out: Path, source: Path) -> None:
    """Write the template folder `out` (created if missing; files replaced atomically)."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "ict_head_skin.npz", [npz_bytes(built.arrays)])
    atomic_write_bytes(out / "template.json", [(json.dumps(built.info, indent=1) + "\n").encode()])
    write_markups(built.landmarks, out / "skin_landmarks.mrk.json", name="template skin landmarks",
                  provenance={"template_version": TEMPLATE_VERSION, "frame": "LPS", "units": "mm",
                              "rules": "template.json -> landmarks.rules",
                              "source_sha256": built.info["source"]["sha256"]["generic_neutral_mesh.obj"]})  # fmt: skip
    shutil.copyfile(source / "LICENSE", out / "LICENSE")
    atomic_write_bytes(out / "CREDIT.md", [CREDIT.format(version=TEMPLATE_VERSION, **built.info["counts"]).encode()])


CREDIT = """# Template head: skin of the ICT Face Model Light

`ict_head_skin.npz`, `template.json` and `skin_landmarks.mrk.json` are derived from the generic neutral mesh and
five expression shapes of the **ICT Face Model Light** (ICT-FaceKit, https://github.com/ICT-VGL/ICT-FaceKit),
Copyright (c) 2020 USC Institute for Creative Technologies, released under the MIT License (`LICENSE`, which must
accompany any copy or derivative).

Template version {version}, built by `scripts/build_template.py` from `../shared/data/template-ict-head`
(SHA-256 of every source file in `template.json`).

What was changed:
- kept only the skin (face, scalp, ears and neck: ICT vertices 0-11247); dropped the mouth socket, eye sockets,
  gums, tongue, teeth, eyeballs, lacrimal fluid, eye blend/occlusion meshes and eyelashes;
- split every quad into two triangles; dropped unused vertices ({vertices} vertices, {faces} triangles, {uv} UVs
  kept, per-corner UV indices so seams survive);
- converted centimetres to millimetres and ICT's axes (y up, +z anterior) to the patient LPS frame
  (L = x, P = -z, S = y);
- stored the jawOpen, mouthSmile_L/R and eyeBlink_L/R shapes as per-vertex displacements;
- added region labels (face, lips, eyebrows, nose, scalp, neck, eyelids, ears) and 47 named skin landmarks placed
  by the geometric rules listed in `template.json` (see also `docs/template/README.md`).

`ict_identity.npz` and `face_model.json` (the face prior) are the model's 100 PCA identity modes
(`identityNNN.obj - neutral`, from `../shared/data/ict-face-model/ict_face_model_light.npz`, same licence) on the
template's vertices, in LPS mm, stored as float16; built by `scripts/build_face_model.py` (source SHA-256 in
`face_model.json`). `ict_expressions.npz` and `expressions.json` are the model's 55 expression blendshapes that
move the skin (`NAME.obj - neutral`; the pupils' dilation left out) on the same vertices, with upstream's FACS
table (`facs.csv`), built by the same script.
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", type=Path, default=DEFAULT_SOURCE, help="ICT Face Model Light folder")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: resources/template)")
    ap.add_argument("--docs", type=Path, default=None, help="also render the landmark/region pictures into DIR")
    args = ap.parse_args(argv)
    source = args.source.resolve()
    built = build(source)
    write(built, args.out, source)
    info = built.info
    print(f"template {TEMPLATE_VERSION}: {info['counts']['vertices']} vertices, {info['counts']['faces']} triangles "
          f"-> {args.out}")  # fmt: skip
    print("regions:", ", ".join(f"{k} {n}" for k, n in info["regions"]["sizes"].items()))
    print("mirror error (mm):", ", ".join(f"{k} {e:.3f}" for k, e in info["landmarks"]["mirror_error_mm"].items()))
    if args.docs is not None:
        render_docs(built, args.docs)
    return 0


# ------------------------------------------------------------------------------------------------------- pictures
REGION_RGB = {"face": (0.93, 0.76, 0.65), "lips": (0.80, 0.20, 0.25), "eyebrows": (0.35, 0.22, 0.10),
              "nose": (0.98, 0.60, 0.20), "scalp": (0.45, 0.50, 0.62), "neck": (0.55, 0.78, 0.50),
              "eyelids": (0.62, 0.42, 0.80), "ears": (0.95, 0.85, 0.25)}  # fmt: skip

#: Picture name -> panels (title, camera direction in LPS from the focus, focus, half-height of the view in mm).
PICTURES = {
    "front": [("front", (0, -1, 0), (0, -60, 10), 125)],
    "left": [("left side", (1, 0, 0), (0, -40, 0), 125)],
    "right": [("right side", (-1, 0, 0), (0, -40, 0), 125)],
    "oblique": [("oblique, from the front left", (0.65, -0.75, 0.12), (0, -50, 0), 120)],
    "closeup_eyes_nose": [
        ("eyes and nose, front", (0, -1, 0), (0, -100, 25), 52),
        ("eyes and nose, from the left", (0.55, -0.8, 0.1), (0, -95, 20), 55),
        ("nose profile, left", (1, 0, 0), (0, -105, 25), 50),
    ],
    "closeup_mouth_chin": [
        ("mouth and chin, front", (0, -1, 0), (0, -105, -45), 45),
        ("mouth and chin, from the left", (0.6, -0.8, 0.0), (0, -95, -45), 48),
        ("lip and chin profile, left", (1, 0, 0), (0, -105, -40), 42),
    ],
    "closeup_side_left": [("cheek, jaw and ear, left", (1, 0, 0), (55, -45, -15), 62)],
}


def render_docs(built: Built, docs: Path) -> list[Path]:
    """Render the landmark and region pictures of `built` into `docs` (PNG) and return their paths."""
    import pyvista as pv

    from facerecon.render import offscreen_plotter, to_pyvista, write_png

    docs.mkdir(parents=True, exist_ok=True)
    head, lms = built.head, built.landmarks
    catalogue = load_catalogue()
    poly = to_pyvista(head.mesh)
    out = []

    def camera(plotter, direction, focus, half):
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        focus = np.asarray(focus, float)
        dist = half / np.tan(np.radians(15.0))
        plotter.camera.focal_point = focus.tolist()
        plotter.camera.position = (focus + d * dist).tolist()
        plotter.camera.up = (0.0, 0.0, 1.0)
        plotter.camera.view_angle = 30.0
        plotter.reset_camera_clipping_range()
        return focus + d * dist

    def visible(point, eye, radius):
        """Whether the top of the landmark's sphere (along the surface normal or towards the camera) sees the camera."""
        face = head.closest.query(point[None])[2]
        toward = (eye - point) / np.linalg.norm(eye - point)
        for start in (point + radius * head.mesh.face_normals()[face[0]], point + radius * toward):
            to_eye = eye - start
            hit = head.rays.first_hit(start, to_eye)
            if hit is None or np.linalg.norm(hit - start) > np.linalg.norm(to_eye):
                return True
        return False

    def landmark_panel(plotter, title, direction, focus, half, midline_side):
        plotter.set_background("white")
        plotter.add_mesh(poly, color=REGION_RGB["face"], smooth_shading=True, specular=0.15)
        eye = camera(plotter, direction, focus, half)
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        right = np.cross(-d, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        radius = max(0.9, half / 60.0)
        groups: dict[int, tuple[list, list]] = {1: ([], []), -1: ([], [])}
        spheres = {"skull_skin": [], "skin": []}
        for name, p in zip(lms.names, lms.points_lps, strict=True):
            if not visible(p, eye, radius):
                continue
            spheres[catalogue[name].kind].append(pv.Sphere(radius=radius, center=p, theta_resolution=16,
                                                           phi_resolution=16))  # fmt: skip
            if catalogue[name].side == "midline":
                side = midline_side
            else:
                side = 1 if (p - np.asarray(focus)) @ right >= 0 else -1
            groups[side][0].append(p + right * side * 1.6 * radius)
            groups[side][1].append(name)
        for kind, color in (("skull_skin", "#1f5fd6"), ("skin", "#16a34a")):
            if spheres[kind]:
                plotter.add_mesh(pv.merge(spheres[kind]), color=color, smooth_shading=True)
        for side, (anchors, labels) in groups.items():
            for anchor, label in zip(anchors, labels, strict=True):
                # one call per label: a shared label mapper would drop labels that overlap others
                plotter.add_point_labels(anchor[None], [label], font_size=13 if half < 70 else 11, text_color="black",
                                         shape=None, show_points=False, always_visible=True,
                                         justification_horizontal="left" if side > 0 else "right",
                                         justification_vertical="center")  # fmt: skip
        plotter.add_text(title, font_size=10, color="black", position="upper_left")

    for pic, panels in PICTURES.items():
        size = (900 * len(panels), 900)
        plotter = offscreen_plotter((1, len(panels)), size)
        try:
            for col, (title, direction, focus, half) in enumerate(panels):
                plotter.subplot(0, col)
                # midline labels go to the right in front views and in front of the face in side views
                anterior_on_right = np.cross(-np.asarray(direction, float), [0, 0, 1.0]) @ [0, -1.0, 0] > 0.3
                landmark_panel(
                    plotter, title, direction, focus, half, 1 if anterior_on_right or direction[0] == 0 else -1
                )
            if len(panels) == 1:
                plotter.subplot(0, 0)
                plotter.add_text("blue: skin partners of skull landmarks, green: skin-only landmarks", font_size=9,
                                 color="black", position="lower_left")  # fmt: skip
            image = plotter.screenshot(return_img=True)
        finally:
            plotter.close()
        path = docs / f"{pic}.png"
        write_png(image, path)
        out.append(path)

    # regions
    rgb = np.array([REGION_RGB[REGIONS[int(c)]] for c in built.arrays["region"]])
    poly_r = poly.copy()
    poly_r.point_data["rgb"] = (rgb * 255).astype(np.uint8)
    views = [("front", (0, -1, 0), (0, -60, 0), 130), ("left", (1, 0, 0), (0, -20, -10), 135),
             ("back, from the right", (-0.6, 0.8, 0.1), (0, 0, 0), 135)]  # fmt: skip
    plotter = offscreen_plotter((1, 3), (2400, 900))
    try:
        for col, (title, direction, focus, half) in enumerate(views):
            plotter.subplot(0, col)
            plotter.set_background("white")
            plotter.add_mesh(poly_r, scalars="rgb", rgb=True, smooth_shading=True, specular=0.1)
            camera(plotter, direction, focus, half)
            plotter.add_text(title, font_size=10, color="black", position="upper_left")
        plotter.subplot(0, 0)
        sizes = built.info["regions"]["sizes"]
        # legend: black text drawn by VTK, colour swatches painted into the image (VTK's legend box colours the text)
        rows = [(20 + 30 * (len(REGIONS) - 1 - k), code, name) for k, (code, name) in enumerate(REGIONS.items())]
        for y, code, name in rows:
            plotter.add_text(f"{code} {name} ({sizes[name]} vertices)", position=(52, y), font_size=11, color="black")
        image = plotter.screenshot(return_img=True).copy()
    finally:
        plotter.close()
    height = image.shape[0]
    for y, _, name in rows:
        image[height - y - 22 : height - y - 2, 20:44, :3] = (np.array(REGION_RGB[name]) * 255).astype(np.uint8)
    write_png(image, docs / "regions.png")
    out.append(docs / "regions.png")
    atomic_write_bytes(docs / "README.md", [docs_readme(built).encode("utf-8")])
    out.append(docs / "README.md")
    return out


PICTURE_CAPTIONS = {
    "front": "front view, all landmarks visible from the front",
    "left": "left side (patient's left, +L)",
    "right": "right side (patient's right, -L)",
    "oblique": "oblique from the front left",
    "closeup_eyes_nose": "eyes and nose: front, front-left and left profile (g, n, na, prn, en, ex, sci, or, al ...)",
    "closeup_mouth_chin": "mouth and chin: front, front-left and left profile (sn, a, ls, sd, sto, id, li, b, pog, me, "
    "ch)",
    "closeup_side_left": "cheek, jaw and ear from the left (zy, sg, mp, go, spm2, ol, sbm2, lo, im)",
    "regions": "region labels (front, left, back) with their codes and sizes",
}


def docs_readme(built: Built) -> str:
    """docs/template/README.md: the pictures and every placement rule (written from the build's own records)."""
    info, catalogue = built.info, load_catalogue()
    lines = [
        "# Template head: landmarks and regions",
        "",
        f"Template `{info['version']}` (`resources/template/`): the skin of the ICT Face Model Light (MIT, (c) 2020 "
        f"USC ICT), {info['counts']['vertices']} vertices, {info['counts']['faces']} triangles, LPS millimetres. "
        "Built and "
        "rendered by",
        "",
        "```sh",
        "python scripts/build_template.py --docs docs/template",
        "```",
        "",
        "Blue spheres: skin partners of the 38 skull landmarks (where the tissue-depth vector from the skull landmark "
        "reaches the skin); green: the 9 skin-only landmarks (Farkas). Only landmarks visible from the camera are "
        "drawn.",
        "",
        "## Pictures",
        "",
    ]
    for name, caption in PICTURE_CAPTIONS.items():
        lines += [f"- `{name}.png` - {caption}", "", f"  ![{caption}]({name}.png)", ""]
    conv = info["conversion"]["left_right_check"]
    lines += [
        "## Frame and left/right",
        "",
        f"Conversion: {info['conversion']['axes']}. Check: in the 68-point convention "
        f"Multi-PIE 36-41 is the subject's right eye and 42-47 the left. After conversion the left eye has mean "
        f"L = {conv['mean_L_left_eye_mm']} mm and the right eye {conv['mean_L_right_eye_mm']} mm, mouth corner 54 "
        f"L = {conv['L_mouth_corner_54_mm']} mm and 48 {conv['L_mouth_corner_48_mm']} mm; the ARKit-named shapes "
        "mouthSmile_L and eyeBlink_L move vertices on the +L side. So the data is not mirrored and the mapping is a "
        "proper rotation.",
        "",
        f"The mesh is mirror-symmetric about L = 0 to {info['symmetry']['max_mirror_mismatch_mm']} mm. Bilateral "
        "landmarks are placed by the same rule on each side; |p_L - mirror(p_R)| per pair (mm): "
        + ", ".join(f"{k} {e:.3f}" for k, e in info["landmarks"]["mirror_error_mm"].items())
        + ".",
        "",
        "## Regions",
        "",
        "| code | region | vertices | rule |",
        "|---|---|---|---|",
    ]
    rules = info["regions"]["rules"]
    for code, name in info["regions"]["codes"].items():
        lines.append(f"| {code} | {name} | {info['regions']['sizes'][name]} | {rules[name]} |")
    lines += [
        "",
        "Later rules override earlier ones in the order eyelids, eyebrows, nose, lips, ears, scalp, neck; the rest "
        "of the ICT face material is `face`.",
        "",
        "## Landmark placement rules",
        "",
        "Midline landmarks lie on the symmetry plane L = 0, which runs along mesh edges (the *midline profile*). "
        '"Deepest behind the chord" means the profile vertex farthest posterior of the straight line between '
        "the two named points, in the side view. Rays are cast from outside along +P (anterior ray) or towards the "
        "midline along L (lateral ray); the first hit is the landmark. Every landmark lies on the surface "
        "(distance column).",
        "",
        "| id | name | kind | method | rule | ICT vertex | distance to surface (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, rec in info["landmarks"]["rules"].items():
        e = catalogue[k]
        lines.append(f"| `{k}` | {e.name} | {e.kind} | {rec['method']} | {rec['rule']} | {rec.get('ict_vertex', '')} "
                     f"| {rec['surface_distance_mm']:.3f} |")  # fmt: skip
    lines += [
        "",
        "## Judgement calls",
        "",
        '- The template is bald: `tr` ("at the hairline") uses the neoclassical canon (forehead height = nose '
        "height), not the ICT texture seam between the face and back-of-head materials, which lies far higher on the "
        "crown (see the rule text).",
        "- `g`: the template's forehead is nearly flat (the profile varies by < 1 mm in depth over 15 mm of height), "
        "so the most prominent point is weakly defined in height; the search window is limited to the eyebrow level.",
        "- `sd` and `id` would coincide with `ls` and `li` if put on the vermilion borders (the paper's lip guides "
        "move their targets there later); they sit halfway between the vermilion line and the stomion, in front of "
        "the incisor crowns, so no two landmarks coincide (the warp would be singular).",
        "- `me` is Multi-PIE 8, the lowest point of the chin outline seen from the front; the chin's underside runs "
        "on into the neck, so there is no lowest point in the profile itself.",
        "- `go`: Multi-PIE 0-16 are the frontal face outline and lie on the cheeks of the 3-D model, not on the "
        "mandible; the gonion is the corner of ICT's own jawline vertices (which substitute Multi-PIE 0-7 / 9-16).",
        "- `sci`, `or`, `lo`, `im` assume a 35 mm high orbit centred on the eye fissure; `spm2`, `ol`, `sbm2` put the "
        "second molars 35 % of the way from the mouth corner to the gonion and the occlusal plane at the mouth "
        "corners; `zy`, `sg`, `mp` are placed from the ear canal, taken as the deepest concha vertex in the middle "
        "of the auricle's height. These skin points have no Farkas definition (Kähler et al.: \"we placed the "
        'corresponding skin markers using our own judgment"); the constants are at the top of the build script and '
        "in `template.json`.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
