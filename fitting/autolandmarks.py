"""Automatic skull landmarks: orientation, registration of the reference skull, rules on the oriented skull.

Method
------
1. **Registration** of the landmarked reference skull (:mod:`facerecon.fitting.skull_atlas`) onto the CT's skull
   surface, articulated: the cranium by a similarity (scale, rotation, translation; trimmed two-way ICP from a few
   starting poses), the mandible by its own rigid motion at the cranium's scale, started from a few openings about
   the jaw hinge (the mouth may be open), then a smooth non-rigid field per part
   (:func:`facerecon.fitting.register.nonrigid`). Correspondences are trimmed and must agree
   in normal direction, so extra bone (cervical spine, wires that survived extraction) and missing bone (a scan that
   stops above the vertex, lost teeth) do not drag the fit.
2. **Transfer**: every reference landmark is carried by its part's motion and field and snapped to the closest point
   of the skull surface.
3. **Orientation**: the midsagittal plane of the cranium by mirror ICP
   (:func:`~facerecon.fitting.register.symmetry_plane`), the mandible's own, and the Frankfort horizontal
   through the transferred porions and the orbitales; reported as the rotation from the scanner axes to the head
   axes.
4. **Rules** that the catalogue definitions make geometric are then applied in that frame to the skull surface itself:
   glabella and pogonion (most anterior on the midline profile), menton (lowest), nasion and supramentale (deepest
   point of the midline profile between their neighbours), zygion (most lateral on the arch). The other landmarks
   keep the registration's point.
5. **Confidence** per landmark from how well the reference surface around it found a partner (coverage within 15 mm
   and the residual there), how far it had to be snapped, and for rule landmarks whether the extreme lies inside its
   search window. A landmark whose surroundings found no partner, or lie outside the scanned box, is **undefined**:
   the anatomy is not in the scan. So is every mandible landmark when the reference mandible finds no bone of its
   own (no mandible in the scan); a skull that the reference does not fit at all is an error.

Every landmark carries a one-line reason (the rule used, or the registration figures).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from facerecon.fitting.frame import HeadFrame
from facerecon.fitting.geometry import ClosestPoint, RayCaster
from facerecon.fitting.landmarks import LandmarkError, LandmarkSet, skull_landmark_ids
from facerecon.fitting.register import (
    Similarity,
    nonrigid,
    rotation_about,
    similarity_icp,
    smooth_displacement,
    subsample,
    symmetry_plane,
)
from facerecon.fitting.skull_atlas import CRANIUM, MANDIBLE, SkullAtlas, load_atlas
from facerecon.volume.mesh import Mesh
from facerecon.volume.model import Volume
from facerecon.volume.progress import Progress, scaled, tick

__all__ = ["Detection", "Registration", "register_atlas", "detect_landmarks", "DetectOptions", "FieldOfView",
           "atlas_from_reference"]

#: Helper points of the reference skull that are not catalogue landmarks.
HELPERS = ("po_L", "po_R", "cd_L", "cd_R")


@dataclass(frozen=True)
class DetectOptions:
    atlas_spacing_mm: float = 6.0  # sample spacing on the reference skull
    target_spacing_mm: float = 4.0  # sample spacing on the CT's skull
    sigmas_mm: tuple[float, ...] = (30.0, 18.0, 10.0)  # non-rigid levels (Gaussian widths)
    max_dist_mm: tuple[float, ...] = (16.0, 10.0, 6.0)  # correspondence cut-off per level
    iterations: int = 8  # per non-rigid level
    support_radius_mm: float = 15.0  # neighbourhood whose fit decides a landmark's confidence
    min_coverage: float = 0.25  # below this fraction of partnered neighbourhood, a landmark is undefined
    max_snap_mm: float = 8.0  # a transferred point farther than this from the skull surface is undefined
    pitches_deg: tuple[float, ...] = (-20.0, 0.0, 20.0)  # starting head pitches (scanner frame)
    jaw_angles_deg: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)  # starting jaw openings
    rules: bool = True
    axes_known: bool = True  # the volume's patient axes are trustworthy (false for raw volumes without orientation)
    min_orientation_margin: float = 0.1  # without axes, a half-turn winning by less than this is "ambiguous"
    scale_range: tuple[float, float] = (0.7, 1.4)  # plausible size of the CT skull against the reference (adults)
    own_partner_mm: float = 3.0  # a sample this close to the other part's fitted surface has no bone of its own
    min_part_support: float = 0.3  # below this share of samples with bone of their own, a part is absent


@dataclass(frozen=True)
class FieldOfView:
    """The scanned box: the CT grid's voxel-to-LPS matrix and its (i, j, k) size."""

    ijk_to_lps: np.ndarray
    shape_ijk: tuple[int, int, int]
    margin_voxels: float = 2.0

    @classmethod
    def of(cls, volume: Volume) -> FieldOfView:
        return cls(np.asarray(volume.ijk_to_lps, float), tuple(int(n) for n in volume.shape_ijk))

    def inside(self, points: np.ndarray) -> np.ndarray:
        """True for LPS points at least `margin_voxels` inside the box on every axis."""
        m = np.linalg.inv(self.ijk_to_lps)
        ijk = np.atleast_2d(points) @ m[:3, :3].T + m[:3, 3]
        hi = np.array(self.shape_ijk, float) - 1.0 - self.margin_voxels
        return np.all((ijk >= self.margin_voxels) & (ijk <= hi), axis=1)


@dataclass
class Registration:
    """Reference skull -> CT skull: a rigid motion per part and a smooth field per part on sample points."""

    points: np.ndarray  # reference sample points
    parts: np.ndarray
    rigid_points: np.ndarray  # after the part motions
    moved: np.ndarray  # after the non-rigid field
    cranium: Similarity
    mandible: Similarity
    sigma_mm: float
    residual_mm: np.ndarray  # per sample point: distance to the CT skull after the fit
    paired: np.ndarray  # per sample point: found a partner (within the last level's cut-off, normals agreeing)
    info: dict[str, Any] = field(default_factory=dict)

    def motion(self, part: int) -> Similarity:
        return self.mandible if part == MANDIBLE else self.cranium

    def forward(self, points: np.ndarray, part: int) -> np.ndarray:
        """Reference-skull points of `part` -> CT frame."""
        q = self.motion(part).apply(points)
        m = self.parts == part
        return q + smooth_displacement(q, self.rigid_points[m], self.moved[m] - self.rigid_points[m], self.sigma_mm)

    def inverse(self, points: np.ndarray, part: int) -> np.ndarray:
        """CT-frame points near the `part` surface -> reference-skull frame (approximate inverse of the field)."""
        m = self.parts == part
        q = points + smooth_displacement(np.atleast_2d(points), self.moved[m], self.rigid_points[m] - self.moved[m],
                                         self.sigma_mm)  # fmt: skip
        T = self.motion(part)
        return (q - T.translation) @ T.rotation / T.scale


def _overlap(S: Similarity, pts, nrm, tree: cKDTree, tn: np.ndarray, tol: float = 3.0) -> float:
    """Fraction of `pts` (moved by `S`) with a target point within `tol` mm whose normal agrees."""
    d, i = tree.query(S.apply(pts), distance_upper_bound=tol)
    ok = np.isfinite(d)
    i = np.where(ok, i, 0)
    ok &= np.einsum("ij,ij->i", S.apply_vectors(nrm), tn[i]) > 0.5
    return float(ok.mean())


def _turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector `a` onto unit vector `b`."""
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else rotation_about(np.cross(a, [0.0, 1.0, 0.0]) if abs(a[1]) < 0.9
                                                      else np.cross(a, [1.0, 0.0, 0.0]), 180.0)  # fmt: skip
    return rotation_about(v, float(np.degrees(np.arctan2(np.linalg.norm(v), c))))


def register_atlas(atlas: SkullAtlas, skull: Mesh, options: DetectOptions = DetectOptions(), *,
                   progress: Progress | None = None) -> Registration:  # fmt: skip
    """Fit the reference skull to `skull` (LPS mm): part motions from a few starts, then the smooth field.

    `progress` is called within every ICP and non-rigid iteration (tens of milliseconds apart), and may raise to
    stop the registration (the session's cancel token does).
    """
    t0 = time.perf_counter()
    av, an = atlas.mesh.vertices, atlas.mesh.vertex_normals()
    ia = subsample(av, options.atlas_spacing_mm)
    A, An, Ap = av[ia], an[ia], atlas.part[ia].astype(int)
    it = subsample(skull.vertices, options.target_spacing_mm)
    T, Tn = skull.vertices[it], skull.vertex_normals()[it]
    if len(T) < 200:
        raise LandmarkError(f"automatic landmarks: the skull surface is too small to register ({len(T)} sample "
                            f"points {options.target_spacing_mm:g} mm apart; is the bone threshold right?)")
    tree = cKDTree(T)
    C, Cn = A[Ap == CRANIUM], An[Ap == CRANIUM]
    # Cranial regions for scoring the starts (in the reference's own axes, LPS: -y is anterior).
    face_y = 0.5 * (atlas.landmarks["cd_L"][1] + atlas.landmarks["n"][1]) if "n" in atlas.landmarks \
        else np.percentile(C[:, 1], 20)
    # The face and the rest: the vault's ovoid leaves the pitch ambiguous (ICP has minima ~10 degrees apart, and a
    # vault of another shape fits best tilted), so the fit weighs the face as much as the rest, and the choice
    # between starts goes by the face alone (measured on the sample at 1-3 mm voxels, see tests).
    regions = (C[:, 1] >= face_y).astype(int)
    face = regions == 0
    weights = 1.0 / np.bincount(regions)[regions]
    # Starting poses. The CT skull's own symmetry plane fixes left-right (so the head may be turned or tilted
    # sideways); the reference's left axis is turned onto its normal and the head pitched about it. DICOM and
    # oriented volumes give patient (LPS) axes, so only pitches are tried; a volume without orientation
    # (`axes_known` false) may be upside down or back to front: the three half-turns are tried too.
    sub = slice(None, None, 3)
    coarse = cKDTree(T[sub])
    sym = symmetry_plane(T[sub], guess_normal=(1.0, 0.0, 0.0), iterations=100, progress=scaled(progress, 0.0, 0.05))
    n_t = sym["normal"]
    R0 = _turn(np.array([1.0, 0.0, 0.0]), n_t)
    along = T @ n_t
    scale0 = float((np.percentile(along, 99) - np.percentile(along, 1)) /
                   (np.percentile(C[:, 0], 99) - np.percentile(C[:, 0], 1)))  # fmt: skip
    turns = [np.eye(3)]
    if not options.axes_known:
        turns += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    starts, families = [], []
    n_starts = len(turns) * len(options.pitches_deg)
    for f_i, flips in enumerate(turns):
        mine = []
        for p_i, pitch in enumerate(options.pitches_deg):
            k = f_i * len(options.pitches_deg) + p_i
            R = rotation_about(n_t, pitch) @ R0 @ flips
            init = Similarity(scale0, R, np.median(T, 0) - scale0 * R @ np.median(C, 0))
            S, _ = similarity_icp(C[sub], Cn[sub], T[sub], Tn[sub], init=init, dst_tree=coarse, max_dist=40.0,
                                  iterations=15, trim_pct=70.0, weights=weights[sub],
                                  progress=scaled(progress, 0.05 + 0.25 * k / n_starts,
                                                  0.05 + 0.25 * (k + 1) / n_starts))  # fmt: skip
            mine.append((_overlap(S, C[face], Cn[face], tree, Tn), S, pitch, flips.diagonal().tolist()))
        starts += mine
        # Within one orientation the pitch goes by the face: the two best starts are refined, the better wins.
        mine.sort(key=lambda s: -s[0])
        refined = []
        for _, S0, pitch, flip in [m for m in mine[:2] if m[0] >= mine[0][0] - 0.05]:
            S, icp = similarity_icp(C, Cn, T, Tn, init=S0, dst_tree=tree, max_dist=10.0, iterations=30,
                                    weights=weights, progress=scaled(progress, 0.3 + 0.15 * f_i / len(turns),
                                                                     0.3 + 0.15 * (f_i + 1) / len(turns)))  # fmt: skip
            refined.append((_overlap(S, C[face], Cn[face], tree, Tn), S, icp, pitch, flip))
        refined.sort(key=lambda r: -r[0])
        f_over, S, icp, pitch, flip = refined[0]
        # Between orientations (half-turns) the whole fit counts: face, the rest of the cranium, and the share of
        # the CT skull the reference covers (on the sample a wrong half-turn loses on all three).
        covered = float((cKDTree(S.apply(C)).query(T, distance_upper_bound=3.0)[0] < 3.0).mean())
        score = f_over + _overlap(S, C[~face], Cn[~face], tree, Tn) + covered
        families.append((score, S, icp, pitch, flip, f_over))
    families.sort(key=lambda f: -f[0])
    _, S, icp, pitch, flip, f_over = families[0]
    margin = (families[0][0] - families[1][0]) / families[0][0] if len(families) > 1 else None
    cran_overlap = _overlap(S, C, Cn, tree, Tn)
    # Mandible: rigid, about the reference's condyle axis, from a few openings.
    M, Mn = A[Ap == MANDIBLE], An[Ap == MANDIBLE]
    hinge = 0.5 * (atlas.landmarks["cd_L"] + atlas.landmarks["cd_R"])
    axis = atlas.landmarks["cd_L"] - atlas.landmarks["cd_R"]
    jaws = []
    for angle in options.jaw_angles_deg:
        Rj = rotation_about(axis, -angle)
        J0 = Similarity(1.0, Rj, hinge - Rj @ hinge).then(S)
        # The mandible keeps the cranium's scale: one skull, one size.
        J, _ = similarity_icp(M, Mn, T[sub], Tn[sub], init=J0, dst_tree=coarse, max_dist=15.0, iterations=15,
                              scale=S.scale, progress=scaled(progress, 0.45, 0.5))  # fmt: skip
        jaws.append((_overlap(J, M, Mn, tree, Tn), J, angle))
    jaws.sort(key=lambda j: -j[0])
    J, _ = similarity_icp(M, Mn, T, Tn, init=jaws[0][1], dst_tree=tree, max_dist=8.0, iterations=15, scale=S.scale,
                          progress=scaled(progress, 0.5, 0.55))  # fmt: skip
    jaw_overlap = _overlap(J, M, Mn, tree, Tn)
    rigid_points = np.where((Ap == MANDIBLE)[:, None], J.apply(A), S.apply(A))
    rigid_normals = np.where((Ap == MANDIBLE)[:, None], J.apply_vectors(An), S.apply_vectors(An))
    t_rigid = time.perf_counter() - t0
    moved, nr = nonrigid(rigid_points, rigid_normals, T, Tn, sigmas=options.sigmas_mm, max_dist=options.max_dist_mm,
                         iterations=options.iterations, parts=Ap, dst_tree=tree,
                         progress=scaled(progress, 0.55, 1.0))  # fmt: skip
    jaw_rot = J.rotation @ S.rotation.T
    info = {
        "samples": {"reference": int(len(A)), "skull": int(len(T))},
        "start": {"face_overlap_3mm": round(f_over, 3), "pitch_deg": pitch, "axis_flips": flip,
                  "tried": len(starts), "scores": [[s[2], s[3], round(s[0], 3)] for s in starts],
                  "orientation_margin": None if margin is None else round(margin, 3)},  # fmt: skip
        "cranium": {"scale": round(S.scale, 4), "overlap_3mm": round(cran_overlap, 3),
                    "residual_mm": None if icp["residual_mm"] is None else round(icp["residual_mm"], 2)},  # fmt: skip
        "mandible": {"overlap_3mm": round(jaw_overlap, 3), "start_opening_deg": jaws[0][2],
                     "rotation_vs_cranium_deg": round(float(np.degrees(np.arccos(np.clip(
                         (np.trace(jaw_rot) - 1) / 2, -1, 1)))), 1)},  # fmt: skip
        "nonrigid": {"levels": nr["levels"], "paired_fraction": round(float(nr["paired"].mean()), 3),
                     "median_residual_mm": (round(float(np.median(nr["residual_mm"][nr["paired"]])), 2)
                                            if nr["paired"].any() else None)},  # fmt: skip
        "timings_s": {"rigid": round(t_rigid, 3), "nonrigid": round(time.perf_counter() - t0 - t_rigid, 3)},
    }
    return Registration(A, Ap, rigid_points, moved, S, J, options.sigmas_mm[-1], nr["residual_mm"], nr["paired"], info)


def atlas_from_reference(atlas: SkullAtlas, skull: Mesh, reference: LandmarkSet, *,
                         registration: Registration | None = None) -> SkullAtlas:  # fmt: skip
    """The reference skull with its landmarks taken from another landmarked head: `reference` (LPS mm, on `skull`)
    is mapped back through the registration of `atlas` onto `skull`; catalogue landmarks are snapped to the
    reference surface, helper points (porions) are not; the condyle tops stay. Landmarks `reference` leaves
    undefined are not on the result (the detector reports them as such). This is how the shipped reference skull
    got its landmarks from the sample, and how a leave-one-out test builds one without the head it is tested on."""
    reg = registration or register_atlas(atlas, skull)
    closest = ClosestPoint(atlas.mesh)
    names, points, desc = [], [], []
    defined = reference.defined()
    for name in [*skull_landmark_ids(), "po_L", "po_R"]:
        if name not in defined:
            continue
        q = reg.inverse(defined[name][None], atlas.part_of(name))
        names.append(name)
        points.append(q[0] if name in HELPERS else closest.query(q)[1][0])
        desc.append(f"from the reference landmark {name} through the registration" +
                    ("" if name in HELPERS else ", snapped"))  # fmt: skip
    for name in ("cd_L", "cd_R"):
        names.append(name)
        points.append(atlas.landmarks[name])
        desc.append("condyle top: highest mandible vertex on this side (jaw hinge)")
    info = {**atlas.info, "landmarks_from": {"reference": reference.info.get("name", "landmarks"),
                                             "registration": reg.info}}  # fmt: skip
    return SkullAtlas(atlas.mesh, atlas.part, LandmarkSet(names, np.array(points), descriptions=desc), atlas.guides,
                      info)  # fmt: skip


# ---------------------------------------------------------------------------------------------------------------
# Orientation
# ---------------------------------------------------------------------------------------------------------------
def _frame(left: np.ndarray, anterior: np.ndarray, origin: np.ndarray) -> HeadFrame:
    left = left / np.linalg.norm(left)
    anterior = anterior - (anterior @ left) * left
    anterior /= np.linalg.norm(anterior)
    return HeadFrame(np.asarray(origin, float), left, anterior, np.cross(anterior, left))


def _angles(frame: HeadFrame) -> dict[str, float]:
    """Head axes against the scanner's patient axes: pitch (nod, about left-right), roll (about front-back), yaw."""
    L, A, S = frame.left, frame.anterior, frame.superior
    return {"pitch_deg": round(float(np.degrees(np.arctan2(-A[2], -A[1]))), 1),  # chin down = positive
            "roll_deg": round(float(np.degrees(np.arctan2(L[2], L[0]))), 1),
            "yaw_deg": round(float(np.degrees(np.arctan2(-L[1], L[0]))), 1),
            "superior_vs_scanner_z_deg": round(float(np.degrees(np.arccos(np.clip(S[2], -1, 1)))), 1)}  # fmt: skip


# ---------------------------------------------------------------------------------------------------------------
# Detection
# ---------------------------------------------------------------------------------------------------------------
#: Below this confidence a placed landmark is listed for the examiner to check.
LOW_CONFIDENCE = 0.3


@dataclass
class Detection:
    landmarks: LandmarkSet  # the 38 catalogue skull landmarks (undefined where the anatomy is missing)
    confidence: dict[str, float]
    reasons: dict[str, str]
    guides: dict[str, np.ndarray]
    guide_notes: dict[str, str]
    orientation: dict[str, Any]
    frame: HeadFrame
    info: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        return {
            "method": "reference-skull registration + rules on the oriented skull (facerecon.fitting.autolandmarks)",
            "landmarks": {n: {"position_lps": self.landmarks.as_dict()[n], "confidence": self.confidence[n],
                              "status": self.landmarks.status[i], "reason": self.reasons[n]}
                          for i, n in enumerate(self.landmarks.names)},  # fmt: skip
            "undefined": [n for n, s in zip(self.landmarks.names, self.landmarks.status, strict=True)
                          if s == "undefined"],  # fmt: skip
            "low_confidence": [n for n, s in zip(self.landmarks.names, self.landmarks.status, strict=True)
                               if s != "undefined" and self.confidence[n] < LOW_CONFIDENCE],  # fmt: skip
            "guides": {k: [round(float(c), 3) for c in v] for k, v in self.guides.items()},
            "guide_notes": self.guide_notes,
            "orientation": self.orientation,
            "registration": self.info.get("registration", {}),
            "timings_s": self.info.get("timings_s", {}),
        }


class _Surface:
    """The CT skull in a head frame, with the queries the rules need (vertex windows and cast profiles)."""

    def __init__(self, skull: Mesh, frame: HeadFrame, caster: RayCaster):
        self.mesh = skull
        self.v = skull.vertices
        self.h = frame.coords(self.v)
        self.frame = frame
        self.caster = caster

    def window(self, centre_h, half: tuple[float, float, float]) -> np.ndarray:
        d = np.abs(self.h - centre_h)
        return np.nonzero((d[:, 0] <= half[0]) & (d[:, 1] <= half[1]) & (d[:, 2] <= half[2]))[0]

    def cast(self, starts_h: np.ndarray, direction: str) -> np.ndarray:
        """First skull hits (head coordinates, NaN for misses) of rays from `starts_h` along a frame direction."""
        hits = self.caster.first_hit(self.frame.point(starts_h), np.tile(self.frame.direction(direction),
                                                                         (len(starts_h), 1)))  # fmt: skip
        pts = hits.points(self.mesh)
        out = np.full_like(pts, np.nan)
        out[hits.hit] = self.frame.coords(pts[hits.hit])
        return out

    def front_profile(self, z_lo: float, z_hi: float, y_front: float, *, half_width: float = 0.0,
                      step: float = 0.25) -> np.ndarray:  # fmt: skip
        """Midline profile seen from the front: rays along -anterior from `y_front` (head coordinates) at x = 0, or
        the anterior envelope of the rays within `half_width` mm of the midline (per height the most anterior hit)."""
        z = np.arange(min(z_lo, z_hi), max(z_lo, z_hi) + step, step)
        xs = np.arange(-half_width, half_width + 1e-9, 0.5) if half_width > 0 else np.zeros(1)
        X, Z = np.meshgrid(xs, z)
        hits = self.cast(np.stack([X.ravel(), np.full(X.size, y_front), Z.ravel()], axis=1), "posterior")
        hits = hits.reshape(len(z), len(xs), 3)
        y = np.where(np.isfinite(hits[..., 1]), hits[..., 1], -np.inf)
        best = np.argmax(y, axis=1)
        out = hits[np.arange(len(z)), best]
        out[:, 0] = np.where(np.isfinite(out[:, 0]), 0.0, np.nan)  # reported on the midline
        out[:, 2] = np.where(np.isfinite(out[:, 0]), z, np.nan)
        return out


def _extreme(surf: _Surface, centre_h, half, direction_h, why: str):
    idx = surf.window(centre_h, half)
    if len(idx) == 0:
        return None, 0.0, f"{why}: no skull surface in the search window"
    score = surf.h[idx] @ np.asarray(direction_h, float)
    k = idx[int(np.argmax(score))]
    # Inside the window (not pinned to its edge along the search direction): a true local extreme.
    edge = np.abs(surf.h[k] - centre_h) >= 0.95 * np.asarray(half)
    inside = 1.0 if not edge.any() else 0.6
    return surf.v[k], inside, why + ("" if inside == 1.0 else " [the extreme lies at the window's edge]")


def _profile_front(surf: _Surface, z_lo, z_hi, y_near, why: str, *, reach: float = 25.0, half_width: float = 0.0):
    """Midline profile hits within `reach` mm behind the depth `y_near` (rays that pass into a cavity are dropped)."""
    prof = surf.front_profile(z_lo, z_hi, y_near + 40.0, half_width=half_width)
    ok = np.isfinite(prof[:, 0]) & (prof[:, 1] > y_near - reach)
    return prof[ok]


def _most_anterior(surf: _Surface, centre_h, half_z: float, why: str):
    prof = _profile_front(surf, centre_h[2] - half_z, centre_h[2] + half_z, centre_h[1], why)
    if len(prof) < 3:
        return None, 0.0, f"{why}: no midline profile"
    j = int(np.argmax(prof[:, 1]))
    inside = 1.0 if 0 < j < len(prof) - 1 and abs(prof[j, 2] - centre_h[2]) < 0.95 * half_z else 0.6
    return surf.frame.point(prof[j][None])[0], inside, why + ("" if inside == 1.0 else " [at the window's edge]")


def _deepest(surf: _Surface, lo_h, hi_h, why: str, *, half_width: float = 0.0):
    """Deepest point (farthest behind the chord lo-hi) of the midline front profile between two landmarks."""
    prof = _profile_front(surf, lo_h[2], hi_h[2], max(lo_h[1], hi_h[1]), why, reach=20.0, half_width=half_width)
    t = (prof[:, 2] - lo_h[2]) / (hi_h[2] - lo_h[2])
    inner = (t > 0.05) & (t < 0.95)
    if inner.sum() < 3:
        return None, 0.0, f"{why}: no midline profile between them"
    prof, t = prof[inner], t[inner]
    depth = lo_h[1] + t * (hi_h[1] - lo_h[1]) - prof[:, 1]
    j = int(np.argmax(depth))
    return surf.frame.point(prof[j][None])[0], 1.0 if depth[j] > 0.5 else 0.7, \
        f"{why} (depth {depth[j]:.1f} mm behind the chord)"


def _lowest(surf: _Surface, centre_h, half_y: float, why: str):
    """Lowest midline point: rays upwards at x = 0 over `half_y` mm front and back of `centre_h`."""
    y = np.arange(centre_h[1] - half_y, centre_h[1] + half_y + 0.25, 0.25)
    hits = surf.cast(np.stack([np.zeros_like(y), y, np.full_like(y, centre_h[2] - 40.0)], axis=1), "superior")
    hits = hits[np.isfinite(hits[:, 0]) & (hits[:, 2] < centre_h[2] + 15.0)]
    if len(hits) == 0:
        return None, 0.0, f"{why}: no bone above the search line"
    j = int(np.argmin(hits[:, 2]))
    return surf.frame.point(hits[j][None])[0], 1.0, why


def detect_landmarks(skull: Mesh, *, field_of_view: FieldOfView | None = None, atlas: SkullAtlas | None = None,
                     options: DetectOptions = DetectOptions(),
                     registration: Registration | None = None,
                     progress: Progress | None = None) -> Detection:  # fmt: skip
    """Place the catalogue's 38 skull landmarks on `skull` (LPS mm) with confidences and reasons.

    `field_of_view` (the CT's grid, :meth:`FieldOfView.of`) lets the detector tell anatomy that is missing from
    anatomy that is cut off by the scanned box: a landmark whose surroundings (its 15 mm on the reference, as
    registered) lie more than a quarter outside the box, or which itself lies within two voxels of its faces, is
    undefined. `progress` is called throughout the registration (see :func:`register_atlas`) and may raise to stop
    the detection.
    """
    t0 = time.perf_counter()
    atlas = atlas or load_atlas()
    reg = registration or register_atlas(atlas, skull, options, progress=scaled(progress, 0.0, 0.92))
    t_reg = time.perf_counter() - t0
    closest = ClosestPoint(skull)
    names = skull_landmark_ids() + [h for h in HELPERS if h in atlas.landmarks.names]
    sample_tree = {p: cKDTree(reg.points[reg.parts == p]) for p in (CRANIUM, MANDIBLE)}
    paired, resid = reg.paired, reg.residual_mm
    fit = reg.info["cranium"]
    if not (options.scale_range[0] <= fit["scale"] <= options.scale_range[1]) or fit["overlap_3mm"] < 0.05:
        raise LandmarkError(
            f"automatic landmarks: the reference skull does not fit this surface (scale {fit['scale']:.2f}, "
            f"{100 * fit['overlap_3mm']:.0f} % of its cranium within 3 mm): is there a cranium in the scan, and is "
            "the bone threshold right? Place the landmarks by hand (`landmarks`)")
    # Is each part there at all? A sample counts only with a partner of its own: on the part's bone, not on bone
    # the other part already covers (a missing mandible's reference would otherwise settle on the maxilla and the
    # teeth and look well fitted). Measured: 0.85-0.89 for the sample's mandible at 1-3 mm voxels, 0.88 for the
    # 3.2 mm headsq, 0.002 for the reference skull with its mandible removed.
    # The other part's surface is sampled densely (2 mm) and carried by the registration for this test.
    other = np.full(len(reg.moved), np.inf)
    for p_, q_ in ((CRANIUM, MANDIBLE), (MANDIBLE, CRANIUM)):
        a_ = reg.parts == p_
        dense = atlas.mesh.vertices[atlas.part == q_]
        if a_.any() and len(dense):
            dense = reg.forward(dense[subsample(dense, 2.0)], q_)
            other[a_] = cKDTree(dense).query(reg.moved[a_])[0]
    supported = paired & (other > options.own_partner_mm)
    own = {p_: float(supported[reg.parts == p_].mean()) if (reg.parts == p_).any() else 0.0
           for p_ in (CRANIUM, MANDIBLE)}  # fmt: skip
    reg.info["own_support"] = {"cranium": round(own[CRANIUM], 3), "mandible": round(own[MANDIBLE], 3)}
    if own[CRANIUM] < options.min_part_support:
        raise LandmarkError(f"automatic landmarks: no cranium found ({100 * own[CRANIUM]:.0f} % of the reference "
                            "cranium found bone of its own); place the landmarks by hand (`landmarks`)")
    absent = {p_ for p_ in (CRANIUM, MANDIBLE) if own[p_] < options.min_part_support}
    inside = None if field_of_view is None else field_of_view.inside
    carried = {}  # every reference landmark carried into the CT, one batch per part
    for part_ in (CRANIUM, MANDIBLE):
        mine = [n for n in names if n in atlas.landmarks and atlas.part_of(n) == part_]
        if mine:
            carried.update(zip(mine, reg.forward(np.array([atlas.landmarks[n] for n in mine]), part_), strict=True))
    pos, conf, why, status = {}, {}, {}, {}
    for name in names:
        if name not in atlas.landmarks:
            pos[name], conf[name], status[name] = np.full(3, np.nan), 0.0, "undefined"
            why[name] = "not on the reference skull"
            continue
        part = atlas.part_of(name)
        ref = atlas.landmarks[name]
        p = carried[name]
        m = np.nonzero(reg.parts == part)[0]
        near = m[sample_tree[part].query_ball_point(ref, options.support_radius_mm)]
        if part in absent:
            pos[name], conf[name], status[name] = np.full(3, np.nan), 0.0, "undefined"
            why[name] = (f"no mandible in the scan: {100 * own[part]:.0f} % of the reference mandible found bone of "
                         "its own")
            continue
        coverage = float(paired[near].mean()) if len(near) else 0.0
        res = float(np.median(resid[near][paired[near]])) if paired[near].any() else np.inf
        d, q, _ = closest.query(p[None])
        snap = float(d[0])
        label = "mandible" if part == MANDIBLE else "cranium"
        if inside is not None:
            outside = 1.0 - float(inside(reg.moved[near]).mean()) if len(near) else 0.0
            if outside > 0.25 or not inside(p[None])[0]:
                pos[name], conf[name], status[name] = np.full(3, np.nan), 0.0, "undefined"
                why[name] = (f"cut off by the scanned volume: {100 * outside:.0f} % of its surroundings lie outside "
                             "the CT's field of view")
                continue
        if coverage < options.min_coverage or snap > options.max_snap_mm:
            pos[name], conf[name], status[name] = np.full(3, np.nan), 0.0, "undefined"
            why[name] = (f"anatomy not found in the scan: {100 * coverage:.0f} % of the reference {label} within "
                         f"{options.support_radius_mm:.0f} mm found a partner of its own, nearest bone {snap:.1f} mm "
                         "away")
            continue
        pos[name] = q[0] if name not in HELPERS else p
        c = coverage * np.exp(-((res / 3.0) ** 2)) * np.exp(-((snap / 6.0) ** 2))
        conf[name] = round(float(np.clip(c, 0.0, 1.0)), 2)
        status[name] = "defined"
        why[name] = (f"reference skull registration ({label}): {100 * coverage:.0f} % of the surface within "
                     f"{options.support_radius_mm:.0f} mm partnered, median residual {res:.1f} mm, "
                     f"snapped {snap:.1f} mm")
    margin = reg.info["start"]["orientation_margin"]
    ambiguous = margin is not None and margin < options.min_orientation_margin
    # Orientation: symmetry plane of the cranium points that found a partner, Frankfort through po and or.
    tick(progress, 0.93, "orientation")
    t = time.perf_counter()
    cran = (reg.parts == CRANIUM) & paired
    plane = symmetry_plane(reg.moved[cran], guess_normal=reg.cranium.rotation @ np.array([1.0, 0.0, 0.0]))
    left = plane["normal"]
    fh_names = ("or_L", "or_R", "po_L", "po_R")
    if all(status[n] == "defined" for n in fh_names):
        anterior = 0.5 * (pos["or_L"] + pos["or_R"] - pos["po_L"] - pos["po_R"])
        fh_source = "Frankfort horizontal through the porions and orbitales"
    else:
        anterior = reg.cranium.rotation @ np.array([0.0, -1.0, 0.0])
        fh_source = "Frankfort horizontal of the reference skull (porions or orbitales undefined)"
    origin_pt = next((pos[n] for n in ("n", "g", "na") if status[n] == "defined"), reg.moved[cran].mean(0))
    origin = origin_pt - (origin_pt @ left - plane["d"]) * left
    frame = _frame(left, anterior, origin)
    jaw_rot = reg.mandible.rotation @ reg.cranium.rotation.T
    mand = (reg.parts == MANDIBLE) & paired
    if mand.sum() >= 30:
        mplane = symmetry_plane(reg.moved[mand], guess_normal=jaw_rot @ left)
        m_origin = origin - (origin @ mplane["normal"] - mplane["d"]) * mplane["normal"]
        mframe = _frame(mplane["normal"], jaw_rot @ frame.anterior, m_origin)
    else:
        mplane, mframe = None, frame
    orientation = {
        "frame": "head axes in LPS: left, anterior, superior (rows); Frankfort horizontal and midsagittal plane",
        "rotation_scanner_to_head": np.vstack([frame.left, frame.anterior, frame.superior]).round(5).tolist(),
        **_angles(frame),
        "midsagittal_plane": {"normal_lps": left.round(5).tolist(), "d_mm": round(plane["d"], 2),
                              "residual_mm": round(plane["residual_mm"], 2)},  # fmt: skip
        "mandible_midsagittal_plane": None if mplane is None else {
            "normal_lps": mplane["normal"].round(5).tolist(), "d_mm": round(mplane["d"], 2),
            "offset_from_cranial_plane_mm": round(float(origin @ mplane["normal"] - mplane["d"]), 2)},
        "anterior_from": fh_source,
        "axes": ("from the file (patient axes)" if margin is None else
                 f"unknown in the file: half-turn {reg.info['start']['axis_flips']} chosen, margin "
                 f"{100 * margin:.0f} %" + (" (ambiguous: confidences halved)" if ambiguous else "")),
        "jaw_rotation_vs_cranium_deg": reg.info["mandible"]["rotation_vs_cranium_deg"],
    }  # fmt: skip
    t_orient = time.perf_counter() - t
    tick(progress, 0.96, "rules and guides")
    t = time.perf_counter()
    caster = RayCaster(skull)
    if options.rules:
        _apply_rules(skull, caster, frame, mframe, pos, conf, why, status)
    if ambiguous:  # after the rules, which rebuild the confidences of the points they move
        for name in conf:
            if status[name] == "defined":
                conf[name] = round(0.5 * conf[name], 2)
                why[name] += (f"; the scan has no orientation and the best half-turn fits only {100 * margin:.0f} % "
                              "better than the next: check the axes")
    guides, notes = _guides(atlas, reg, skull, caster, frame, pos, status, absent)
    t_rules = time.perf_counter() - t
    catalogue = skull_landmark_ids()
    lm = LandmarkSet(catalogue, np.array([pos[n] for n in catalogue]), [status[n] for n in catalogue],
                     [why[n] for n in catalogue], {"automatic": True})  # fmt: skip
    info = {"registration": reg.info, "parameters": dataclasses.asdict(options),
            "helpers": {h: pos[h].round(3).tolist() for h in HELPERS if status.get(h) == "defined"},
            "timings_s": {"registration": round(t_reg, 3), "orientation": round(t_orient, 3),
                          "rules_and_guides": round(t_rules, 3),
                          "total": round(time.perf_counter() - t0, 3)}}  # fmt: skip
    return Detection(lm, {n: conf[n] for n in catalogue}, {n: why[n] for n in catalogue}, guides, notes,
                     orientation, frame, info)  # fmt: skip


def _apply_rules(skull: Mesh, caster: RayCaster, frame: HeadFrame, mframe: HeadFrame, pos, conf, why, status) -> None:
    """Refine the landmarks the catalogue defines as extremes, on the skull surface in the head frame."""
    cs, ms = _Surface(skull, frame, caster), _Surface(skull, mframe, caster)

    def ok(*names):
        return all(status.get(n) == "defined" for n in names)

    def put(name, result):
        p, quality, text = result
        if p is None:
            why[name] += f"; rule skipped ({text})"
            return
        if quality < 1.0 and "edge" in text:
            # No local extreme inside the window: the rule has nothing to say; keep the registration's point.
            conf[name] = round(0.8 * conf[name], 2)
            why[name] += f"; rule not applied ({text.split(': ', 1)[0]}: no extreme inside its window)"
            return
        moved = float(np.linalg.norm(p - pos[name]))
        pos[name] = p
        # Agreement between the rule and the registration supports the point; a large move lowers confidence.
        conf[name] = round(float(np.clip(quality * (0.5 + 0.5 * conf[name]) * np.exp(-((moved / 10.0) ** 2)), 0, 1)),
                           2)  # fmt: skip
        why[name] = f"{text}; {moved:.1f} mm from the registration's point"

    def hc(name):
        return cs.frame.coords(pos[name][None])[0]

    def hm(name):
        return ms.frame.coords(pos[name][None])[0]

    # Midline: x = 0 is the symmetry plane (both frames' origins lie on their planes).
    if ok("g"):
        put("g", _most_anterior(cs, hc("g"), 8.0, "glabella: most anterior point of the midline profile between "
                                "the supraorbital ridges (8 mm above and below the registration's height)"))
    if ok("g", "na", "n"):
        put("n", _deepest(cs, hc("na"), hc("g"), "nasion: deepest point of the midline nasal-root concavity "
                          "between na and g"))  # fmt: skip
    if ok("me"):
        put("me", _lowest(ms, hm("me"), 8.0, "menton: lowest point of the symphysis on the mandible's midsagittal "
                          "plane (8 mm front and back)"))  # fmt: skip
    if ok("pog"):
        put("pog", _most_anterior(ms, hm("pog"), 6.0, "pogonion: most anterior point of the chin on the mandible's "
                                  "midsagittal profile (6 mm above and below)"))  # fmt: skip
    if ok("pog", "id", "b"):
        put("b", _deepest(ms, hm("pog"), hm("id"), "supramentale: deepest point, behind the chord pog-id, of the "
                          "anterior envelope of the mandible within 2.5 mm of its midline (so the gap between the "
                          "incisors does not count)", half_width=2.5))  # fmt: skip
    for side, s in (("L", 1.0), ("R", -1.0)):
        if ok(f"zy_{side}"):
            put(f"zy_{side}", _extreme(cs, hc(f"zy_{side}"), (8.0, 10.0, 5.0), (s, 0, 0),
                                       "zygion: most lateral point of the zygomatic arch (10 mm front and back, 5 mm "
                                       "up and down of the registration's point)"))  # fmt: skip
        # Gonion and mastoid stay with the registration: their definitions need a construction (the angle's
        # bisector, the process's mid-height) that a lateral-extreme window does not reproduce.


def _guides(atlas: SkullAtlas, reg: Registration, skull: Mesh, caster: RayCaster, frame: HeadFrame, pos, status,
            absent=frozenset()):  # fmt: skip
    """Hint guides: the nasal aperture and spine measured on the skull; the teeth guides via the reference skull."""
    guides, notes = {}, {}
    for name, p in atlas.guides.items():
        if atlas.part_of(name) not in absent:
            guides[name] = reg.forward(p[None], atlas.part_of(name))[0]
    if MANDIBLE in absent:
        notes["lower_teeth"] = "no mandible in the scan: no lower-teeth guides (the rules that need them are skipped)"
    notes["teeth"] = ("canine and enamel/root guides carried from the reference skull by the registration (not "
                      "measured on this skull's teeth)")
    if all(status.get(n) == "defined" for n in ("na", "a")):
        measured = _aperture(skull, caster, frame, pos["na"], pos["a"])
        if measured is not None:
            guides.update(measured)
            notes["nasal_aperture"] = ("widest points of the piriform aperture in the frontal view: the lateral "
                                       "margin just outside the outermost ray that enters the nasal cavity")
            notes["nasal_spine"] = ("tip = most anterior midline bone between the A point and the aperture's floor; "
                                    "base = on the midline at the A point's depth")
        else:
            notes["nasal_aperture"] = "aperture not measurable (no opening found); reference skull's guide used"
    return guides, notes


def _aperture(skull: Mesh, caster: RayCaster, frame: HeadFrame, na: np.ndarray,
              a: np.ndarray) -> dict[str, np.ndarray] | None:  # fmt: skip
    """Piriform aperture edges and the nasal spine from frontal rays cast at the skull surface."""
    hn, ha = frame.coords(na[None])[0], frame.coords(a[None])[0]
    res = 0.5
    us = np.arange(-25.0, 25.0 + res, res)
    zs = np.arange(ha[2] - 2.0, hn[2], res)
    if len(zs) < 8:
        return None  # rhinion not above the A point by a few mm: no aperture to measure
    U, Z = np.meshgrid(us, zs)
    start = np.stack([U.ravel(), np.full(U.size, ha[1] + 60.0), Z.ravel()], axis=1)
    origins = frame.point(start)
    hits = caster.first_hit(origins, np.tile(-frame.anterior, (len(origins), 1)))
    depth = np.full(U.size, np.inf)
    pts = np.full((U.size, 3), np.nan)
    ok = hits.hit
    pts[ok] = hits.points(skull)[ok]
    depth[ok] = (frame.coords(pts[ok])[:, 1] - ha[1]) * -1.0  # mm behind the A point's depth
    deep = (depth > 15.0).reshape(U.shape)
    pts = pts.reshape(*U.shape, 3)
    labels, _ = ndimage.label(deep)
    out = {}
    zc = 0.5 * (ha[2] + hn[2]) - 5.0
    j0 = int(np.argmin(np.abs(zs - zc)))
    for side, s in (("L", 1.0), ("R", -1.0)):
        i0 = int(np.argmin(np.abs(us - s * 6.0)))
        if labels[j0, i0] == 0:
            return None
        comp = labels == labels[j0, i0]
        if comp[:, 0].any() or comp[:, -1].any():
            return None  # the "opening" reaches the view's edge: not an aperture
        jj, ii = np.nonzero(comp & (s * U > 0))
        k = int(np.argmax(s * us[ii]))
        j, i = jj[k], ii[k] + int(s)
        if not (0 <= i < len(us)) or not np.isfinite(pts[j, i]).all():
            return None
        out[f"nasal_aperture_{side}"] = pts[j, i]
    # Nasal spine: the most anterior midline hit between the A point and the aperture's lowest opening row.
    mid = np.abs(us) <= 1.0
    rows = np.nonzero(deep.any(axis=1))[0]
    floor = zs[rows.min()] if len(rows) else hn[2]
    band = (zs >= ha[2]) & (zs <= floor)
    cand = pts[np.ix_(band, mid)].reshape(-1, 3)
    cand = cand[np.isfinite(cand).all(1)]
    if len(cand):
        ch = frame.coords(cand)
        tip = cand[int(np.argmax(ch[:, 1]))]
        th = frame.coords(tip[None])[0]
        out["nasal_spine_tip"] = tip
        out["nasal_spine_base"] = frame.point(np.array([[th[0], ha[1], 0.5 * (th[2] + ha[2])]]))[0]
    return out
