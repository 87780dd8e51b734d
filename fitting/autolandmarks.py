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
   through the porions and orbitales, as their rules (4) place them; reported as the rotation from the scanner axes
   to the head axes.
4. **Rules**: the catalogue's definitions, constructed on the skull surface in that frame, as the reference
   landmarks were placed (`scripts/place_vhf_landmarks.py`): porion (top of the ear canal's opening in a side view),
   the orbit margins (orbitale, supraorbital, exocanthion; in a view along the orbit's axis), glabella and pogonion
   (most anterior on the midline profile), menton (lowest), nasion and supramentale (deepest point of the midline
   profile between their neighbours), infradentale (with the CT: the lower incisors' cemento-enamel junction, or the
   alveolar crest of a toothless jaw), rhinion (lower end of the nasal bones on the midline profile), the A point
   and supradentale on the midline maxilla below the aperture, supraglabella by the facial-thirds canon from
   glabella and the nasal spine, zygion (most lateral on the arch), supraglenoid and mastoid from the porion,
   lateral orbit and inferior malar from the orbit, gonion (:func:`gonial_angle`), sub-M2 at the second molar's
   station along the alveolar arch. The others keep the registration's point; so does the endocanthion, whose rule
   only lowers its confidence (see EN_NOT_MOVED). A rule's point more than RULE_MAX_MOVE_MM from the registration's
   is not taken (DENTITION_MAX_MOVE_MM for the infradentale).
5. **Confidence** per landmark from how well the reference surface around it found a partner (coverage within 15 mm
   and the residual there), how far it had to be snapped, and for rule landmarks whether the extreme lies inside its
   search window and how far the rule moved it. A landmark whose surroundings found no partner, or lie outside the
   scanned box, is **undefined**: the anatomy is not in the scan. So is every mandible landmark when the reference
   mandible finds no bone of its own (no mandible in the scan), and a frontal eminence squeezed below the bosses'
   height; a skull that the reference does not fit at all is an error; one whose face finds little bone halves
   every confidence.

Every landmark carries a one-line reason (the rule used, or the registration figures).
"""

from __future__ import annotations

import dataclasses
import json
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
from facerecon.volume.sample import interpolated

__all__ = ["Detection", "Registration", "register_atlas", "detect_landmarks", "DetectOptions", "FieldOfView",
           "atlas_from_reference", "carried_directions", "gonial_angle", "made_on", "registered_orientation",
           "registration_arrays", "registration_from_arrays"]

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
    # Starting head pitches (scanner frame), 10 degrees apart: 20 apart, a planning CT with 23 mm of its vault cut
    # off settled 12 degrees off from every start (the face overlaps only ~20 % on its 3 mm slices).
    pitches_deg: tuple[float, ...] = (-20.0, -10.0, 0.0, 10.0, 20.0)
    jaw_angles_deg: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)  # starting jaw openings
    rules: bool = True
    axes_known: bool = True  # the volume's patient axes are trustworthy (false for raw volumes without orientation)
    min_orientation_margin: float = 0.1  # without axes, a half-turn winning by less than this is "ambiguous"
    # Below this share of the reference face within 3 mm of bone, the registration is in doubt (measured: 0.27-0.43
    # on the two landmarked heads, 0.18 with 23 mm of a planning CT's vault cut off, 0.05 with 80 mm cut off, where
    # the fit settles 16 degrees and 17 % in scale off).
    min_face_overlap: float = 0.1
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


_ARRAYS = ("points", "parts", "rigid_points", "moved", "residual_mm", "paired")


def made_on(atlas: SkullAtlas, skull: Mesh, options: DetectOptions) -> dict[str, Any]:
    """What a registration is made from, as it records it (``info["made_on"]``): the bone surface's and the
    reference skull's SHA-256 (:meth:`Mesh.sha256`) and the registration's options. A registration read back
    stands for one made again exactly when these are the same."""
    keys = ("atlas_spacing_mm", "target_spacing_mm", "sigmas_mm", "max_dist_mm", "iterations", "pitches_deg",
            "jaw_angles_deg", "axes_known", "scale_range")  # fmt: skip
    return {"skull_sha256": skull.sha256(), "reference_sha256": atlas.mesh.sha256(),
            "options": {k: list(v) if isinstance(v, tuple) else v for k, v in
                        ((k, getattr(options, k)) for k in keys)}}  # fmt: skip


def registration_arrays(reg: Registration) -> dict[str, np.ndarray]:
    """`reg` as named arrays (for an ``.npz``; no pickled objects): the samples, both parts' motions, the field's
    width and ``info`` as JSON."""
    out = {k: np.asarray(getattr(reg, k)) for k in _ARRAYS}
    for part in ("cranium", "mandible"):
        m = getattr(reg, part)
        out.update({f"{part}_scale": np.array(float(m.scale)), f"{part}_rotation": np.asarray(m.rotation, float),
                    f"{part}_translation": np.asarray(m.translation, float)})  # fmt: skip
    out.update(sigma_mm=np.array(float(reg.sigma_mm)), info_json=np.array(json.dumps(reg.info, default=_plain)))
    return out


def _plain(value: Any) -> Any:
    """A numpy value in a registration's info as JSON (anything else as its text)."""
    return value.tolist() if isinstance(value, np.ndarray | np.generic) else str(value)


def registration_from_arrays(arrays) -> Registration:
    """The :class:`Registration` :func:`registration_arrays` made (raises KeyError or ValueError if they are not
    one)."""
    motion = {part: Similarity(float(arrays[f"{part}_scale"]), np.asarray(arrays[f"{part}_rotation"], float),
                               np.asarray(arrays[f"{part}_translation"], float)) for part in ("cranium", "mandible")}
    return Registration(*(np.asarray(arrays[k]) for k in _ARRAYS[:4]), motion["cranium"], motion["mandible"],
                        float(arrays["sigma_mm"]), np.asarray(arrays["residual_mm"]),
                        np.asarray(arrays["paired"], bool), json.loads(str(arrays["info_json"])))  # fmt: skip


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


CRANIUM_COVERS_MM = 4.0  # CT bone this near the rigidly fitted reference cranium is the cranium's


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
    # It is fitted to the CT bone the cranium does not already cover: the reference's teeth and alveolar part
    # would otherwise settle on the maxilla's (a closed mouth where a bite block holds it open), which matches
    # them as well as the mandible's own.
    free = cKDTree(S.apply(C)).query(T, distance_upper_bound=CRANIUM_COVERS_MM)[0] >= CRANIUM_COVERS_MM
    if free.sum() < 200:
        free[:] = True
    Tf, Tfn = T[free], Tn[free]
    free_tree = cKDTree(Tf)
    coarse_free = cKDTree(Tf[sub])
    jaws = []
    for angle in options.jaw_angles_deg:
        Rj = rotation_about(axis, -angle)
        J0 = Similarity(1.0, Rj, hinge - Rj @ hinge).then(S)
        # The mandible keeps the cranium's scale: one skull, one size.
        J, _ = similarity_icp(M, Mn, Tf[sub], Tfn[sub], init=J0, dst_tree=coarse_free, max_dist=15.0,
                              iterations=15, scale=S.scale, progress=scaled(progress, 0.45, 0.5))  # fmt: skip
        jaws.append((_overlap(J, M, Mn, free_tree, Tfn), J, angle))
    jaws.sort(key=lambda j: -j[0])
    J, _ = similarity_icp(M, Mn, Tf, Tfn, init=jaws[0][1], dst_tree=free_tree, max_dist=8.0, iterations=15,
                          scale=S.scale, progress=scaled(progress, 0.5, 0.55))  # fmt: skip
    jaw_overlap = _overlap(J, M, Mn, tree, Tn)
    rigid_points = np.where((Ap == MANDIBLE)[:, None], J.apply(A), S.apply(A))
    rigid_normals = np.where((Ap == MANDIBLE)[:, None], J.apply_vectors(An), S.apply_vectors(An))
    t_rigid = time.perf_counter() - t0
    # Each part pairs with the bone the other's rigid fit does not cover (as the mandible's rigid fit did).
    jaw_free = cKDTree(J.apply(M)).query(T, distance_upper_bound=CRANIUM_COVERS_MM)[0] >= CRANIUM_COVERS_MM
    moved, nr = nonrigid(rigid_points, rigid_normals, T, Tn, sigmas=options.sigmas_mm, max_dist=options.max_dist_mm,
                         iterations=options.iterations, parts=Ap, dst_tree=tree,
                         part_targets={MANDIBLE: free, CRANIUM: jaw_free},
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
        "made_on": made_on(atlas, skull, options),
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


def carried_directions(atlas: SkullAtlas, registration: Registration,
                       normal_radius_mm: float = 5.0) -> dict[str, tuple[float, float, float]]:  # fmt: skip
    """Per catalogue landmark of `atlas`, its depth direction on the reference skull (the fit's own rule,
    :func:`.reconstruct.depth_directions`, at `normal_radius_mm`) carried onto the registered skull: the
    registration's motion of the landmark's part and its field, applied to the landmark and to a point 2 mm out
    along the direction (unit vectors, LPS). The fit takes them as `ReconstructOptions.reference_directions`."""
    from .reconstruct import ReconstructOptions, SkullContext, depth_directions

    names = [n for n in skull_landmark_ids() if n in atlas.landmarks]
    if not names:
        return {}
    points = np.array([atlas.landmarks[n] for n in names])
    own = depth_directions(SkullContext(atlas.mesh), ReconstructOptions(normal_radius_mm=normal_radius_mm), names,
                           points)  # fmt: skip
    out = {}
    for name, p, n in zip(names, points, own, strict=True):
        a, b = registration.forward(np.array([p, p + 2.0 * n]), atlas.part_of(name))
        v = (b - a) / np.linalg.norm(b - a)
        out[name] = (float(v[0]), float(v[1]), float(v[2]))
    return out


# ---------------------------------------------------------------------------------------------------------------
# Orientation
# ---------------------------------------------------------------------------------------------------------------
def _frame(left: np.ndarray, anterior: np.ndarray, origin: np.ndarray) -> HeadFrame:
    left = left / np.linalg.norm(left)
    anterior = anterior - (anterior @ left) * left
    anterior /= np.linalg.norm(anterior)
    return HeadFrame(np.asarray(origin, float), left, anterior, np.cross(anterior, left))


def registered_orientation(atlas: SkullAtlas, reg: Registration) -> dict[str, Any]:
    """The head's pose in the scanner as the reference skull's registration gives it (before any landmark rule):
    the Frankfort horizontal through the reference's porions and orbitales carried into the CT, its midsagittal
    plane turned by the cranium's fit; pitch, roll and yaw against the scanner's patient axes."""
    names = ("or_L", "or_R", "po_L", "po_R")
    p = dict(zip(names, reg.forward(np.array([atlas.landmarks[n] for n in names]), CRANIUM), strict=True))
    left = reg.cranium.rotation @ np.array([1.0, 0.0, 0.0])
    frame = _frame(left, 0.5 * (p["or_L"] + p["or_R"] - p["po_L"] - p["po_R"]), np.zeros(3))
    return {**_angles(frame), "from": "the reference skull as registered: its Frankfort horizontal (porions, "
            "orbitales) and midsagittal plane", "axes": _axes_text(reg),
            "jaw_rotation_vs_cranium_deg": reg.info["mandible"]["rotation_vs_cranium_deg"]}  # fmt: skip


def _axes_text(reg: Registration) -> str:
    """Where the patient axes came from: the file, or the half-turn the registration chose and by what margin."""
    margin = reg.info["start"]["orientation_margin"]
    return ("from the file (patient axes)" if margin is None else
            f"unknown in the file: half-turn {reg.info['start']['axis_flips']} chosen, margin {100 * margin:.0f} %")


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

    def cast(self, starts_h: np.ndarray, direction: str | np.ndarray) -> np.ndarray:
        """First skull hits (head coordinates, NaN for misses) of rays from `starts_h` along a frame direction (a
        name, or a vector in head coordinates)."""
        if isinstance(direction, str):
            d = self.frame.direction(direction)
        else:
            d = np.asarray(direction, float) @ np.vstack([self.frame.left, self.frame.anterior, self.frame.superior])
            d = d / np.linalg.norm(d)
        starts = np.atleast_2d(starts_h)
        hits = self.caster.first_hit(self.frame.point(starts), np.tile(d, (len(starts), 1)))
        pts = hits.points(self.mesh)
        out = np.full_like(pts, np.nan)
        out[hits.hit] = self.frame.coords(pts[hits.hit])
        return out

    def side_image(self, s: float, y_range, z_range, res: float = 0.5, reach: float = 100.0):
        """Rays from the side (`s` = +1 left, -1 right) `reach` mm from the midline towards it, over a (y, z) grid:
        (ys, zs, hits (Z, Y, 3) head coordinates, depth along the ray (Z, Y), inf for misses)."""
        ys = np.arange(y_range[0], y_range[1] + 1e-9, res)
        zs = np.arange(z_range[0], z_range[1] + 1e-9, res)
        Y, Z = np.meshgrid(ys, zs)
        hits = self.cast(np.stack([np.full(Y.size, s * reach), Y.ravel(), Z.ravel()], 1), (-s, 0.0, 0.0))
        hits = hits.reshape(*Y.shape, 3)
        depth = np.where(np.isfinite(hits[..., 0]), reach - s * hits[..., 0], np.inf)
        return ys, zs, hits, depth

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


def _infradentale(surf: _Surface, volume: Volume, pog_h: np.ndarray):
    """Infradentale on the mandible's midline front profile (within 2.5 mm of the midline, so the lower central
    incisors' labial faces count), from the pogonion 35 mm up: with lower incisors — enamel (ENAMEL_HU) in the CT
    1-2 mm beneath the profile — the lowest end of their enamel, the cemento-enamel junction (midway between the
    last sample without enamel and the first with it); without, the alveolar crest, the profile's highest point."""
    prof = _profile_front(surf, pog_h[2], pog_h[2] + 35.0, pog_h[1], "infradentale", half_width=2.5)
    prof = prof[prof[:, 2] > pog_h[2] + 2.0]
    if len(prof) < 5:
        return None, 0.0, "infradentale: no midline profile above the pogonion"
    beneath = np.concatenate([prof - np.array([0.0, d, 0.0]) for d in (1.0, 1.5, 2.0)])
    hu = interpolated(volume, surf.frame.point(beneath), beyond="nearest").reshape(3, -1).max(0)
    enamel = np.flatnonzero(hu >= ENAMEL_HU)
    if len(enamel) and enamel[0] > 0:
        i = int(enamel[0])
        return (surf.frame.point(0.5 * (prof[i - 1] + prof[i])[None])[0], 1.0,
                "infradentale: the lower central incisors' labial cemento-enamel junction on the midline profile "
                f"(lowest enamel, CT >= {ENAMEL_HU:.0f} HU 1-2 mm beneath the surface)")
    if len(enamel):
        return None, 0.0, "infradentale: enamel from the profile's start (no junction above the pogonion)"
    j = int(np.argmax(prof[:, 2]))
    edge = prof[j, 2] > pog_h[2] + 34.0  # the bone goes on above the window: no crest found in it
    return (surf.frame.point(prof[j][None])[0], 0.6 if edge else 1.0,
            "infradentale: no lower incisors (no enamel beneath the profile), so the alveolar crest stands in: the "
            "highest point of the midline front profile" + (" [at the window's edge]" if edge else ""))


def detect_landmarks(skull: Mesh, *, field_of_view: FieldOfView | None = None, atlas: SkullAtlas | None = None,
                     options: DetectOptions = DetectOptions(),
                     registration: Registration | None = None,
                     volume: Volume | None = None,
                     progress: Progress | None = None) -> Detection:  # fmt: skip
    """Place the catalogue's 38 skull landmarks on `skull` (LPS mm) with confidences and reasons.

    `field_of_view` (the CT's grid, :meth:`FieldOfView.of`) lets the detector tell anatomy that is missing from
    anatomy that is cut off by the scanned box: a landmark whose surroundings (its 15 mm on the reference, as
    registered) lie more than a quarter outside the box, or which itself lies within two voxels of its faces, is
    undefined. `volume` (the CT the skull came from) lets the infradentale's rule tell teeth from bone (see
    :func:`_infradentale`); without it id keeps the registration's point. `progress` is called throughout the
    registration (see :func:`register_atlas`) and may raise to stop the detection.
    """
    t0 = time.perf_counter()
    atlas = atlas or load_atlas()
    reg = registration or register_atlas(atlas, skull, options, progress=scaled(progress, 0.0, 0.92))
    t_reg = time.perf_counter() - t0
    closest = ClosestPoint(skull)
    vertex_part = _part_of_vertices(skull, reg)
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
        q, snap = _snap(closest, p, part, vertex_part, skull.vertices)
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
        pos[name] = q if name not in HELPERS else p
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
    jaw_rot = reg.mandible.rotation @ reg.cranium.rotation.T
    mand = (reg.parts == MANDIBLE) & paired
    mplane = symmetry_plane(reg.moved[mand], guess_normal=jaw_rot @ left) if mand.sum() >= 30 else None

    def frames(pos, status):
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
        if mplane is None:
            return frame, frame, fh_source, origin
        m_origin = origin - (origin @ mplane["normal"] - mplane["d"]) * mplane["normal"]
        return frame, _frame(mplane["normal"], jaw_rot @ frame.anterior, m_origin), fh_source, origin

    frame, mframe, fh_source, origin = frames(pos, status)
    caster = RayCaster(skull)
    if options.rules:
        # The Frankfort plane runs through the porions and orbitales: their rules first, on copies, and the frame
        # again through what they found (a registration's orbitale 12 mm off tilts the frame by 5 degrees).
        # (A second pass moves the frame's points by < 0.3 mm on the two landmarked heads.)
        trial = [dict(pos), dict(conf), dict(why), dict(status)]
        _apply_rules(skull, caster, frame, mframe, *trial, vertex_part, only=FRANKFORT_RULES)
        frame, mframe, fh_source, origin = frames(trial[0], trial[3])
        fh_source += " (as their rules place them)"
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
        "axes": _axes_text(reg) + (" (ambiguous: confidences halved)" if ambiguous else ""),
        "jaw_rotation_vs_cranium_deg": reg.info["mandible"]["rotation_vs_cranium_deg"],
    }  # fmt: skip
    t_orient = time.perf_counter() - t
    tick(progress, 0.96, "rules and guides")
    t = time.perf_counter()
    if options.rules:
        _apply_rules(skull, caster, frame, mframe, pos, conf, why, status, vertex_part, volume=volume)
    if ambiguous:  # after the rules, which rebuild the confidences of the points they move
        for name in conf:
            if status[name] == "defined":
                conf[name] = round(0.5 * conf[name], 2)
                why[name] += (f"; the scan has no orientation and the best half-turn fits only {100 * margin:.0f} % "
                              "better than the next: check the axes")
    _check_bosses(frame, pos, conf, why, status)
    face = reg.info["start"]["face_overlap_3mm"]
    if face < options.min_face_overlap:
        for name in conf:
            if status[name] == "defined":
                conf[name] = round(0.5 * conf[name], 2)
                why[name] += (f"; only {100 * face:.0f} % of the reference skull's face found bone within 3 mm: the "
                              "registration may have settled wrongly (confidences halved)")
    orientation["face_overlap_3mm"] = face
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


def _snap(closest: ClosestPoint, p: np.ndarray, part: int, vertex_part: np.ndarray,
          vertices: np.ndarray) -> tuple[np.ndarray, float]:  # fmt: skip
    """The closest point of the CT skull to a carried landmark `p` of `part`, and how far it is; on the part's
    own bone: a mandible landmark carried into the gap of an open mouth is nearer the maxilla than the alveolar
    crest it belongs to (the reference has teeth, the CT may not), and the other way round. Where the closest
    point lies on the other part's bone, the nearest vertex of its own part is taken."""
    d, q, _ = closest.query(p[None])
    own = np.flatnonzero(vertex_part == part)
    if not len(own):
        return q[0], float(d[0])
    j = int(np.argmin(np.linalg.norm(vertices[own] - q[0], axis=1)))
    if np.linalg.norm(vertices[own[j]] - q[0]) < 2.0:  # on its own part's bone (within a couple of edges)
        return q[0], float(d[0])
    k = own[int(np.argmin(np.linalg.norm(vertices[own] - p, axis=1)))]
    return vertices[k], float(np.linalg.norm(vertices[k] - p))


def _part_of_vertices(skull: Mesh, reg: Registration, near_mm: float = 15.0) -> np.ndarray:
    """Per CT skull vertex: the part (CRANIUM, MANDIBLE) of the nearest registered reference sample, -1 where
    none lies within `near_mm`; then a connected piece of the surface that is mostly (> 80 %) mandible is mandible
    throughout (the mandible of an open mouth is a piece of its own, and its vertices where the registration is a
    few mm off would otherwise go to the cranium or to neither; a closed mouth joins it to the cranium through the
    teeth, and then the vertices keep their own labels)."""
    d, i = cKDTree(reg.moved).query(skull.vertices, distance_upper_bound=near_mm)
    ok = np.isfinite(d)
    part = np.where(ok, reg.parts[np.where(ok, i, 0)], -1)
    if len(skull.faces):
        piece = np.full(len(skull.vertices), -1)
        piece[skull.faces.ravel()] = np.repeat(skull.face_regions(), 3)
        for k in np.unique(piece[piece >= 0]):
            mine = piece == k
            if (part[mine] == MANDIBLE).mean() > 0.8:
                part[mine] = MANDIBLE
    return part


#: A rule's point farther than this from the registration's is not taken (measured: correct moves on the two
#: landmarked heads are <= 8 mm; failed rules land 15-50 mm away).
RULE_MAX_MOVE_MM = 15.0
#: How far the infradentale's rule may move the registration's point (and the scale of the confidence it loses by
#: moving): a reference skull knows one dentition, and an edentulous crest lies 10-15 mm lower and further back
#: than a dentate jaw's cemento-enamel junction, which the rule finds in the CT.
DENTITION_MAX_MOVE_MM = 25.0
#: Enamel in the CT 1-2 mm beneath a tooth's labial surface (the sample: enamel ~2300 HU, root dentine ~1550 HU);
#: the sample's reference infradentale was placed at the same level (`scripts/place_vhf_landmarks.py`).
ENAMEL_HU = 1900.0


#: Why the endocanthion keeps the registration's point although its rule finds the bony point (within 0.5 mm of
#: both references): along that point's surface normal its skin target crosses the nasal targets. Measured on
#: rt-head-chus082: the interpolating warp folds 168 triangles instead of 13 and the face's mean |d| is 3.40 mm
#: instead of 3.08 (normal build); the fit's directions at the medial canthus are for the face-between-landmarks work.
EN_NOT_MOVED = "its skin target along the rule's surface normal folds the fit (measured on a planning CT)"

#: The rules whose landmarks define the Frankfort frame the other rules work in.
FRANKFORT_RULES = ("porion", "orbit")


def _apply_rules(skull: Mesh, caster: RayCaster, frame: HeadFrame, mframe: HeadFrame, pos, conf, why, status,
                 vertex_part: np.ndarray, *, only: tuple[str, ...] | None = None,
                 volume: Volume | None = None) -> None:  # fmt: skip
    """Refine the landmarks the catalogue defines as extremes or constructions, on the skull surface in the head
    frame (`only`: just these rule groups)."""
    cs, ms = _Surface(skull, frame, caster), _Surface(skull, mframe, caster)

    def ok(*names):
        return all(status.get(n) == "defined" for n in names)

    def run(group):
        return only is None or group in only

    def put(name, result, max_move=RULE_MAX_MOVE_MM, move_scale=10.0):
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
        if moved > max_move:
            # A rule that lands this far from the registration has most likely followed other anatomy (an orbit
            # opening merged with the sinus where the floor is lost); the registration's point is kept, in doubt.
            conf[name] = round(0.5 * conf[name], 2)
            why[name] += (f"; rule not applied: its point ({text.split(': ', 1)[0]}) lies {moved:.0f} mm from the "
                          "registration's, farther than it can be trusted")
            return
        pos[name] = p
        # Agreement between the rule and the registration supports the point; a large move lowers confidence.
        conf[name] = round(float(np.clip(quality * (0.5 + 0.5 * conf[name]) * np.exp(-((moved / move_scale) ** 2)),
                                         0, 1)), 2)  # fmt: skip
        why[name] = f"{text}; {moved:.1f} mm from the registration's point"

    def check(name, result, why_kept):
        """A rule's point that is not taken: it only tells how far the registration's point is from it."""
        p, _, text = result
        if p is None:
            return
        apart = float(np.linalg.norm(p - pos[name]))
        conf[name] = round(float(conf[name] * np.exp(-((max(apart - 2.0, 0.0) / 4.0) ** 2))), 2)
        why[name] += f"; {apart:.1f} mm from where its rule puts it ({text.split(': ', 1)[0]}), kept: {why_kept}"

    def hc(name):
        return cs.frame.coords(pos[name][None])[0]

    def hm(name):
        return ms.frame.coords(pos[name][None])[0]

    sides = (("L", 1.0), ("R", -1.0))
    for side, s in sides:
        names = [f"{b}_{side}" for b in ("or", "sci", "ex", "en") if ok(f"{b}_{side}")]
        if run("orbit") and ok(f"or_{side}", f"sci_{side}"):
            found = _orbit(cs, s, np.mean([hc(n) for n in names], axis=0))
            for n in names:
                if n.startswith("en_"):
                    check(n, found["en"], EN_NOT_MOVED)
                else:
                    put(n, found[n.split("_")[0]])
        if run("porion") and ok(f"po_{side}"):
            put(f"po_{side}", _porion(cs, s, hc(f"po_{side}")))
    if only is not None:
        return
    # Midline: x = 0 is the symmetry plane (both frames' origins lie on their planes).
    if ok("na"):
        put("na", _rhinion(cs, hc("na")))
    if ok("g", "sci_L", "sci_R"):
        # Between the supraorbital ridges: from 5 mm below to 20 mm above their mean height (as the references).
        sci_z = 0.5 * (hc("sci_L")[2] + hc("sci_R")[2])
        put("g", _most_anterior(cs, np.array([0.0, hc("g")[1], sci_z + 7.5]), 12.5,
                                "glabella: most anterior point of the midline profile between the supraorbital "
                                "ridges (5 mm below to 20 mm above their mean height)"))  # fmt: skip
    elif ok("g"):
        put("g", _most_anterior(cs, hc("g"), 8.0, "glabella: most anterior point of the midline profile between "
                                "the supraorbital ridges (8 mm above and below the registration's height)"))
    if ok("g", "na", "n"):
        put("n", _deepest(cs, hc("na"), hc("g"), "nasion: deepest point of the midline nasal-root concavity "
                          "between na and g"))  # fmt: skip
    # On the cranium's own bone: rays up to the upper ridge must not meet the lower teeth of a closed mouth.
    cranium = _part_surface(skull, vertex_part, CRANIUM, frame) if ok("a") else None
    if cranium is not None:
        found = _maxilla_midline(cranium, hc("a"), hc("na")[2] if ok("na") else hc("a")[2] + 25.0,
                                 hc("sd") if ok("sd") else None)  # fmt: skip
        for name in ("a", "sd"):
            if ok(name) and found is not None:
                put(name, found[name])
        if found is not None and ok("tr", "g"):
            put("tr", _supraglabella(cs, hc("g"), found["ans_h"]))
    if ok("me"):
        put("me", _lowest(ms, hm("me"), 8.0, "menton: lowest point of the symphysis on the mandible's midsagittal "
                          "plane (8 mm front and back)"))  # fmt: skip
    if ok("pog"):
        put("pog", _most_anterior(ms, hm("pog"), 6.0, "pogonion: most anterior point of the chin on the mandible's "
                                  "midsagittal profile (6 mm above and below)"))  # fmt: skip
    mandible = _part_surface(skull, vertex_part, MANDIBLE, mframe) if ok("pog", "id") and volume is not None else None
    if mandible is not None:  # its own bone only: the upper incisors stand in front of the lowers' crowns
        put("id", _infradentale(mandible, volume, hm("pog")), max_move=DENTITION_MAX_MOVE_MM,
            move_scale=DENTITION_MAX_MOVE_MM)
    elif ok("pog", "id") and volume is None:
        why["id"] += "; its rule (teeth or crest) needs the CT, which was not given: the registration's point"
    if ok("pog", "id", "b"):
        put("b", _deepest(ms, hm("pog"), hm("id"), "supramentale: deepest point, behind the chord pog-id, of the "
                          "anterior envelope of the mandible within 2.5 mm of its midline (so the gap between the "
                          "incisors does not count)", half_width=2.5))  # fmt: skip
    for side, s in sides:
        if ok(f"zy_{side}"):
            put(f"zy_{side}", _extreme(cs, hc(f"zy_{side}"), (8.0, 10.0, 5.0), (s, 0, 0),
                                       "zygion: most lateral point of the zygomatic arch (10 mm front and back, 5 mm "
                                       "up and down of the registration's point)"))  # fmt: skip
        if ok(f"po_{side}", f"sg_{side}"):
            po = hc(f"po_{side}")
            put(f"sg_{side}", _first_bone(cs, [s * 100.0, po[1] + 6.0, po[2] + 6.0], (-s, 0.0, 0.0),
                                          "supraglenoid: the lateral skull surface 6 mm in front of and 6 mm above "
                                          "the porion (ray from the side)"))  # fmt: skip
        if ok(f"po_{side}", f"mp_{side}"):
            put(f"mp_{side}", _mastoid(cs, s, hc(f"po_{side}")))
        if ok(f"ex_{side}", f"or_{side}"):
            ex, orb = hc(f"ex_{side}"), hc(f"or_{side}")
            if ok(f"lo_{side}"):
                d = np.array([-s, -1.0, 0.0]) / np.sqrt(2.0)  # from anterolateral
                put(f"lo_{side}", _first_bone(cs, np.array([ex[0], ex[1], orb[2] - 10.0]) - 30.0 * d, d,
                                              "lateral orbit: on the vertical line dropped from the lateral orbital "
                                              "margin (through ex), 10 mm below the orbit's lowest margin (or), on "
                                              "the zygoma's anterolateral surface (ray from anterolateral, 45 deg)"))
            if ok(f"im_{side}"):
                put(f"im_{side}", _inferior_malar(cs, 0.5 * (orb[0] + ex[0]), orb))
    if ok("po_L", "po_R", "me"):
        ear = 0.5 * (hc("po_L") + hc("po_R"))
        for side, s in sides:
            if ok(f"go_{side}"):
                put(f"go_{side}", _gonion(cs, vertex_part == MANDIBLE, s, ear, hc("me")))
    if ok("po_L", "po_R", "pog") and any(ok(f"sbm2_{side}") for side, _ in sides):
        # The arch in the mandible's own midsagittal plane, upright in the Frankfort frame.
        js = _part_surface(skull, vertex_part, MANDIBLE, _frame(ms.frame.left, cs.frame.anterior, ms.frame.origin))
        if js is not None:
            ear_j = 0.5 * (js.frame.coords(pos["po_L"][None])[0] + js.frame.coords(pos["po_R"][None])[0])
            found = _lower_molar_stations(js, ms.frame, ear_j, js.frame.coords(pos["pog"][None])[0])
            for side, _ in sides:
                if ok(f"sbm2_{side}"):
                    put(f"sbm2_{side}", found[side])


def _part_surface(skull: Mesh, vertex_part: np.ndarray, part: int, frame: HeadFrame) -> _Surface | None:
    """The triangles of one part's own bone (all three corners labelled `part`) as a surface to cast rays on, or
    None when the part has (almost) none."""
    faces = skull.faces[(vertex_part[skull.faces] == part).all(axis=1)]
    if len(faces) <= 100:
        return None
    mesh = Mesh(skull.vertices, faces)
    return _Surface(mesh, frame, RayCaster(mesh))


def mask_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index pairs of the True runs of a 1-D mask."""
    edges = np.diff(np.r_[0, mask.astype(int), 0])
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True))


#: The midline maxilla's front lies within this depth behind the registration's A point (the concavity is 2-6 mm
#: deep); rays through the piriform aperture run on into the nasal cavity (on the CTs 20-30 mm deeper) and so split
#: the profile into the nasal bones above and the maxilla below. The reference skull has bone of the septum 8-12 mm
#: behind the aperture: there the split fails and the rule's point, far from the registration's, is not taken.
MAXILLA_DEPTH_MM = 10.0

#: The anterior nasal spine's tip lies within this height of the top of the midline maxilla's profile.
SPINE_MM = 8.0

#: An upper central incisor's crown is 10-11 mm tall: a ridge's lowest point farther than this from the
#: registration's supradentale is an incisal edge, not the alveolar crest.
SD_CREST_MM = 6.0


def _maxilla_midline(surf: _Surface, a_h: np.ndarray, na_z: float, sd_h: np.ndarray | None) -> dict | None:
    """The anterior nasal spine's tip (most anterior point of the top SPINE_MM of the midline maxilla's unbroken
    profile below the piriform aperture), the A point and supradentale, as the references construct them: A is
    the deepest point of the concavity
    between the alveolar process's most anterior point (3 mm or more below the spine's tip) and the tip, raised to
    the highest point within 0.25 mm of that depth; sd the lowest point of the midline alveolar ridge (rays up
    from below, 2 mm in front of to 14 mm behind the tip). On a dentate maxilla the ridge's lowest point is the
    incisal edge, not the crest between the incisors: sd's rule is only taken within SD_CREST_MM of the
    registration's point."""
    step = 0.25
    prof = surf.front_profile(a_h[2] - 30.0, na_z - 3.0, a_h[1] + 40.0, step=step)
    front = np.isfinite(prof[:, 1]) & (prof[:, 1] > a_h[1] - MAXILLA_DEPTH_MM)
    runs = [r for r in mask_runs(front) if r[1] - r[0] >= 12]
    if not runs:
        return None
    m0, m1 = max(runs, key=lambda r: prof[r[0]:r[1], 1].max())  # the run holding the spine: the most anterior
    mx = prof[m0:m1]
    # The spine's tip lies at the top of the run, where the aperture's lower margin is; lower down, incisor crowns
    # can stand further forward.
    top = max(0, len(mx) - int(SPINE_MM / step))
    ans = top + int(np.argmax(mx[top:, 1]))
    if ans < 13:
        return None  # no alveolar process below the tip in view
    pr = int(np.argmax(mx[: ans - 12, 1]))
    seg = mx[pr:ans + 1]
    deepest = float(seg[:, 1].min())
    a_i = pr + int(np.nonzero(seg[:, 1] <= deepest + 0.25)[0].max())
    out = {"ans_h": mx[ans],
           "a": (surf.frame.point(mx[a_i][None])[0], 1.0,
                 "mid-philtrum (A point): deepest point of the midline concavity between the alveolar process's "
                 "most anterior point and the anterior nasal spine's tip, as high as it stays within 0.25 mm of "
                 f"that depth ({mx[ans, 1] - deepest:.1f} mm behind the tip)")}  # fmt: skip
    ys = np.arange(mx[ans, 1] - 14.0, mx[ans, 1] + 2.0 + 1e-9, step)
    hits = surf.cast(np.stack([np.zeros_like(ys), ys, np.full_like(ys, mx[0, 2] - 6.0)], 1), "superior")
    hits = hits[np.isfinite(hits[:, 0]) & (hits[:, 2] < mx[0, 2] + 19.0)]
    if len(hits) == 0:
        out["sd"] = (None, 0.0, "supradentale: no alveolar ridge above the search line")
    else:
        low = hits[int(np.argmin(hits[:, 2]))]
        why = ("supradentale: lowest point of the midline alveolar ridge (rays up from below, 14 mm behind to 2 mm "
               "in front of the spine's tip); the crest stands in where there are no incisors")
        if sd_h is not None and np.linalg.norm(low - sd_h) > SD_CREST_MM:
            out["sd"] = (None, 0.0, f"{why}: its point lies {np.linalg.norm(low - sd_h):.0f} mm from the "
                         "registration's, an incisal edge rather than the crest")
        else:
            out["sd"] = (surf.frame.point(low[None])[0], 1.0, why)
    return out


def _rhinion(surf: _Surface, na_h: np.ndarray):
    """Rhinion, as the references place it: the lowest midline ray that still meets the nasal bones before the
    profile drops into the piriform aperture (the lower end of the run of forward bone nearest the registration's
    point that continues upwards to the nasal root)."""
    step = 0.25
    prof = surf.front_profile(na_h[2] - 15.0, na_h[2] + 15.0, na_h[1] + 40.0, step=step)
    front = np.isfinite(prof[:, 1]) & (prof[:, 1] > na_h[1] - 2 * MAXILLA_DEPTH_MM)
    top = len(prof)
    runs = [r for r in mask_runs(front) if r[1] == top]  # reaching the window's top: the nasal bones and the frontal
    why = ("rhinion: the lower end of the nasal bones, the lowest midline ray that still meets them before the "
           "profile drops into the piriform aperture")
    if not runs or runs[0][0] == 0:
        return None, 0.0, f"{why}: no aperture below the nasal bones within 15 mm of the registration's point"
    return surf.frame.point(prof[runs[0][0]][None])[0], 1.0, why


def _supraglabella(surf: _Surface, g_h: np.ndarray, ans_h: np.ndarray):
    """Supraglabella at the hairline by the facial-thirds canon, as the references place it: the midline frontal
    profile as high above glabella as the spine's tip (subnasale) lies below it."""
    z = g_h[2] + (g_h[2] - ans_h[2])
    prof = _profile_front(surf, z - 0.5, z + 0.5, g_h[1], "supraglabella", reach=30.0)
    why = (f"supraglabella: the midline frontal profile {g_h[2] - ans_h[2]:.0f} mm above glabella (facial thirds: "
           "hairline to glabella = glabella to subnasale, subnasale ~ the spine's tip; a population rule, SD 5-8 mm "
           "in height)")
    if len(prof) == 0:
        return None, 0.0, f"{why}: no frontal bone at that height"
    return surf.frame.point(prof[len(prof) // 2][None])[0], 1.0, why


#: The frontal bosses lie 20-55 mm above the supraorbital margins (the references' window); a point from the
#: registration lower than this above them is not a boss.
MIN_BOSS_HEIGHT_MM = 15.0


def _first_bone(surf: _Surface, start_h, direction_h, why: str):
    """A rule's result for the first skull surface met from `start_h` along `direction_h` (head coordinates)."""
    hit = surf.cast(np.asarray(start_h, float), direction_h)[0]
    return (surf.frame.point(hit[None])[0], 1.0, why) if np.isfinite(hit[0]) else (None, 0.0, f"{why}: no bone met")


def _check_bosses(frame: HeadFrame, pos, conf, why, status) -> None:
    """Undefine a frontal eminence that sits less than MIN_BOSS_HEIGHT_MM above the supraorbital margins: where
    the scan stops above the brows, the registration squeezes the reference's forehead into what is left."""
    sci = [frame.coords(pos[n][None])[0][2] for n in ("sci_L", "sci_R") if status.get(n) == "defined"]
    if not sci:
        return
    for name in ("fe_L", "fe_R"):
        if status.get(name) != "defined":
            continue
        above = frame.coords(pos[name][None])[0][2] - float(np.mean(sci))
        if above < MIN_BOSS_HEIGHT_MM:
            pos[name], conf[name], status[name] = np.full(3, np.nan), 0.0, "undefined"
            why[name] = (f"not a frontal boss: the registration's point lies {above:.0f} mm above the supraorbital "
                         "margins (the bosses lie 20-55 mm above them): the forehead is cut off or squeezed by the fit")


#: How far from the registration's porion the ear canal's opening is looked for (measured: the registration is
#: up to 8 mm off on a head the reference skull was not built from).
PORION_SEARCH_MM = 9.0


def _porion(surf: _Surface, s: float, po_h: np.ndarray):
    """Porion: the top of the bony external auditory meatus at its lateral opening. In a side view 15 mm around
    the registration's point, the meatus is the opening (3-15 mm across, within PORION_SEARCH_MM of that point) whose
    rays go >= 10 mm deeper than the surface around it (median depth 6-10 mm from the centre), or 15 or 20 mm where
    the shallower opening joins the gap behind the condyle; porion is the first point above the opening's top
    centre that is back on that surface (within 3 mm of its depth)."""
    why = ("porion: top of the external auditory meatus at its lateral opening (side view; the opening = rays >= 10 "
           "mm deeper than the surrounding surface; the first surface point above its top centre)")
    ys, zs, hits, depth = surf.side_image(s, (po_h[1] - 15.0, po_h[1] + 15.0), (po_h[2] - 15.0, po_h[2] + 15.0))
    Y, Z = np.meshgrid(ys - po_h[1], zs - po_h[2])
    r = np.hypot(Y, Z)
    ring_d = depth[(r > 6) & (r < 10) & np.isfinite(depth)]
    if len(ring_d) < 20:
        return None, 0.0, f"{why}: no surface around the registration's point"
    ring = float(np.median(ring_d))

    def meatus_sized(comp):  # the bony meatus is ~5-10 mm across
        return all(3.0 <= np.ptp(v[comp]) <= 15.0 for v in (Y, Z))

    # The opening may join the gap behind the condyle; deeper thresholds part them (the canal runs > 20 mm in).
    hole = None
    for extra in (10.0, 15.0, 20.0):
        deep = depth > ring + extra
        # Each deep region reaching the search disc is tried, the nearest first, until one is of a meatus's size;
        # from its innermost ray that ends in bone (the canal ends in bone; rays through a gap meet nothing), which
        # survives the erosions that part it from a neighbouring gap.
        labels, _ = ndimage.label(deep)
        seeds = []
        for k in np.unique(labels[deep & (r < PORION_SEARCH_MM)]):
            inner = ndimage.distance_transform_edt(labels == k)
            cand = np.where(np.isfinite(depth) & (r < PORION_SEARCH_MM), inner, 0.0)
            if cand.max() > 0:
                seeds.append((float(r[labels == k].min()), np.unravel_index(int(np.argmax(cand)), depth.shape)))
        for _, seed in sorted(seeds, key=lambda t: t[0]):
            hole = _opening(deep, seed, meatus_sized)
            if hole is not None:
                break
        if hole is not None:
            break
    if hole is None:
        return None, 0.0, (f"{why}: no opening of a meatus's size within {PORION_SEARCH_MM:g} mm of the "
                           "registration's point")
    # The surface level again around the opening found (the registration's point may be 8 mm off it).
    rh = np.hypot(Y - Y[hole].mean(), Z - Z[hole].mean())
    around = depth[(rh > 6) & (rh < 10) & np.isfinite(depth) & ~hole]
    ring = float(np.median(around)) if len(around) >= 20 else ring
    top = Z[hole].max()
    i_col = int(np.argmin(np.abs(Y[0] - Y[hole & (Z == top)].mean())))
    j = int(np.argmin(np.abs(Z[:, 0] - top)))
    while j < len(zs) - 1 and not depth[j, i_col] <= ring + 3.0:
        j += 1
    if not np.isfinite(hits[j, i_col, 0]):
        return None, 0.0, f"{why}: no surface above the opening"
    return surf.frame.point(hits[j, i_col][None])[0], 1.0, why


def _mastoid(surf: _Surface, s: float, po_h: np.ndarray):
    """Mastoid process: the most lateral point, 2-30 mm behind the porion, at the process's mid-height (halfway
    between the porion and the mastoid tip, the lowest bone 2-30 mm behind and 45-60 mm lateral)."""
    why = ("mastoid process: the most lateral point (side rays 2-30 mm behind the porion) at the process's "
           "mid-height, halfway between the porion and the mastoid tip")
    Y, X = np.meshgrid(np.arange(po_h[1] - 30.0, po_h[1] - 2.0 + 1e-9, 0.5), np.arange(45.0, 60.0 + 1e-9, 0.5))
    up = surf.cast(np.stack([s * X.ravel(), Y.ravel(), np.full(X.size, po_h[2] - 60.0)], 1), "superior")
    up = up[np.isfinite(up[:, 2])]
    if len(up) == 0:
        return None, 0.0, f"{why}: no mastoid tip found"
    z_mid = 0.5 * (po_h[2] + up[:, 2].min())
    ys, _, hits, depth = surf.side_image(s, (po_h[1] - 30.0, po_h[1] - 2.0), (z_mid, z_mid))
    if not np.isfinite(depth[0]).any():
        return None, 0.0, f"{why}: no bone at mid-height"
    # The lateral surface is nearly flat along the process: the middle of the points within 0.5 mm of the most
    # lateral one (an arg-max alone jumps along that plateau with a degree of frame yaw).
    top = np.nonzero(depth[0] <= depth[0].min() + 0.5)[0]
    i = int(top[len(top) // 2])
    return surf.frame.point(hits[0, i][None])[0], 1.0, f"{why} (tip {po_h[2] - up[:, 2].min():.0f} mm below it)"


def _support(surf: _Surface, through_h, d_h, span_h, s_values, back: float = 40.0):
    """The extreme point along `d_h` of the surface crossed by the lines ``through + s * span`` (head coordinates):
    rays along -d from `back` mm out; the hit nearest its start. Returns the head-coordinate point or None."""
    d = np.asarray(d_h, float) / np.linalg.norm(d_h)
    starts = np.asarray(through_h, float) + np.outer(s_values, span_h) + back * d
    hits = surf.cast(starts, -d)
    ok = np.isfinite(hits[:, 0])
    if not ok.any():
        return None
    t = np.where(ok, np.einsum("ij,j->i", starts - np.nan_to_num(hits), d), np.inf)
    return hits[int(np.argmin(t))]


def _opening(deep: np.ndarray, seed: tuple[int, int], plausible) -> np.ndarray | None:
    """The opening (connected deep rays, holes filled) of a range image around pixel `seed`, inside the view.

    Where thin walls are lost (3 mm slices, or a bone level above them), an opening leaks into the cavities next
    to it through narrow gaps: it is eroded by 1, 2, 3 pixels until it no longer reaches the view's edge and
    `plausible(opening)` holds, and grown back inside the deep rays (the opening without what a narrow bridge
    joined to it). None if no erosion separates it."""
    for e in (0, 2, 4, 6):
        core = ndimage.binary_erosion(deep, iterations=e) if e else deep
        labels, _ = ndimage.label(core)
        if labels[seed] == 0:
            continue
        comp = labels == labels[seed]
        if e:
            comp = ndimage.binary_dilation(comp, iterations=e) & deep
        comp = ndimage.binary_fill_holes(comp)
        if not (comp[0].any() or comp[-1].any() or comp[:, 0].any() or comp[:, -1].any()) and plausible(comp):
            return comp
    return None


def _orbit(surf: _Surface, s: float, centre_h: np.ndarray) -> dict[str, tuple]:
    """The orbit's margin crests: or, sci, en, ex (each (point LPS or None, quality, reason)).

    The opening: a view along the orbit's axis (posterior, turned 20 deg medially), 80 x 64 mm around the
    registration's orbit centre; the opening is the connected region around the centre whose rays go >= 20 mm
    deeper than the shallowest 2 % (brow and cheek), holes filled; the margin = hits just outside it. or / sci: in
    parasagittal sections 1 mm apart across the middle third of the opening's width, the crest is the extreme point
    towards anterior-superior (lower margin) or anterior-inferior (upper margin); or = the lowest lower crest (the
    middle of the lowest stretch where the margin is flat, :func:`lowest_stretch`), sci = the highest upper crest.
    ex: the most anterior point of the lateral rim at the opening's mid-height; en: the extreme point towards
    anterior-lateral (45 deg) of the medial rim there.
    """
    a = np.radians(20.0)
    d = np.array([-s * np.sin(a), -np.cos(a), 0.0])  # into the orbit
    u_ax = np.array([np.cos(a), -s * np.sin(a), 0.0])  # across the view (towards the left for both sides)
    us, vs = np.arange(-40.0, 40.0 + 1e-9, 0.5), np.arange(-32.0, 32.0 + 1e-9, 0.5)
    U, V = np.meshgrid(us, vs)
    starts = centre_h + U.ravel()[:, None] * u_ax + V.ravel()[:, None] * np.array([0.0, 0.0, 1.0]) - 60.0 * d
    hits = surf.cast(starts, d).reshape(*U.shape, 3)
    t = np.where(np.isfinite(hits[..., 0]), np.einsum("ijk,k->ij", np.nan_to_num(hits) - starts.reshape(
        *U.shape, 3), d), np.inf)  # fmt: skip
    fail = "orbit: no opening found around the registration's orbit centre"
    if not np.isfinite(t).any():
        return dict.fromkeys(("or", "sci", "ex", "en"), (None, 0.0, fail))
    deep = t > np.percentile(t[np.isfinite(t)], 2) + 20.0

    def orbit_sized(comp):  # width, height (mm) of an adult orbit: ~40 x 35 mm
        rows, cols = np.nonzero(comp.any(axis=1))[0], np.nonzero(comp.any(axis=0))[0]
        return 0.5 * np.ptp(cols) < 55.0 and 0.5 * np.ptp(rows) < 48.0

    comp = _opening(deep, (np.argmin(np.abs(vs)), np.argmin(np.abs(us))), orbit_sized)
    if comp is None:
        return dict.fromkeys(("or", "sci", "ex", "en"), (None, 0.0, "orbit: no opening around the registration's "
                                                          "orbit centre of an orbit's size inside the 80 x 64 mm "
                                                          "view"))
    rim = hits[ndimage.binary_dilation(comp) & ~deep]  # not the deep rays a bridge cut off: they end in a cavity
    rim = rim[np.isfinite(rim[:, 0])]
    x0, x1 = rim[:, 0].min(), rim[:, 0].max()
    zc = 0.5 * (rim[:, 2].min() + rim[:, 2].max())
    lower, upper = [], []
    for x in np.arange(x0 + (x1 - x0) / 3, x1 - (x1 - x0) / 3 + 1e-9, 1.0):
        near = rim[np.abs(rim[:, 0] - x) < 1.0]
        lo_, hi_ = near[near[:, 2] < zc], near[near[:, 2] > zc]
        sv = np.arange(-8.0, 8.0 + 1e-9, 0.25)
        if len(lo_):
            q = lo_[np.argmin(lo_[:, 2])]
            p = _support(surf, [x, q[1], q[2]], [0, 1, 1], np.array([0, -1, 1]) / np.sqrt(2), sv)
            if p is not None:
                lower.append(p)
        if len(hi_):
            q = hi_[np.argmax(hi_[:, 2])]
            p = _support(surf, [x, q[1], q[2]], [0, 1, -1], np.array([0, -1, -1]) / np.sqrt(2), sv)
            if p is not None:
                upper.append(p)
    out = {}
    pt = surf.frame.point
    text = "orbit margin in the view along its axis (posterior, 20 deg medially)"
    out["or"] = (pt(lower[lowest_stretch(np.array(lower)[:, [0, 2]])][None])[0], 1.0, "orbitale: the lowest "
                 "crest of the lower margin (extreme towards anterior-superior in parasagittal sections across its "
                 f"middle third; the middle of its flat bottom; {text})") \
        if lower else (None, 0.0, "no lower margin crest")
    out["sci"] = (pt(max(upper, key=lambda p: p[2])[None])[0], 1.0, "supraorbital: the highest crest of the upper "
                  f"margin (extreme towards anterior-inferior in parasagittal sections; {text})") \
        if upper else (None, 0.0, "no upper margin crest")
    half = 0.5 * (x0 + x1)
    band = np.abs(rim[:, 2] - zc) < 3.0
    lateral, medial = rim[band & (s * (rim[:, 0] - half) > 0)], rim[band & (s * (rim[:, 0] - half) < 0)]
    ex = en = None
    if len(lateral):
        lat = lateral[np.argmax(s * lateral[:, 0])]
        ex = _support(surf, [lat[0], lat[1], zc], [0, 1, 0], [s, 0, 0], np.arange(-10.0, 6.0 + 1e-9, 0.25))
    if len(medial):
        med = medial[np.argmin(s * medial[:, 0])]
        en = _support(surf, [med[0], med[1], zc], np.array([s, 1, 0]) / np.sqrt(2), np.array([s, -1, 0]) /
                      np.sqrt(2), np.arange(-8.0, 8.0 + 1e-9, 0.25))  # fmt: skip
    out["ex"] = (None, 0.0, "no lateral rim") if ex is None else (
        pt(ex[None])[0], 1.0, f"exocanthion (bony): the most anterior point of the lateral rim at the opening's "
        f"mid-height ({text})")
    out["en"] = (None, 0.0, "no medial rim") if en is None else (
        pt(en[None])[0], 1.0, f"endocanthion (bony): the extreme point towards anterior-lateral (45 deg) of the "
        f"medial rim at the opening's mid-height ({text})")
    return out


#: Crests this close in height to the lowest count as equally low: slice terraces and mesh noise on a 3 mm CT.
FLAT_MM = 0.5


def lowest_stretch(xz: np.ndarray) -> int:
    """Index of the lowest of a margin's crests (`xz`: one (across, height) pair per section, in order across).

    A single section's crest lower than both its neighbours is a hole or a spur in the margin, not its bottom: the
    heights are taken through a 3-section median first. Where the margin is flat, of the crests within FLAT_MM of
    the lowest, the one nearest their mean position across. (The orbit's lower margin is often flat: on a planning
    CT with 3 mm slices the lowest of crests within 2 mm of each other over 12 mm jumped by 12 mm across with a
    2 degree roll of the frame, and one section's spur lay 3 mm below its neighbours.)"""
    xz = np.asarray(xz, float)
    z = ndimage.median_filter(xz[:, 1], size=3, mode="nearest")
    low = np.flatnonzero(z <= z.min() + FLAT_MM)
    return int(low[np.argmin(np.abs(xz[low, 0] - xz[low, 0].mean()))])


def _inferior_malar(surf: _Surface, x: float, orb_h: np.ndarray):
    """Inferior malar: in the parasagittal section `x`, the lower end of the cheekbone's anterior surface below the
    orbit: of the continuous run of front-facing bone (front rays that meet bone no more than 12 mm behind
    orbitale) ending highest below the orbit, the extreme point towards anterior-inferior (45 deg)."""
    why = ("inferior malar: in the parasagittal section midway between or and ex, the lower end of the cheekbone's "
           "anterior surface (the extreme point towards anterior-inferior of the continuous front-facing bone below "
           "the orbit)")
    z = np.arange(orb_h[2] - 40.0, orb_h[2] - 4.0 + 1e-9, 0.25)
    prof = surf.cast(np.stack([np.full_like(z, x), np.full_like(z, orb_h[1] + 40.0), z], 1), "posterior")
    front = np.isfinite(prof[:, 1]) & (np.nan_to_num(prof[:, 1], nan=-1e9) > orb_h[1] - 12.0)
    labels, n = ndimage.label(front)
    if n == 0:
        return None, 0.0, f"{why}: no front-facing bone below the orbit"
    top = max(range(1, n + 1), key=lambda k: z[labels == k].max())
    seg = prof[labels == top]
    k = int(np.argmax(seg[:, 1] - seg[:, 2]))
    return surf.frame.point(seg[k][None])[0], 1.0, why


#: Mean mesio-distal crown widths of the lower permanent teeth, central incisor to second molar (mm; Wheeler's
#: Dental Anatomy, 9th ed., Table 1-1): the second molar's centre lies their sum to M1 plus half of M2 along the arch.
LOWER_CROWN_WIDTHS_MM = {"I1": 5.0, "I2": 5.5, "C": 7.0, "PM1": 7.0, "PM2": 7.0, "M1": 11.0, "M2": 10.5}


def _lower_molar_stations(surf: _Surface, jaw: HeadFrame, ear_h: np.ndarray, pog_h: np.ndarray) -> dict[str, tuple]:
    """Sub M2 on each side (point LPS or None, quality, reason), on the mandible alone (`surf`, a frame upright in
    Frankfort with the mandible's midsagittal plane).

    The alveolar arch: a height map of the mandible from above (heights more than 5 mm over the front of the arch,
    i.e. coronoids and condyles, left out); along radial lines from a point 45 mm in front of the porions every
    degree, the crest is the highest point; r(theta) of both sides (mirrored) is one 4th-degree polynomial, so the
    arch is symmetric. The second molar's station lies the mean crown widths I1..M1 + M2/2 along it from the
    midline; sbm2 is on the buccal surface of the body there, midway between the crest and the lower border.
    """
    from scipy.interpolate import RegularGridInterpolator

    why = ("sub M2: on the buccal surface of the mandibular body midway between the alveolar crest and the lower "
           "border, at the second molar's station along the arch (crest curve of a height map from above, "
           "symmetric fit; the mean crown widths I1..M1 + M2/2 from the midline, Wheeler)")
    none = {side: (None, 0.0, f"{why}: no alveolar arch found") for side in ("L", "R")}
    xs = np.arange(-55.0, 55.0 + 1e-9, 0.5)
    ys = np.arange(ear_h[1] + 5.0, pog_h[1] + 5.0 + 1e-9, 0.5)
    if len(ys) < 20:
        return none
    X, Y = np.meshgrid(xs, ys)
    top = pog_h[2] + 80.0
    hits = surf.cast(np.stack([X.ravel(), Y.ravel(), np.full(X.size, top)], 1), "inferior")
    z = hits[:, 2].reshape(X.shape)
    # Heights above the arch's front are rami: measured in the jaw's own frame (`jaw`, turned with the mandible as
    # registered), where the body's crest runs level even when the mouth is held open (a bite block).
    lift = np.full(len(hits), np.nan)
    ok = np.isfinite(hits[:, 0])
    lift[ok] = jaw.coords(surf.frame.point(hits[ok]))[:, 2]
    lift = lift.reshape(X.shape)
    front = lift[(np.abs(X) < 5.0) & (Y > pog_h[1] - 15.0)]
    if not np.isfinite(front).any():
        return none
    z[~(lift <= np.nanmax(front) + 5.0)] = np.nan
    height = RegularGridInterpolator((ys, xs), z, bounds_error=False, fill_value=np.nan)
    centre = np.array([0.0, ear_h[1] + 45.0])
    rs = np.arange(5.0, 65.0, 0.25)
    th_all, r_all = [], []
    for sgn in (1.0, -1.0):
        for th in np.arange(0.0, 91.0, 1.0):
            dv = np.array([sgn * np.sin(np.radians(th)), np.cos(np.radians(th))])
            zz = height((centre + rs[:, None] * dv)[:, ::-1])
            if np.isfinite(zz).sum() > 4:
                th_all.append(th)
                r_all.append(rs[int(np.nanargmax(zz))])
    if len(th_all) < 30:
        return none
    coef = np.polyfit(th_all, r_all, 4)
    th = np.arange(0.0, max(th_all) + 1e-9, 0.25)
    r = np.polyval(coef, th)
    station = sum(list(LOWER_CROWN_WIDTHS_MM.values())[:-1]) + 0.5 * LOWER_CROWN_WIDTHS_MM["M2"]
    out = {}
    for side, s in (("L", 1.0), ("R", -1.0)):
        xy = centre + r[:, None] * np.stack([s * np.sin(np.radians(th)), np.cos(np.radians(th))], 1)
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
        if arc[-1] < station:
            out[side] = (None, 0.0, f"{why}: the arch found is shorter ({arc[-1]:.0f} mm) than the station")
            continue
        i = min(int(np.searchsorted(arc, station)), len(arc) - 2)
        tangent = (xy[i + 1] - xy[i]) / np.linalg.norm(xy[i + 1] - xy[i])
        normal = np.array([tangent[1], -tangent[0]])
        normal = normal if normal[0] * s > 0 else -normal
        offs = np.arange(-4.0, 4.0 + 1e-9, 0.25)
        zz = height((xy[i] + offs[:, None] * normal)[:, ::-1])
        if not np.isfinite(zz).any():
            out[side] = (None, 0.0, f"{why}: no crest at the station")
            continue
        k = int(np.nanargmax(zz))
        crest = np.array([*(xy[i] + offs[k] * normal), zz[k]])
        below = surf.cast(np.array([crest[0], crest[1], crest[2] - 80.0]), "superior")[0]
        if not np.isfinite(below[2]) or below[2] >= crest[2]:
            out[side] = (None, 0.0, f"{why}: no lower border below the crest")
            continue
        mid = np.array([crest[0], crest[1], 0.5 * (crest[2] + below[2])])
        hit = surf.cast(mid + 25.0 * np.array([*normal, 0.0]), np.array([-normal[0], -normal[1], 0.0]))[0]
        out[side] = (None, 0.0, f"{why}: no buccal surface") if not np.isfinite(hit[0]) else (
            surf.frame.point(hit[None])[0], 1.0, why)
    return out


def gonial_angle(side_view: np.ndarray, menton: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The constructed gonion in a side view of one half of the mandible: `side_view` (N, 2) points as (anterior,
    superior) mm, `menton` (2,) the same way. Returns (angle point (2,), gonial angle in degrees) or None.

    The posterior-ramus tangent is the longest edge of the outline's convex hull facing backwards; the lower-border
    tangent runs through menton and the border point more than 25 mm behind it that it reaches at the smallest
    upward slope (the mandibular plane Go-Me). The tangents meet behind and below the angle; the bisector of their
    angle, drawn from there into the bone, meets the outline at the angle point. (The outline point farthest along
    the bisector's direction, the other reading, jumps between the two ends of a flat stretch of the angle with a
    degree of head tilt: 6 mm on the sample turned by 20 degrees.)
    """
    from scipy.spatial import ConvexHull

    hull = ConvexHull(side_view)
    centre = side_view.mean(0)
    best = None
    for a, b in hull.simplices:
        e = side_view[b] - side_view[a]
        nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        nrm = nrm if nrm @ (side_view[a] - centre) >= 0 else -nrm
        if nrm[0] < -0.5 and (best is None or np.linalg.norm(e) > best[0]):
            best = (float(np.linalg.norm(e)), nrm, side_view[a])
    back = side_view[side_view[:, 0] < menton[0] - 25.0]
    if best is None or len(back) == 0:
        return None
    k = int(np.argmin((back[:, 1] - menton[1]) / (menton[0] - back[:, 0])))
    e = (back[k] - menton) / np.linalg.norm(back[k] - menton)
    n_low = np.array([e[1], -e[0]])
    n_low = n_low if n_low[1] < 0 else -n_low
    corner = np.linalg.solve(np.array([best[1], n_low]), [best[1] @ best[2], n_low @ menton])
    into = -(best[1] + n_low)
    into /= np.linalg.norm(into)
    ring = side_view[hull.vertices]
    point, t_best = None, np.inf
    for a, b in zip(ring, np.roll(ring, -1, axis=0), strict=True):
        M = np.array([into, a - b]).T
        if abs(np.linalg.det(M)) < 1e-9:
            continue
        t, u = np.linalg.solve(M, a - corner)
        if t > 0 and 0.0 <= u <= 1.0 and t < t_best:
            point, t_best = a + u * (b - a), t
    if point is None:
        return None
    return point, 180.0 - float(np.degrees(np.arccos(np.clip(best[1] @ n_low, -1.0, 1.0))))


def _gonion(surf: _Surface, mandible: np.ndarray, s: float, ear_h: np.ndarray, me_h: np.ndarray):
    """Gonion (see :func:`gonial_angle`) in the side view of the mandible's half in the Frankfort frame: the most
    lateral mandible point within 5 mm of the angle point in that view."""
    why = ("gonion: in the side view of the mandible (Frankfort frame; the half lateral of 35 mm, 5-80 mm in front "
           "of and 20-95 mm below the porions), where the bisector of the posterior-ramus tangent and the "
           "lower-border tangent through menton, from their intersection, meets the outline; the most lateral point "
           "within 5 mm of it")
    h = surf.h - ear_h * np.array([0.0, 1.0, 1.0])
    m = mandible & (s * h[:, 0] > 35.0) & (h[:, 1] > 5.0) & (h[:, 1] < 80.0) & (h[:, 2] < -20.0) & (h[:, 2] > -95.0)
    if m.sum() < 50:
        return None, 0.0, f"{why}: too little of the mandible in the side window ({int(m.sum())} vertices)"
    p2 = h[m][:, 1:]
    found = gonial_angle(p2, (me_h - ear_h * np.array([0.0, 1.0, 1.0]))[1:])
    if found is None:
        return None, 0.0, f"{why}: no ramus, lower border or angle in the side window"
    near = np.nonzero(m)[0][np.linalg.norm(p2 - found[0], axis=1) < 5.0]
    k = near[int(np.argmax(s * surf.h[near, 0]))]
    return surf.v[k], 1.0, f"{why} (gonial angle {found[1]:.0f} deg)"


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
