"""The reconstruction: skull landmarks + tissue depths → skin targets → a warped template head (paper §3–4).

:class:`SkullContext` holds everything derived from the skull alone (ray caster, closest-point tree, face-normal
tree), so re-fitting another build or after moving one landmark costs only the warps.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from facerecon.volume.errors import FaceReconError
from facerecon.volume.mesh import Mesh
from facerecon.volume.model import Volume
from facerecon.volume.sample import interpolated

from .extra import extra_skull_points, partner_rays, skin_partners
from .face_model import FACE_MODELS, fit_face_model, moved_points, shipped_face_model
from .frame import HeadFrame, head_frame
from .geometry import ClosestPoint, RayCaster, smoothed_normals
from .hints import Guides, HintOptions, apply_hints
from .landmarks import LandmarkSet, load_catalogue, skin_only_ids, skull_landmark_ids
from .tables import DepthTable, MeasuredDepths
from .template import Template
from .warp import ThinPlateWarp, fit_similarity

HINTED_SKIN_ONLY = ("al_L", "al_R", "prn", "ch_L", "ch_R")
#: How far inside the skull surface bone-valued CT still counts as its bone (the mandible and the vault are
#: under 15 mm thick, so no point inside them lies farther from their surface).
BONE_REACH_MM = 15.0
#: A depth ray that meets the skull again this close after leaving it points back into the head (depth_directions).
BONE_AGAIN_MM = 10.0
#: A skull normal this far from the reference skull's direction at the same landmark is not trusted: a table depth
#: laid 45° off the direction it was measured in crosses the tissue layer on a path 1.4 times as long.
REFERENCE_MAX_DEG = 45.0
#: A skin target deeper than this inside the skull's convex hull is not on the skin: its depth ray ran into a cavity
#: (the mouth, the neck). The deepest real ones on the development heads: the medial canthi (en, 6-8 mm) and the
#: A point under the nose (7.6 mm, rt-head-chus082); the supra M2 of the sample's edentulous maxilla, its ray down
#: into the mouth, 15 mm.
HULL_INSIDE_MM = 10.0
#: Landmarks whose skin partner is a feature of the face (the eye corners, the philtrum, the lip margins the hints
#: place, the chin-lip fold), not merely where the depth ray leaves the skin: their template skin landmark stays
#: their partner (measured on rt-head-chus082 with perfect depths: the A point's ray first leaves the warped
#: template 13.5 mm from the philtrum, under the nose).
FEATURE_PARTNERS = ("en", "ex", "a", "sd", "id", "b")
#: Rounds of re-choosing the other landmarks' skin partners where their rays leave the warped template (measured:
#: a third round changes the within-2.5 mm figures by < 0.3 points on both development heads).
PARTNER_ROUNDS = 2


class ReconstructionError(FaceReconError, ValueError):
    """Inputs that cannot give a reconstruction (too few landmarks, unknown exclusions, ...)."""


class NoLandmarksError(ReconstructionError):
    """Reconstruction asked for without landmarks while automatic landmarks are not available."""


class SkullContext:
    """Acceleration structures on one skull mesh (LPS mm), built once.

    With the CT (`volume`, `bone_level`) the skin–skull check asks the scan itself whether a skin vertex lies in
    bone; without it, the sign of the distance to the skull surface decides (unreliable in the nasal cavity and
    other places where the bone surface is open or folded).
    """

    def __init__(self, skull: Mesh, *, volume: Volume | None = None, bone_level: float | None = None):
        self.skull = skull
        self.volume = volume
        self.bone_level = bone_level
        self.caster = RayCaster(skull)
        self.closest = ClosestPoint(skull)
        self.face_tree = cKDTree(skull.vertices[skull.faces].mean(1))
        self.area_normals = skull.face_normals(unit=False)
        self.centre = skull.vertices.mean(0) if len(skull.vertices) else np.zeros(3)
        self._hull: tuple[np.ndarray, np.ndarray] | None = None

    def inside_hull(self, points: np.ndarray) -> np.ndarray:
        """Per point, how deep it lies inside the skull's convex hull (mm; negative outside)."""
        if self._hull is None:
            eq = ConvexHull(self.skull.vertices).equations  # rows (unit outward normal, offset): inside <= 0
            self._hull = eq[:, :3], eq[:, 3]
        normals, offsets = self._hull
        return -(np.atleast_2d(points) @ normals.T + offsets).max(axis=1)

    def normals_at(self, points: np.ndarray, radius_mm: float) -> np.ndarray:
        return smoothed_normals(self.skull, points, radius_mm=radius_mm, tree=self.face_tree,
                                face_normals=self.area_normals)  # fmt: skip


@dataclass(frozen=True)
class ReconstructOptions:
    sex: str = "F"
    build: str = "normal"
    exclude: tuple[str, ...] = ()
    allow_fallback: bool = True
    normal_radius_mm: float = 5.0
    direction_overrides: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    extra_landmarks: bool = True
    hints: HintOptions | None = HintOptions()
    clearance_mm: float = 1.0
    #: The statistical face prior fitted before the warp (:mod:`.face_model`): "ict" or "none".
    face_model: str = "none"
    #: Per landmark, the direction its depth is measured in on the reference skull, carried onto this skull by the
    #: registration (:func:`.autolandmarks.carried_directions`): a skull normal further from it than
    #: REFERENCE_MAX_DEG is not trusted (see :func:`depth_directions`).
    reference_directions: dict[str, tuple[float, float, float]] = field(default_factory=dict)


@dataclass
class Reconstruction:
    mesh: Mesh  # template topology, LPS mm
    skull_landmarks: LandmarkSet
    skin_targets: LandmarkSet
    depths: dict[str, dict[str, Any]]
    extra: dict[str, Any]
    hints: list[dict[str, Any]]
    stages: list[dict[str, Any]]
    notes: list[str]
    timings: dict[str, float]
    # The final warp's pairs and the aligned template, so one moved landmark re-warps without redoing the rest.
    pair_names: list[str] = field(default_factory=list)
    pairs_source: np.ndarray | None = None
    pairs_target: np.ndarray | None = None
    aligned_template: Mesh | None = None
    rays: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    first_warp_skin: Mesh | None = None
    # The pairs before the hints (landmarks and extra landmarks) and what the hints need, so a moved landmark or
    # guide re-runs only the hints and the last warp (:func:`refit`).
    hint_base: HintBase | None = None
    # Triangles the interpolating warp turned over, and how the fit was kept smooth (:func:`unfold`).
    folds: dict[str, Any] = field(default_factory=dict)
    # The face prior's fit (:func:`.face_model.fit_face_model`): weights, noise, leave-one-out figures.
    face_model: dict[str, Any] = field(default_factory=lambda: {"model": "none"})


@dataclass
class HintBase:
    """The fit's state just before the hints (paper §4.3): its pairs, the skin-only template landmarks (aligned),
    the skull landmarks and the head frame."""

    pair_names: list[str]
    source: np.ndarray  # (P, 3) aligned template points
    target: np.ndarray  # (P, 3) skin targets, LPS mm
    skin_only: list[str]
    skin_only_source: np.ndarray  # (S, 3) aligned template positions of the skin-only landmarks
    skull_points: dict[str, np.ndarray]
    frame: HeadFrame


def rewarp(result: Reconstruction, name: str, target_lps: np.ndarray) -> Mesh:
    """The skin after moving the skin target of landmark `name` (e.g. after the user drags its skull point)."""
    if result.pairs_source is None or result.aligned_template is None:
        raise ReconstructionError("this reconstruction keeps no warp pairs to re-fit")
    if name not in result.pair_names:
        raise ReconstructionError(f"{name!r} is not one of the warp's landmarks")
    dst = result.pairs_target.copy()
    dst[result.pair_names.index(name)] = target_lps
    warp = ThinPlateWarp(result.pairs_source, dst, names=result.pair_names)
    return Mesh(warp(result.aligned_template.vertices), result.aligned_template.faces)

def ct_signed(volume: Volume, bone_level: float, points: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """`distance` (N,) from `points` to the skull surface, negative where the CT there is bone: a value at or
    above `bone_level` within BONE_REACH_MM of the surface (bone-valued CT farther off is not this skull's bone:
    a dense skin rind — the frozen sample's is above the bone level —, bone the isolation left out, metal)."""
    hu = interpolated(volume, points)
    return np.where((hu >= bone_level) & (distance <= BONE_REACH_MM), -distance, distance)


def skin_skull_check(
    ctx: SkullContext,
    skin: Mesh,
    *,
    clearance_mm: float = 1.0,
    region: np.ndarray | None = None,
    region_names: dict[int, str] | None = None,
) -> dict[str, Any]:
    """Where the skin lies inside the bone or closer than `clearance_mm` to it: areas, depth, places.

    Only skin over the skull counts: the neck region is left out (it lies over the spine and past the scan's end),
    and so are vertices farther than `reach_mm` from the bone, whose inside/outside sign would mean nothing.
    """
    reach_mm = 40.0
    signed, _, _ = ctx.closest.signed(skin.vertices)
    method = "sign of the distance to the skull surface"
    if ctx.volume is not None and ctx.bone_level is not None:
        signed = ct_signed(ctx.volume, ctx.bone_level, skin.vertices, np.abs(signed))
        method = f"CT value at the vertex >= bone level {ctx.bone_level:.0f} within {BONE_REACH_MM:g} mm of the skull"
    area = skin.vertex_areas()
    considered = np.abs(signed) < reach_mm
    if region is not None and region_names:
        neck = [c for c, n in region_names.items() if n == "neck"]
        considered &= ~np.isin(region, neck)
    inside = (signed < 0) & considered
    close = (signed < clearance_mm) & considered
    worst = [i for i in np.argsort(signed) if considered[i]][:5]
    out: dict[str, Any] = {
        "area_inside_bone_mm2": round(float(area[inside].sum()), 1),
        f"area_within_{clearance_mm:g}mm_mm2": round(float(area[close].sum()), 1),
        "vertices_inside_bone": int(inside.sum()),
        "max_depth_inside_bone_mm": round(float(max(0.0, -signed[considered].min(initial=0.0))), 2),
        "considered": "all regions but the neck, within 40 mm of the bone",
        "inside_test": method,
        "worst": [{"vertex": int(i), "signed_mm": round(float(signed[i]), 2),
                   "lps_mm": skin.vertices[i].round(1).tolist(),
                   **({"region": region_names.get(int(region[i]), str(region[i]))} if region is not None
                      and region_names else {})} for i in worst if signed[i] < clearance_mm],  # fmt: skip
    }
    if region is not None and region_names:
        out["area_within_clearance_by_region_mm2"] = {
            name: round(float(area[close & (region == code)].sum()), 1) for code, name in region_names.items()
            if np.any(close & (region == code))
        }
    return out


def check_exclusions(exclude: tuple[str, ...]) -> None:
    """Raise if `exclude` names landmarks that are not in the catalogue (ids like ``zy_L`` or bases like ``zy``)."""
    catalogue = load_catalogue()
    unknown = [e for e in exclude if e not in catalogue and e not in {c.base for c in catalogue.values()}]
    if unknown:
        raise ReconstructionError(f"`exclude` names unknown landmarks: {', '.join(unknown)}")


#: How far a skull landmark may lie from the extracted bone surface. The catalogue's landmarks lie on the bone:
#: the automatic ones are snapped to it, a click on a 1 mm CT's surface lands within about 2 mm, and thin bone
#: (orbits, nasal bones) can be under-segmented by a few mm more. Coordinates of another frame (RAS numbers in a
#: file labelled LPS), of another CT or in other units lie tens to thousands of mm away.
MAX_OFF_BONE_MM = 10.0
#: The smallest extent (bounding-box diagonal) of a set of skull landmarks: a skull is some 200 mm across.
MIN_SPREAD_MM = 40.0


def check_on_skull(ctx: SkullContext, names: list[str], points_lps: np.ndarray) -> None:
    """Raise, naming them, if skull landmarks lie far off the bone or all in one small place."""
    d = ctx.closest.query(points_lps)[0]
    far = [(names[k], float(d[k])) for k in np.argsort(-d) if d[k] > MAX_OFF_BONE_MM]
    if far:
        shown = ", ".join(f"{n} {x:.0f} mm" for n, x in far[:6]) + (" ..." if len(far) > 6 else "")
        raise ReconstructionError(f"{len(far)} of {len(names)} skull landmarks lie more than {MAX_OFF_BONE_MM:g} mm "
                                  f"from the bone ({shown}): are they from this CT, in LPS (not RAS) millimetres?")
    spread = float(np.linalg.norm(points_lps.max(0) - points_lps.min(0)))
    if spread < MIN_SPREAD_MM:
        raise ReconstructionError(f"the {len(names)} skull landmarks span only {spread:.1f} mm (a skull spans some "
                                  "200): are they all at one point?")  # fmt: skip


def depth_directions(ctx: SkullContext, options: ReconstructOptions, names: list[str],
                     points_lps: np.ndarray, notes: list[str] | None = None) -> np.ndarray:  # fmt: skip
    """(N, 3) unit tissue-depth directions (paper §3): the skull normal averaged over `normal_radius_mm`, or the
    landmark's overridden direction.

    Where the bone is thin and folded (a resorbed maxilla at the nasal aperture, the A point of an edentulous
    planning CT) the faces within the radius include the far sides of the plates, and their mean can point back
    into the head: the depth ray then runs into bone again within BONE_AGAIN_MM (rt-head-chus082's A point: at
    1.9 mm, its normal 115° from outward). Such a direction is made again from the faces that face away from the
    skull's centre only, or, if that ray too meets the bone, taken as the direction from the centre (radial);
    `notes` says which.

    Where a landmark's direction on the reference skull is known (`options.reference_directions`) and the two
    disagree by more than REFERENCE_MAX_DEG, one of them looks into a cavity or along the bone: the one pointing
    more away from the skull's centre is taken, as above. On rt-head-chus082 the reference's wins at a supramentale
    whose 5 mm take in the alveolar crest above it (the normal pointed up through the lip into the mouth), at both
    inferior malar points (normals facing the mouth) and at a suborbital point (facing up into the orbit); on the
    sample the skull's own normals win where the reference's coarser mesh turns (menton, spm2), the reference's
    at the supradentale (its normal 53° down).
    """
    normals = ctx.normals_at(points_lps, options.normal_radius_mm)
    points_lps = np.atleast_2d(np.asarray(points_lps, float))
    radials = points_lps - ctx.centre
    radials /= np.linalg.norm(radials, axis=1)[:, None]
    back = ctx.caster.first_hit(points_lps + normals, normals).distance < BONE_AGAIN_MM
    for k in np.flatnonzero(back):
        if names[k] in options.direction_overrides:
            continue
        radial = radials[k]
        ids = np.asarray(ctx.face_tree.query_ball_point(points_lps[k], options.normal_radius_mm), dtype=np.int64)
        outward = ctx.area_normals[ids][ctx.area_normals[ids] @ radial > 0].sum(0)
        n = outward / np.linalg.norm(outward) if np.any(outward) else radial
        if ctx.caster.first_hit(points_lps[k] + n, n).distance[0] < BONE_AGAIN_MM:
            n, how = radial, "the direction from the skull's centre"
        else:
            how = "the outward-facing faces' mean normal"
        if notes is not None:
            angle = np.degrees(np.arccos(np.clip(normals[k] @ n, -1.0, 1.0)))
            notes.append(f"{names[k]}: the skull normal ran back into bone within {BONE_AGAIN_MM:g} mm; {how} "
                         f"used instead ({angle:.0f}° from it)")  # fmt: skip
        normals[k] = n
    for k, name in enumerate(names):
        ref = options.reference_directions.get(name)
        if ref is None or name in options.direction_overrides:
            continue
        ref = np.asarray(ref, float) / np.linalg.norm(ref)
        angle = float(np.degrees(np.arccos(np.clip(normals[k] @ ref, -1.0, 1.0))))
        if angle > REFERENCE_MAX_DEG and ref @ radials[k] > normals[k] @ radials[k]:
            normals[k] = ref
            if notes is not None:
                notes.append(f"{name}: the skull normal is {angle:.0f}° from the reference skull's direction there "
                             f"(more than {REFERENCE_MAX_DEG:g}°) and points less away from the skull's centre; "
                             "the reference's direction used")  # fmt: skip
    for k, name in enumerate(names):
        if name in options.direction_overrides:
            v = np.asarray(options.direction_overrides[name], float)
            normals[k] = v / np.linalg.norm(v)
    return normals


def check_options(options: ReconstructOptions) -> None:
    """Raise if an option cannot mean anything (a radius that is not a positive number of mm, a direction that
    is not a finite non-zero vector)."""
    r = options.normal_radius_mm
    if not (isinstance(r, int | float) and np.isfinite(r) and 0 < r <= 50):
        raise ReconstructionError(f"`normal_radius_mm` must be a number of mm in (0, 50], got {r!r}")
    if options.face_model not in FACE_MODELS:
        raise ReconstructionError(f"`face_model` must be one of {', '.join(FACE_MODELS)}; got {options.face_model!r}")
    for what, given in (("direction_overrides", options.direction_overrides),
                        ("reference_directions", options.reference_directions)):  # fmt: skip
        for name, v in given.items():
            a = np.asarray(v, float)
            if a.shape != (3,) or not np.all(np.isfinite(a)) or not np.any(a):
                raise ReconstructionError(f"`{what}` for {name!r} must be 3 finite numbers, not all zero; got {v!r}")


def reconstruct(
    ctx: SkullContext,
    landmarks: LandmarkSet,
    template: Template,
    table: DepthTable,
    options: ReconstructOptions = ReconstructOptions(),
    guides: Guides | None = None,
) -> Reconstruction:
    """Fit `template` to the skull in `ctx` from its `landmarks` and the tissue depths of `table`.

    Raises
    ------
    ReconstructionError, TableError, WarpError
        With a message naming what is missing or degenerate.
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    notes: list[str] = []
    catalogue = load_catalogue()
    check_exclusions(options.exclude)
    check_options(options)
    excluded = {i for i in skull_landmark_ids() if i in options.exclude or catalogue[i].base in options.exclude}
    ids = []
    for i in skull_landmark_ids():
        if i in excluded:
            continue
        if i not in landmarks:
            if i in landmarks.names and landmarks.info.get("automatic"):
                why = landmarks.descriptions[landmarks.names.index(i)]
                notes.append(f"{i}: undefined by the automatic landmarks ({why}); not used")
            else:
                notes.append(f"{i}: {'undefined' if i in landmarks.names else 'absent'} in the landmark file; not used")
            continue
        ids.append(i)
    unknown_dirs = [k for k in options.direction_overrides if k not in ids]
    if unknown_dirs:
        raise ReconstructionError(f"`direction_overrides` names landmarks not used in this fit: "
                                  f"{', '.join(unknown_dirs)}")
    if len(ids) < 4:
        raise ReconstructionError(f"only {len(ids)} usable skull landmarks ({', '.join(ids)}); at least 4 are needed")

    # Tissue-depth vectors (paper §3): q = s + d * n, n averaged over a radius.
    s = np.array([landmarks[i] for i in ids])
    check_on_skull(ctx, ids, s)
    normals = depth_directions(ctx, options, ids, s, notes)
    depths: dict[str, dict[str, Any]] = {}
    d = np.zeros(len(ids))
    for k, i in enumerate(ids):
        value, source = table.depth(i, sex=options.sex, build=options.build, allow_fallback=options.allow_fallback)
        d[k] = value
        if i in options.direction_overrides:
            source += "; direction overridden"
        depths[i] = {"depth_mm": value, "source": source, "normal": normals[k].round(5).tolist()}
        if source.startswith("fallback"):
            notes.append(f"{i}: {source}")
    q = s + d[:, None] * normals
    inside = ctx.inside_hull(q)
    keep = inside <= HULL_INSIDE_MM
    in_hull: dict[str, float] = {}
    for k in np.flatnonzero(~keep):
        in_hull[ids[k]] = round(float(inside[k]), 1)
        notes.append(f"{ids[k]}: its skin target lies {inside[k]:.0f} mm inside the skull's convex hull (more than "
                     f"{HULL_INSIDE_MM:g} mm): its depth ray runs into a cavity, not to the skin; not used")
        del depths[ids[k]]
    if keep.sum() < 4:
        raise ReconstructionError(f"only {int(keep.sum())} skull landmarks have a skin target outside the skull; "
                                  "at least 4 are needed")  # fmt: skip
    ids, s, normals, d, q = [i for i, k in zip(ids, keep, strict=True) if k], s[keep], normals[keep], d[keep], q[keep]
    timings["targets"] = time.perf_counter() - t0

    # Template skin landmarks, similarity-aligned to the targets (with the face prior: the template morphed by
    # its identity modes through the targets first), then the first warp.
    t = time.perf_counter()
    tl = template.landmarks
    skin_only = [i for i in skin_only_ids() if i in tl]
    p, p_skin_only = np.array([tl[i] for i in ids]), np.array([tl[i] for i in skin_only])
    sim = fit_similarity(p, q)
    # The extra skull points (paper §4.2) depend on the skull alone; with the prior their depth rays (over the
    # cranium, along the mandible) hold the head's shape where the named landmarks are few.
    frame = head_frame(landmarks.subset(ids))
    pts, arc_notes, n_e, q_e = None, [], np.zeros((0, 3)), np.zeros((0, 3))
    measured_e = None  # with perfect depths: which extra landmarks' depths are this CT's
    if options.extra_landmarks:
        pts, arc_notes = extra_skull_points(ctx.caster, dict(zip(ids, s, strict=True)),
                                            dict(zip(ids, d, strict=True)), frame, ctx.skull)  # fmt: skip
        if len(pts.names):
            n_e = ctx.normals_at(pts.points_lps, options.normal_radius_mm)
            if isinstance(table, MeasuredDepths) and table.along is not None:
                # Perfect depths (validation only): every depth the fit uses is this CT's, the arcs' too (their
                # interpolated depths cost ~10 points within 2.5 mm on both development heads).
                measured = table.along(pts.points_lps, n_e)
                measured_e = np.isfinite(measured)
                pts = dataclasses.replace(pts, depth_mm=np.where(measured_e, measured, pts.depth_mm))
                notes.append(f"extra landmarks: {int(measured_e.sum())} of {len(measured)} depths "
                             "measured on this CT (validation only), the rest interpolated")  # fmt: skip
            q_e = pts.points_lps + pts.depth_mm[:, None] * n_e
    timings["extra_points"] = time.perf_counter() - t
    t = time.perf_counter()
    face_info: dict[str, Any] = {"model": "none"}
    vertices = template.mesh.vertices
    if options.face_model == "ict":
        model = shipped_face_model(len(vertices))
        ray_names = ids + (list(pts.names) if len(q_e) else [])
        ray_skull = np.vstack([s, pts.points_lps]) if len(q_e) else s
        face = fit_face_model(model, template.mesh, ray_skull, np.vstack([normals, n_e]), np.vstack([q, q_e]), sim,
                              names=ray_names, groups=["landmarks"] * len(ids) + ["extra"] * len(q_e))  # fmt: skip
        sim, shape = face.similarity, model.shape(face.weights)
        p, p_skin_only = (moved_points(template.mesh, x, shape) for x in (p, p_skin_only))
        vertices = vertices + shape
        face_info = {**face.info, "weights": face.weights.round(4).tolist()}
    timings["face_model"] = time.perf_counter() - t
    t = time.perf_counter()
    base = Mesh(sim(vertices), template.mesh.faces)
    p, p_skin_only = sim(p), sim(p_skin_only)
    warp = ThinPlateWarp(p, q, names=ids)
    skin = Mesh(warp(base.vertices), base.faces)
    movable = np.array([catalogue[i].base not in FEATURE_PARTNERS for i in ids])
    p, warp, skin, slid = partners_on_rays(base, skin, warp, ids, movable, s, normals, p, q)
    timings["warp_landmarks"] = time.perf_counter() - t
    stages = [{"stage": "landmarks", "pairs": len(ids),
               **skin_skull_check(ctx, skin, clearance_mm=options.clearance_mm, region=template.region,
                                  region_names=template.region_names)}]  # fmt: skip

    # Automatic extra landmarks (paper §4.2).
    t = time.perf_counter()
    extra_info: dict[str, Any] = {"count": 0, "points": [], "skin_partners": slid, "targets_inside_skull_mm": in_hull}
    rays: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    first_skin = skin
    src, dst, pair_names = p, q, list(ids)
    if pts is not None:
        notes += arc_notes
        if len(pts.names):
            p_e, ok = skin_partners(skin, base, pts.points_lps, n_e, q_e)
            rays = {"skull": (pts.ray_origins, pts.ray_directions), "skin": partner_rays(pts.points_lps, n_e)}
            # Keep partners that are usable and not on top of an existing source landmark.
            if np.any(ok):
                gap = cKDTree(p).query(np.where(ok[:, None], p_e, 0.0))[0]
                ok &= gap > 2.0
            for k, name in enumerate(pts.names):
                extra_info["points"].append({"name": name, "arc": pts.arcs[k], "used": bool(ok[k]),
                                             "skull_lps_mm": pts.points_lps[k].round(2).tolist(),
                                             "depth_mm": round(float(pts.depth_mm[k]), 2),
                                             "depth_source": "interpolated along the arc" if measured_e is None
                                             or not measured_e[k] else "measured on this CT's skin along the "
                                             "fit's depth direction (validation only)"})  # fmt: skip
            if np.any(~ok):
                notes.append(f"extra landmarks: {int((~ok).sum())} of {len(ok)} had no usable skin partner")
            src = np.vstack([p, p_e[ok]])
            dst = np.vstack([q, q_e[ok]])
            pair_names += [n for n, k in zip(pts.names, ok, strict=True) if k]
            extra_info["count"] = int(ok.sum())
            warp = ThinPlateWarp(src, dst, names=pair_names)
            skin = Mesh(warp(base.vertices), base.faces)
    timings["extra_landmarks"] = time.perf_counter() - t
    stages.append({"stage": "extra_landmarks", "pairs": len(pair_names),
                   **skin_skull_check(ctx, skin, clearance_mm=options.clearance_mm, region=template.region,
                                      region_names=template.region_names)})  # fmt: skip

    # Hints (paper §4.3), then the refining warp.
    t = time.perf_counter()
    hint_base = HintBase(list(pair_names), src, dst, skin_only, p_skin_only, dict(zip(ids, s, strict=True)), frame)
    src, dst, pair_names, warp, skin, hint_report, skin_targets, folds = _hints_and_targets(
        hint_base, base, guides, options.hints, warp, skin)
    if options.hints is not None and guides is not None:
        stages.append({"stage": "hints", "pairs": len(pair_names),
                       **skin_skull_check(ctx, skin, clearance_mm=options.clearance_mm, region=template.region,
                                          region_names=template.region_names)})  # fmt: skip
    elif options.hints is not None:
        notes.append("hints: no guides given; the nose and mouth keep the template's proportions")
    timings["hints"] = time.perf_counter() - t

    timings["total"] = time.perf_counter() - t0
    extra_info["pairs_total"] = len(pair_names)
    # Unrounded: the expressions carry shapes by this scale and rotation (:func:`fitted_map`).
    extra_info["similarity"] = {"scale": float(sim.scale), "rotation": sim.rotation.tolist(),
                                "translation_mm": sim.translation.tolist()}  # fmt: skip
    extra_info["head_frame"] = {"left": frame.left.round(5).tolist(), "anterior": frame.anterior.round(5).tolist(),
                                "superior": frame.superior.round(5).tolist()}  # fmt: skip
    return Reconstruction(skin, landmarks.subset(ids), skin_targets, depths, extra_info, hint_report, stages, notes,
                          {k: round(v, 4) for k, v in timings.items()}, list(pair_names), src, dst, base, rays,
                          first_skin, hint_base, folds, face_info)  # fmt: skip


def partners_on_rays(base: Mesh, skin: Mesh, warp: ThinPlateWarp, ids: list[str], movable: np.ndarray,
                      s: np.ndarray, normals: np.ndarray, p: np.ndarray,
                      q: np.ndarray) -> tuple[np.ndarray, ThinPlateWarp, Mesh, dict[str, Any]]:  # fmt: skip
    """Each landmark's template skin partner re-chosen as the point where its depth ray first leaves the warped
    template (as the extra landmarks' are, paper §4.2), PARTNER_ROUNDS times; the others (`movable` False: the
    FEATURE_PARTNERS) keep the template's landmark.

    A tissue depth says how far out along its ray the skin is. Where deep targets on splayed rays cross (the obese
    sample's cheeks and jaw) the warp carries the template's landmarks past each other and lays a fold of skin
    over the ray; the fold search then lets those pairs go, by 15-75 mm with perfect depths there. The template
    point the ray first leaves through, outside the fold, sent to the target instead undoes it. Without a fold the
    ray leaves the skin at the landmark itself and nothing changes. Measured (with the sample's supra M2 targets
    left out as well, HULL_INSIDE_MM): the sample, obese table, 241 folded triangles before the search -> 0 and
    12 pairs let go -> 0; with perfect depths 382 -> 10 and 16 -> 2; rt-head-chus082 with perfect depths keeps
    its left gonion (let go by 43 mm before)."""
    start = p.copy()
    for _ in range(PARTNER_ROUNDS):
        found, ok = skin_partners(skin, base, s, normals, q)
        ok &= movable
        if not ok.any():
            break
        p = np.where(ok[:, None], found, p)
        warp = ThinPlateWarp(p, q, names=ids)
        skin = Mesh(warp(base.vertices), base.faces)
    moved = np.linalg.norm(p - start, axis=1)
    return p, warp, skin, {
        "rule": "the skin point where the landmark's depth ray leaves the warped template (paper §4.2), "
                f"{PARTNER_ROUNDS} rounds; {', '.join(FEATURE_PARTNERS)} keep the template's landmark",
        "moved_mm": {i: round(float(m), 2) for i, m in zip(ids, moved, strict=True) if m >= 0.01}}  # fmt: skip


def fitted_map(result: Reconstruction) -> tuple[ThinPlateWarp, np.ndarray]:
    """The fit's map from the template to the head, made again: its last warp (from the aligned template; the
    final pairs with the smoothing the fit let some of them go with) and the similarity's linear part (scale
    times rotation, template frame -> CT).

    Raises
    ------
    ReconstructionError
        `result` keeps no warp pairs, or they do not make its head again (to 0.01 mm).
    """
    if result.aligned_template is None or not len(result.pairs_source):
        raise ReconstructionError("this reconstruction keeps no warp pairs")
    warp = ThinPlateWarp(result.pairs_source, result.pairs_target, names=result.pair_names,
                         smoothing=_reused_smoothing(result.folds, result.pair_names))  # fmt: skip
    off = float(np.abs(warp(result.aligned_template.vertices) - result.mesh.vertices).max())
    if off > 0.01:
        raise ReconstructionError(f"the warp pairs do not make this head again ({off:.3g} mm off)")
    sim = result.extra["similarity"]
    return warp, float(sim["scale"]) * np.asarray(sim["rotation"], float)


def _rewarp(result: Reconstruction, hb: HintBase, guides: Guides | None, options: ReconstructOptions):
    """The warp of the pairs of `hb` redone on the full fit's aligned template, then its hints and last warp (the
    pairs the full fit let go against folds keep their smoothing)."""
    warp = ThinPlateWarp(hb.source, hb.target, names=hb.pair_names)
    skin = Mesh(warp(result.aligned_template.vertices), result.aligned_template.faces)
    return _hints_and_targets(hb, result.aligned_template, guides, options.hints, warp, skin, folds_from=result.folds)


#: The depth step (mm) of the uncertainty's finite differences: the fit is linear in the targets but for the
#: hints' rules, which this is small enough not to switch.
SD_STEP_MM = 0.5


def depth_uncertainty(result: Reconstruction, table, options: ReconstructOptions = ReconstructOptions(),
                      guides: Guides | None = None) -> tuple[np.ndarray | None, dict[str, Any]]:  # fmt: skip
    """Per vertex of the fitted head, the standard deviation (mm) of its position along its normal that the
    table's depth SDs give, the landmarks' depths taken as independent.

    The skin targets move with the depths along their depth directions, and the warp is linear in them, so each
    landmark's effect is one column: the fit redone (its warp, hints and last warp, as :func:`refit`) with that
    depth SD_STEP_MM larger, divided by the step. The similarity, the face model's weights, the extra landmarks
    and their partners stay as the full fit made them (the weights move little for one target: the evidence's
    noise of several mm lets each gap pull them only a fraction of its size). Returns ``(sd_mm or None, info)``;
    None when the table gives no SDs."""
    hb = result.hint_base
    if hb is None or result.aligned_template is None:
        return None, {"available": False, "why": "this reconstruction keeps no warp pairs"}
    names = [n for n in hb.pair_names if n in result.depths]
    sds = {n: table.sd(n, allow_fallback=options.allow_fallback) for n in names}
    used = [n for n in names if sds[n] is not None]
    if not used:
        return None, {"available": False, "why": f"the table {table.name!r} gives no SDs"}
    base = _rewarp(result, hb, guides, options)[4]
    normals = base.vertex_normals()
    var = np.zeros(len(base.vertices))
    for n in used:
        target = hb.target.copy()
        target[hb.pair_names.index(n)] += SD_STEP_MM * np.asarray(result.depths[n]["normal"], float)
        moved = _rewarp(result, dataclasses.replace(hb, target=target), guides, options)[4]
        along = np.einsum("ij,ij->i", moved.vertices - base.vertices, normals) / SD_STEP_MM
        var += (along * sds[n][0]) ** 2
    sd = np.sqrt(var)
    return sd, {"available": True, "landmarks": len(used), "sd_sources": {n: sds[n][1] for n in used},
                "median_mm": round(float(np.median(sd)), 3), "max_mm": round(float(sd.max()), 3),
                "method": "finite differences of the warp, hints and last warp in each landmark's depth (step "
                          f"{SD_STEP_MM} mm), the table's SDs, depths independent"}  # fmt: skip


def _hints_and_targets(hb: HintBase, base: Mesh, guides: Guides | None, hints: HintOptions | None,
                       warp: ThinPlateWarp, skin: Mesh, folds_from: dict[str, Any] | None = None):  # fmt: skip
    """The hints on the pairs of `hb` and the last warp; `warp`/`skin` are the pre-hint warp and its skin (kept
    when no hint moves anything). Returns the final pairs, warp, skin, the hint report and the skin targets."""
    src, dst, pair_names = hb.source, hb.target, list(hb.pair_names)
    targets = dict(zip(pair_names, dst, strict=True))
    current_skin_only = dict(zip(hb.skin_only, warp(hb.skin_only_source), strict=True))
    hint_report: list[dict[str, Any]] = []
    if hints is not None and guides is not None:
        moved, hint_report = apply_hints({**targets, **current_skin_only}, hb.skull_points, guides, hb.frame, hints)
        src_list, dst_list, names = list(src), list(dst), list(pair_names)
        for name, point in moved.items():
            if name in names:
                dst_list[names.index(name)] = point
            else:
                src_list.append(hb.skin_only_source[hb.skin_only.index(name)])
                dst_list.append(point)
                names.append(name)
        src, dst, pair_names = np.array(src_list), np.array(dst_list), names
        if moved:  # a live refit solves with the last full fit's smoothing at once (unfold then only counts)
            warp = ThinPlateWarp(src, dst, names=pair_names, smoothing=_reused_smoothing(folds_from, pair_names))
            skin = Mesh(warp(base.vertices), base.faces)
    warp, skin, folds = unfold(base, src, dst, pair_names, warp, skin, reuse=folds_from)
    final_targets = dict(zip(pair_names, dst, strict=True))
    skin_names = [n for n in pair_names if not n.startswith("x_")]
    missing = [n for n in hb.skin_only if n not in final_targets]
    if missing:
        final_targets.update(zip(missing, warp(hb.skin_only_source[[hb.skin_only.index(n) for n in missing]]),
                                 strict=True))  # fmt: skip
        skin_names += missing
    skin_targets = LandmarkSet(skin_names, np.array([final_targets[n] for n in skin_names]),
                               ["defined"] * len(skin_names),
                               ["target" if n in pair_names else "warped template landmark (unconstrained)"
                                for n in skin_names])  # fmt: skip
    return src, dst, pair_names, warp, skin, hint_report, skin_targets, folds


FOLD_DEG = 60.0  # a triangle turned further than this against the template is a fold
LET_GO = (1, 2, 3, 4, 6, 8, 12, 16)  # how many of the pairs nearest the folds are approximated, in turn
UNFOLD_ROUNDS = 3  # searches from the folds left
SMOOTHING_MM = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
NOT_HONOURED_MM = 1.0


def folded(before: Mesh, after: Mesh, limit_deg: float = FOLD_DEG) -> np.ndarray:
    """Per triangle: turned by more than `limit_deg` from `before` (same topology) to `after`."""
    return _turned(before.face_normals(), after, limit_deg)


def _turned(before_normals: np.ndarray, after: Mesh, limit_deg: float = FOLD_DEG) -> np.ndarray:
    return np.sum(before_normals * after.face_normals(), axis=1) < np.cos(np.radians(limit_deg))


def _not_honoured(warp: ThinPlateWarp, src: np.ndarray, dst: np.ndarray, names: list[str]) -> dict[str, float]:
    """The pairs `warp` leaves more than NOT_HONOURED_MM off their targets, with that distance (mm)."""
    off = np.linalg.norm(warp(src) - dst, axis=1)
    return {n: round(float(o), 2) for n, o in zip(names, off, strict=True) if o > NOT_HONOURED_MM}


def _reused_smoothing(reuse: dict[str, Any] | None, names: list[str]) -> np.ndarray | None:
    """Per pair, the smoothing an earlier fit's fold report gave (None when it let nothing go)."""
    if not reuse or not reuse.get("approximated"):
        return None
    per_pair = reuse.get("smoothing_by_pair_mm")
    if per_pair:
        return np.array([float(per_pair.get(n, 0.0)) for n in names])
    return np.where(np.isin(names, reuse["approximated"]), float(reuse["smoothing_mm"]), 0.0)


def unfold(base: Mesh, src: np.ndarray, dst: np.ndarray, names: list[str], warp: ThinPlateWarp, skin: Mesh,
           *, reuse: dict[str, Any] | None = None) -> tuple[ThinPlateWarp, Mesh, dict[str, Any]]:  # fmt: skip
    """The warp without folds. Where targets disagree with each other (two close template points sent far apart,
    a misplaced landmark) the interpolating warp turns triangles over; then the pairs near the folds are
    approximated instead of interpolated, with a growing smoothing (Wahba's λ, per pair), the nearest first,
    until no triangle of `base` is turned more than FOLD_DEG (else the warp with the fewest folds is kept).
    Returns the warp, its skin and a report naming the pairs it moved off their targets by more than
    NOT_HONOURED_MM.

    `reuse` (the report of an earlier fit, for a live refit after one edit) applies that fit's smoothing to the
    same pairs and only counts the folds, without the search (tens of warps)."""
    lam = _reused_smoothing(reuse, names)
    if lam is not None:
        if warp.smoothing is None or not np.array_equal(warp.smoothing, lam):
            warp = ThinPlateWarp(src, dst, names=names, smoothing=lam)
            skin = Mesh(warp(base.vertices), base.faces)
        return warp, skin, {**reuse, "triangles": int(folded(base, skin).sum()), "reused": True,
                            "not_honoured": _not_honoured(warp, src, dst, names)}  # fmt: skip
    base_normals = base.face_normals()  # once: every trial below is checked against them
    bad = _turned(base_normals, skin)
    report: dict[str, Any] = {"limit_deg": FOLD_DEG, "interpolating": int(bad.sum()), "triangles": int(bad.sum()),
                              "smoothing_mm": 0.0, "approximated": [], "not_honoured": {}}  # fmt: skip
    if not bad.any() or reuse is not None:
        return warp, skin, report
    # The fewest pairs let go the least: the pairs nearest the folds first (one, two, ... of them), each with a
    # growing smoothing; the first fold-free warp wins (letting one pair go can fold another place, so every
    # trial is checked), else the one with the fewest folds. Folds left (or made elsewhere by the pairs let go)
    # start another round from the pairs nearest them, on top of those already let go (measured: one triangle
    # was left on rt-head-chus082, normal build, after the first round's 16 pairs).
    lam_now = np.zeros(len(src))
    best = (int(bad.sum()), warp, skin, lam_now, bad)
    for _ in range(UNFOLD_ROUNDS):
        start = best[0]
        free = np.flatnonzero(lam_now == 0.0)
        d = cKDTree(base.vertices[base.faces[bad]].mean(axis=1)).query(src[free])[0]
        nearest = free[np.argsort(d, kind="stable")]
        for k in LET_GO:
            chosen = nearest[:k]
            for lam in SMOOTHING_MM:
                smoothing = lam_now.copy()
                smoothing[chosen] = lam
                trial = ThinPlateWarp(src, dst, names=names, smoothing=smoothing)
                trial_skin = Mesh(trial(base.vertices), base.faces)
                trial_bad = _turned(base_normals, trial_skin)
                if int(trial_bad.sum()) < best[0]:
                    best = (int(trial_bad.sum()), trial, trial_skin, smoothing, trial_bad)
                if not trial_bad.any():
                    break
            if best[0] == 0:
                break
        if best[0] == 0 or best[0] >= start:
            break
        lam_now, bad = best[3], best[4]
    bad_left, warp, skin, smoothing = best[:4]
    let = np.flatnonzero(smoothing > 0)
    report["triangles"] = bad_left
    report["smoothing_mm"] = float(smoothing.max()) if len(let) else 0.0
    report["approximated"] = [names[i] for i in let]
    report["smoothing_by_pair_mm"] = {names[i]: float(smoothing[i]) for i in let}
    report["not_honoured"] = _not_honoured(warp, src, dst, names)
    return warp, skin, report


def refit(result: Reconstruction, ctx: SkullContext, options: ReconstructOptions = ReconstructOptions(),
          guides: Guides | None = None, *, landmark: str | None = None,
          skull_point_lps: np.ndarray | None = None) -> Reconstruction:  # fmt: skip
    """The reconstruction after one skull landmark moved to `skull_point_lps`, or after the `guides` changed,
    in tens of milliseconds: the moved landmark gets its skin target again (its table depth along the skull normal
    at the new point, or its overridden direction), then the hints and the last warp are redone. The similarity
    alignment, the face model's weights, every landmark's skin partner (:func:`partners_on_rays`; the moved one
    keeps its own) and the extra landmarks with theirs are those of the full fit (they change little for one
    landmark), as is which targets lay inside the skull; a full :func:`reconstruct` redoes them.

    Raises
    ------
    ReconstructionError
        `result` keeps no pre-hint state, or `landmark` is not one of its landmarks.
    """
    hb = result.hint_base
    if hb is None or result.aligned_template is None:
        raise ReconstructionError("this reconstruction keeps no warp pairs to re-fit")
    depths = dict(result.depths)
    skull_landmarks = result.skull_landmarks
    target = hb.target.copy()
    skull_points = dict(hb.skull_points)
    if landmark is not None:
        if landmark not in hb.pair_names or landmark not in depths:
            raise ReconstructionError(f"{landmark!r} is not one of this fit's skull landmarks")
        point = np.asarray(skull_point_lps, float).reshape(3)
        if not np.all(np.isfinite(point)):
            raise ReconstructionError(f"{landmark!r}: the new skull point must be 3 finite numbers, got {point}")
        normal = depth_directions(ctx, options, [landmark], point[None])[0]
        d = float(depths[landmark]["depth_mm"])
        target[hb.pair_names.index(landmark)] = point + d * normal
        depths[landmark] = {**depths[landmark], "normal": normal.round(5).tolist()}
        skull_points[landmark] = point
        skull_landmarks = skull_landmarks.with_point(landmark, point)
    hb = HintBase(list(hb.pair_names), hb.source, target, hb.skin_only, hb.skin_only_source, skull_points, hb.frame)
    src, dst, names, warp, skin, hint_report, skin_targets, folds = _rewarp(result, hb, guides, options)
    what = f"skull landmark {landmark} moved" if landmark is not None else "guides changed"
    note = (f"refitted after: {what} (hints and last warp redone; similarity, face model weights, skin partners, "
            "extra landmarks, the pairs let go against folds and the skin-skull figures are those of the last full "
            "fit)")  # fmt: skip
    return dataclasses.replace(result, mesh=skin, skull_landmarks=skull_landmarks, skin_targets=skin_targets,
                               depths=depths, hints=hint_report, notes=[*result.notes, note], pair_names=names,
                               pairs_source=src, pairs_target=dst, hint_base=hb, folds=folds)  # fmt: skip
