"""Place the 38 skull landmarks and the hint guides on the bundled Visible Human Female sample, reproducibly.

Run from the repository root (about 40 s)::

    python scripts/place_vhf_landmarks.py            # landmarks, guides, renders and the docs table
    python scripts/place_vhf_landmarks.py --no-render

Writes ``resources/samples/vhf/skull_landmarks.mrk.json`` (3D Slicer markups, LPS mm, every catalogue skull landmark,
description = the rule used), ``resources/samples/vhf/guides.json`` (the hint guides of the paper's section 4.3),
``docs/samples/vhf_landmarks_*.png`` and ``docs/samples/README.md``.

Method (Kähler, Haber & Seidel 2003, Appendix A Table 1; ``resources/landmarks/catalogue.csv``):

1. Load the sample CT and extract the skull with :func:`extract_surfaces` defaults (the mesh every point is snapped to).
2. Midsagittal plane: the skull above the hard palate is mirrored and matched to itself by ICP (a reflection composed
   with a rigid motion); the symmetry plane is the eigenvector of the composite's linear part with eigenvalue -1.
   Five starts (the scanner's x axis, and it tilted 3 degrees four ways): the lowest mirror residual wins if it is
   1 % below the first start's (the planning CT's first start settles 2 degrees rolled, residual 1.28 against 1.21).
3. Frankfort frame: x' = the plane normal (patient left), z' perpendicular to the Frankfort horizontal through both
   porions (tops of the bony ear canals, found in the CT) and the mean orbitale, y' = z' x x' (posterior).
   "Most anterior", "lowest", "most lateral" in the definitions are taken in this frame.
4. Geometry comes from rays cast through the CT (first crossing of the bone level along a ray, trilinear; bone pieces
   that :func:`extract_surfaces` drops, such as the wire across the face, are blanked): range images from the front,
   the sides, along each orbit's axis and from the open mouth, and profiles in planar sections.
5. The mouth is slightly open and the mandible sits ~2 mm to the right: its midline landmarks lie on the mandible's own
   symmetry plane; its mandibular plane is at a normal angle to FH, so it keeps the Frankfort orientation.
6. Both jaws lack their molars and the maxilla all its teeth: the second-molar stations are placed along the alveolar
   arches with mean crown widths, and the upper-teeth guides are estimated (constants below, with sources).
7. Each landmark's rule is in its ``put`` call (and in the markups description); a rule that needed a manual nudge
   after looking at the renders would be an explicit entry in ``OVERRIDES`` with its reason (none was needed).
8. Every final point is snapped to the closest point of the skull mesh (exact point-to-triangle, VTK cell locator).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial import cKDTree

from facerecon.fitting.autolandmarks import LOWER_CROWN_WIDTHS_MM, gonial_angle, lowest_stretch, mask_runs
from facerecon.fitting.landmarks import LandmarkSet, skull_landmark_ids, write_markups
from facerecon.fitting.register import symmetry_plane
from facerecon.volume.files import atomic_write_bytes
from facerecon.volume.io import load_volume
from facerecon.volume.mesh import Mesh
from facerecon.volume.model import Volume
from facerecon.volume.surfaces import DEFAULT_MIN_PIECE_FRACTION, extract_surfaces

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_DIR = ROOT / "resources" / "samples" / "vhf"
SAMPLE = SAMPLE_DIR / "vhf_head_1mm.mha"
MARKUPS = SAMPLE_DIR / "skull_landmarks.mrk.json"
GUIDES = SAMPLE_DIR / "guides.json"
DOCS = ROOT / "docs" / "samples"
SCRIPT = "scripts/place_vhf_landmarks.py"


# ---------------------------------------------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class Scene:
    """The CT, its skull mesh and a ray-casting field (the CT with non-skull bone pieces blanked)."""

    volume: Volume
    skull: Mesh
    level: float
    field: np.ndarray

    @classmethod
    def build(cls, volume: Volume, bone_hu: float | None = None) -> tuple[Scene, dict]:
        surfaces = extract_surfaces(volume, bone_hu=bone_hu)
        level = float(surfaces.thresholds.bone)
        # The same piece rule as extract_surfaces (pieces >= 5 % of the largest), on voxels: blank the others (the
        # wire on the face, calcifications) so that rays do not stop on them.
        mask = volume.hu >= level
        labels, _ = ndimage.label(mask, structure=np.ones((3, 3, 3)))
        counts = np.bincount(labels.ravel())
        counts[0] = 0
        keep = counts >= DEFAULT_MIN_PIECE_FRACTION * counts.max()
        other = (labels > 0) & ~keep[labels]
        other = ndimage.binary_dilation(other, iterations=1) & ~keep[labels]
        field = volume.hu.astype(np.float32)
        field[other] = 0.0
        return cls(volume, surfaces.skull, level, field), surfaces.thresholds.as_dict()

    def sample(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, float)
        ijk = self.volume.lps_to_index(pts.reshape(-1, 3))
        out = ndimage.map_coordinates(self.field, ijk[:, ::-1].T, order=1, mode="constant", cval=-1000.0)
        return out.reshape(pts.shape[:-1])

    def sample_hu(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, float)
        ijk = self.volume.lps_to_index(pts.reshape(-1, 3))
        out = ndimage.map_coordinates(self.volume.hu.astype(np.float32), ijk[:, ::-1].T, order=1, mode="nearest")
        return out.reshape(pts.shape[:-1])

    def cast(self, origins: np.ndarray, direction: np.ndarray, length: float = 200.0, step: float = 0.25):
        """First crossing of the bone level along ``origin + t * direction`` (LPS); NaN rows where none."""
        o = np.asarray(origins, float).reshape(-1, 3)
        d = np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        t = np.arange(0.0, length, step)
        tt = np.full(len(o), np.nan)
        for a in range(0, len(o), 2000):
            pts = o[a:a + 2000, None, :] + t[None, :, None] * d
            val = self.sample(pts)
            above = val >= self.level
            rows = np.nonzero(above.any(1))[0]
            first = np.argmax(above, 1)[rows]
            f0 = np.maximum(first - 1, 0)
            v0, v1 = val[rows, f0], val[rows, first]
            frac = np.clip((self.level - v0) / np.maximum(v1 - v0, 1e-6), 0.0, 1.0)
            tt[a + rows] = np.where(first == 0, 0.0, t[f0] + frac * step)
        return o + tt[:, None] * d, tt


class Frame:
    """An orthonormal anatomical frame: rows x' (patient left), y' (posterior), z' (superior), origin in LPS mm."""

    def __init__(self, ex: np.ndarray, ez_hint: np.ndarray, origin: np.ndarray):
        ex = ex / np.linalg.norm(ex)
        ez = ez_hint - ex * (ez_hint @ ex)
        ez /= np.linalg.norm(ez)
        ey = np.cross(ez, ex)
        self.R = np.stack([ex, ey, ez])
        self.o = np.asarray(origin, float)

    def local(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, float) - self.o) @ self.R.T

    def world(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, float) @ self.R + self.o

    def rotated_about_x(self, degrees: float) -> Frame:
        """The frame turned about x' by `degrees` (positive: z' tips towards -y', i.e. the front goes down)."""
        a = np.radians(degrees)
        ez = self.R[2] * np.cos(a) - self.R[1] * np.sin(a)
        return Frame(self.R[0], ez, self.o)


def range_image(scene: Scene, R: np.ndarray, centre: np.ndarray, u_rng, v_rng, start: float, *, res: float = 0.5,
                length: float = 200.0):  # fmt: skip
    """Rays along R[1] from ``centre + u R[0] + v R[2] + start R[1]``: (us, vs, hits (V, U, 3) LPS, depth (V, U))."""
    us = np.arange(u_rng[0], u_rng[1] + 1e-9, res)
    vs = np.arange(v_rng[0], v_rng[1] + 1e-9, res)
    U, W = np.meshgrid(us, vs)
    pts = centre + U[..., None] * R[0] + W[..., None] * R[2] + start * R[1]
    hit, t = scene.cast(pts.reshape(-1, 3), R[1], length=length)
    return us, vs, hit.reshape(U.shape + (3,)), t.reshape(U.shape)


def closest_on_mesh(mesh: Mesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest points on the triangles of `mesh` (VTK cell locator) and their distances."""
    import pyvista as pv
    from vtkmodules.vtkCommonCore import mutable
    from vtkmodules.vtkCommonDataModel import vtkStaticCellLocator

    faces = np.hstack([np.full((mesh.n_triangles, 1), 3, np.int64), mesh.faces]).ravel()
    poly = pv.PolyData(mesh.vertices, faces)
    loc = vtkStaticCellLocator()
    loc.SetDataSet(poly)
    loc.BuildLocator()
    out, dist = [], []
    for p in np.asarray(points, float).reshape(-1, 3):
        c = [0.0, 0.0, 0.0]
        cell, sub, d2 = mutable(0), mutable(0), mutable(0.0)
        loc.FindClosestPoint(p.tolist(), c, cell, sub, d2)
        out.append(c)
        dist.append(float(d2) ** 0.5)
    return np.array(out), np.array(dist)


# ---------------------------------------------------------------------------------------------------------------
# Inputs chosen by eye (seeds only: every rule below refines them on the data)
# ---------------------------------------------------------------------------------------------------------------
#: Lateral openings of the bony external auditory meatus, read off coronal CT slices (air canal inside bone).
EAM_SEEDS = {"L": (310.0, 244.0, 1601.0), "R": (190.0, 240.0, 1601.0)}
#: Centres of the orbital openings, read off a frontal range image.
ORBIT_SEEDS = {"L": (275.5, 150.0, 1624.0), "R": (225.5, 150.0, 1624.0)}
#: The cranial symmetry fit uses the skull above the hard palate (scanner z), away from the open mandible and the
#: cervical spine, whose poses are not tied to the cranium.
CRANIUM_MIN_Z = 1585.0
SIDES = {"L": 1.0, "R": -1.0}
#: Yaw of the orbit views: the orbital openings face forwards and ~20 deg laterally.
ORBIT_YAW_DEG = 20.0
#: Mean mesio-distal crown widths (mm) of the permanent teeth, central incisor to second molar (Wheeler's Dental
#: Anatomy, 9th ed., Table 1-1), used to locate the missing second molars along the alveolar arch.
CROWN_WIDTHS_UPPER = {"I1": 8.5, "I2": 6.5, "C": 7.5, "PM1": 7.0, "PM2": 6.5, "M1": 10.0, "M2": 9.0}
CROWN_WIDTHS_LOWER = LOWER_CROWN_WIDTHS_MM  # the detector's sub-M2 rule uses the same table
#: Mean crown heights (mm, cervical line to incisal edge) of unworn central incisors (Wheeler, Table 1-1).
CROWN_HEIGHT_UPPER_I1 = 10.5
CROWN_HEIGHT_LOWER_I1 = 9.0
#: Lower second molar crown height (cervical line to cusp tips) and the usual cervical-line-to-alveolar-crest gap (mm),
#: for the estimated occlusal plane of a jaw without molars.
CROWN_HEIGHT_M2_LOWER = 7.0
CEJ_TO_CREST = 1.5
#: Height of spm2 above the resorbed maxillary ridge crest (mm): on the residual alveolar bone, below the sinus
#: floor (which lies ~6 mm above the crest at the M2 station here).
SPM2_ABOVE_CREST = 4.0
#: Maxillary central incisor axis: proclined ~20 deg from the perpendicular to FH (U1-FH ~110 deg, Downs/Tweed).
UPPER_INCISOR_PROCLINATION_DEG = 20.0
#: Upper minus lower intercanine width, adults (mm): ~8 mm (Bishara et al. 1997, Am J Orthod 111:401).
UPPER_MINUS_LOWER_INTERCANINE = 8.0
#: Mean Frankfort-mandibular plane angle of adults (deg), to judge whether the open jaw needs its own frame.
FMA_MEAN_DEG = 25.0


def unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


class Placer:
    """All the placement rules. Points are LPS mm; `frame` is the Frankfort frame once :meth:`build_frame` ran."""

    #: Seeds and limits of this CT (a subclass for another CT sets its own).
    eam_seeds = EAM_SEEDS
    orbit_seeds = ORBIT_SEEDS
    cranium_min_z = CRANIUM_MIN_Z
    #: Height (z', Frankfort frame) between the jaws from which the alveolar arches are seen, and how far the rays go.
    gap_z = -42.0
    #: Deep rays joined to the orbit by a bridge this many pixels (0.5 mm) wide or less are not its opening (0: any
    #: connection counts; thin orbital walls lost between thick slices let the opening leak into the nose).
    orbit_bridge_px = 0
    arch_ray_mm = {"lower": 50.0, "upper": 40.0}
    #: The maxillary alveolar ridge shows at the bone level (false: spm2 is undefined).
    upper_ridge_in_ct = True

    def __init__(self, scene: Scene, log=print):
        self.scene = scene
        self.log = log
        self.points: dict[str, np.ndarray] = {}
        self.rules: dict[str, str] = {}
        self.doubts: dict[str, str] = {}
        self.guides: dict[str, np.ndarray] = {}
        self.guide_notes: dict[str, str] = {}
        self.extra: dict[str, object] = {}
        self.undefined: dict[str, str] = {}  # landmarks no rule can place on this CT, with the reason

    def put(self, name: str, p: np.ndarray, rule: str, doubt: str = "") -> None:
        self.points[name] = np.asarray(p, float)
        self.rules[name] = rule
        if doubt:
            self.doubts[name] = doubt

    def undefine(self, name: str, reason: str) -> None:
        """No position for `name` on this CT (a point a rule placed is taken back), with the reason."""
        self.points.pop(name, None)
        self.doubts.pop(name, None)
        self.undefined[name] = reason
        self.rules[name] = f"undefined: {reason}"
        self.log(f"{name}: undefined ({reason})")

    # -- rays in the anatomical frame ----------------------------------------------------------------------
    def ray(self, frame: Frame, start_local, dir_local, length=120.0):
        """First bone hit from `start_local` along `dir_local` (both in `frame` coordinates); LPS point or None."""
        d = np.asarray(dir_local, float) @ frame.R
        hit, t = self.scene.cast(frame.world(np.asarray(start_local, float))[None], d, length=length)
        return None if np.isnan(t[0]) else hit[0]

    def support(self, frame: Frame, through_local, d_local, span_local, s_values, back=40.0):
        """The extreme point along `d` of the surface crossed by the lines ``through + s*span`` (s in `s_values`).

        Rays run along -d from ``back`` mm out; the hit that travelled least is the most extreme point along d.
        Returns (LPS point or None, all hits (N, 3) with NaN rows).
        """
        d = unit(d_local)
        starts = np.asarray(through_local, float) + np.outer(s_values, span_local) + back * d
        hit, t = self.scene.cast(frame.world(starts), -(d @ frame.R), length=2 * back)
        if np.all(np.isnan(t)):
            return None, hit
        return hit[int(np.nanargmin(t))], hit

    # -- porion, orbits, Frankfort frame --------------------------------------------------------------------
    def porion(self, frame: Frame, side: str) -> np.ndarray:
        """Top of the bony external auditory meatus at its lateral opening.

        Lateral range image (rays along -s*x') around the seed; the meatus is the hole whose rays go >= 10 mm deeper
        than the surrounding surface (median depth of a 6-10 mm ring); porion is the first pixel above the hole's
        top-centre that is back on the lateral surface (within 3 mm of the ring depth).
        """
        s = SIDES[side]
        R = np.stack([frame.R[1], -s * frame.R[0], frame.R[2]])
        c = np.asarray(self.eam_seeds[side], float)
        start = s * frame.local(c)[0] - 95.0
        us, vs, hit, t = range_image(self.scene, R, c, (-15, 15), (-15, 15), start, res=0.5, length=90)
        U, W = np.meshgrid(us, vs)
        r = np.hypot(U, W)
        ring = float(np.nanmedian(t[(r > 6) & (r < 10)]))
        depth = np.where(np.isnan(t), np.inf, t)
        deep = depth > ring + 10.0
        labels, _ = ndimage.label(deep)
        cand = np.where(deep & (r < 3), np.where(np.isinf(depth), 1e9, depth), -1.0)
        j, i = np.unravel_index(int(np.argmax(cand)), t.shape)
        hole = labels == labels[j, i]
        top = W[hole].max()
        i_col = int(np.argmin(np.abs(us - U[hole & (W == top)].mean())))
        j = int(np.argmin(np.abs(vs - top)))
        while j < len(vs) - 1 and not depth[j, i_col] <= ring + 3.0:
            j += 1
        self.extra[f"eam_{side}"] = {"hole_pixels": int(hole.sum()), "ring_depth_mm": round(ring, 2),
                                     "hole_size_mm": [float(np.ptp(U[hole])) + 0.5, float(np.ptp(W[hole])) + 0.5]}
        return hit[j, i_col]

    def orbit_opening(self, frame: Frame, side: str):
        """Coarse orbital margin: the opening in a range image along the orbit's axis (frame yawed 20 deg).

        The opening is the connected region around the seed whose rays go >= 20 mm deeper than the shallowest 2 %
        of the image (the brow and cheek), holes filled; the margin points are the hits of the pixels just outside.
        Returns (margin points LPS (M, 3), centre of the opening in frame coordinates).
        """
        s = SIDES[side]
        a = np.radians(ORBIT_YAW_DEG) * s
        Rl = np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        R = Rl @ frame.R
        us, vs, hit, t = range_image(self.scene, R, np.asarray(self.orbit_seeds[side], float), (-40, 40), (-32, 32),
                                     -60, res=0.5, length=150)  # fmt: skip
        base = np.nanpercentile(t, 2)
        deep = np.where(np.isnan(t), np.inf, t) > base + 20.0
        e = self.orbit_bridge_px
        core = ndimage.binary_erosion(deep, iterations=e) if e else deep
        labels, _ = ndimage.label(core)
        comp = labels == labels[np.argmin(np.abs(vs)), np.argmin(np.abs(us))]
        if e:  # grown back inside the deep rays: the opening without what a narrow bridge joined to it
            comp = ndimage.binary_dilation(comp, iterations=e) & deep
        comp = ndimage.binary_fill_holes(comp)
        if comp[0].any() or comp[-1].any() or comp[:, 0].any() or comp[:, -1].any():
            raise RuntimeError(f"orbit {side}: the opening reaches the edge of the view; move ORBIT_SEEDS")
        ring = ndimage.binary_dilation(comp) & ~comp
        pts = hit[ring]
        pts = pts[np.isfinite(pts[:, 0])]
        loc = frame.local(pts)
        centre = 0.5 * (loc.min(0) + loc.max(0))
        return pts, centre

    def orbit_crests(self, frame: Frame, side: str):
        """Refine the margin where the definitions need it; returns dict of sci, or, en, ex (LPS) and details.

        or / sci: in parasagittal sections 1 mm apart across the middle third of the orbit's width, the margin crest
        is the extreme point towards anterior-superior (lower margin) or anterior-inferior (upper margin), i.e.
        where the surface turns through 45 deg from facing forwards to facing into the orbit; or = the lowest lower
        crest (where the margin is flat, the middle of its lowest stretch: ``lowest_stretch``), sci = the highest
        upper crest. ex / en: in the horizontal section through the opening's centre, the
        lateral crest is the most anterior point of the lateral rim, the medial crest the extreme point towards
        anterior-lateral (45 deg) on the medial rim (anterior lacrimal crest / frontal process of the maxilla).
        """
        s = SIDES[side]
        rim, centre = self.orbit_opening(frame, side)
        loc = frame.local(rim)
        x0, x1 = loc[:, 0].min(), loc[:, 0].max()
        width = x1 - x0
        xs = np.arange(x0 + width / 3, x1 - width / 3 + 1e-9, 1.0)
        lower, upper = [], []
        for x in xs:
            near = loc[np.abs(loc[:, 0] - x) < 1.0]
            lo_pt = near[near[:, 2] < centre[2]]
            hi_pt = near[near[:, 2] > centre[2]]
            if len(lo_pt):
                q = lo_pt[np.argmin(lo_pt[:, 2])]
                p, _ = self.support(frame, [x, q[1], q[2]], [0, -1, 1], unit([0, 1, 1]), np.arange(-8, 8.01, 0.25))
                if p is not None:
                    lower.append(p)
            if len(hi_pt):
                q = hi_pt[np.argmax(hi_pt[:, 2])]
                p, _ = self.support(frame, [x, q[1], q[2]], [0, -1, -1], unit([0, 1, -1]), np.arange(-8, 8.01, 0.25))
                if p is not None:
                    upper.append(p)
        lower, upper = np.array(lower), np.array(upper)
        orb = lower[lowest_stretch(frame.local(lower)[:, [0, 2]])]
        sci = upper[np.argmax(frame.local(upper)[:, 2])]
        zc = centre[2]
        # Margin points near the centre's height on either side (the opening's outline is sampled unevenly).
        half = 0.5 * (x0 + x1)
        lateral = loc[(s * (loc[:, 0] - half) > 0) & (np.abs(loc[:, 2] - zc) < 3.0)]
        medial = loc[(s * (loc[:, 0] - half) < 0) & (np.abs(loc[:, 2] - zc) < 3.0)]
        lat = lateral[np.argmax(s * lateral[:, 0])]
        med = medial[np.argmin(s * medial[:, 0])]
        ex, _ = self.support(frame, [lat[0], lat[1], zc], [0, -1, 0], [s, 0, 0], np.arange(-10, 6.01, 0.25))
        d_med = unit([s, -1, 0])
        en, _ = self.support(frame, [med[0], med[1], zc], d_med, unit([s, 1, 0]), np.arange(-8, 8.01, 0.25))
        return {"or": orb, "sci": sci, "ex": ex, "en": en, "rim": rim, "centre": centre,
                "lower_crests": lower, "upper_crests": upper}  # fmt: skip

    def build_frame(self) -> Frame:
        sk = self.scene.skull.vertices
        plane = symmetry_plane(sk[sk[:, 2] > self.cranium_min_z][::2], iterations=400, trim_pct=85.0,
                               restarts_deg=3.0)
        self.plane = plane
        n, d = plane["normal"], plane["d"]
        self.log(f"midsagittal plane: n = {np.round(n, 5).tolist()}, d = {d:.3f} mm, "
                 f"residual {plane['residual_mm']:.2f} mm, {plane['iterations']} ICP steps")  # fmt: skip
        centre = sk.mean(0)
        frame = Frame(n, np.array([0.0, 0.0, 1.0]), centre - (centre @ n - d) * n)
        for _ in range(4):
            po = {sd: self.porion(frame, sd) for sd in SIDES}
            orbits = {sd: self.orbit_crests(frame, sd) for sd in SIDES}
            o_mid = 0.5 * (orbits["L"]["or"] + orbits["R"]["or"])
            nfh = np.cross(po["L"] - po["R"], o_mid - po["R"])
            nfh *= np.sign(nfh[2]) / np.linalg.norm(nfh)
            pm = 0.5 * (po["L"] + po["R"])
            new = Frame(n, nfh, pm - (pm @ n - d) * n)
            change = np.abs(new.R - frame.R).max()
            frame = new
            if change < 1e-4:
                break
        self.frame, self.porions, self.orbits = frame, po, orbits
        tilt = np.degrees(np.arccos(np.clip(frame.R[2] @ [0, 0, 1], -1, 1)))
        self.log(f"Frankfort frame: z' = {np.round(frame.R[2], 5).tolist()} ({tilt:.2f} deg from scanner z)")
        return frame

    # -- midline of the cranium ----------------------------------------------------------------------------------
    def front_profile(self, frame: Frame, z_from: float, z_to: float, step: float = 0.25, x: float = 0.0):
        """Hits of rays along +y' in the section x' = `x`, one per z' in [z_from, z_to]; (z (N,), local (N, 3))."""
        zs = np.arange(z_from, z_to + 1e-9, step)
        starts = np.stack([np.full_like(zs, x), np.full_like(zs, -170.0), zs], 1)
        hit, t = self.scene.cast(frame.world(starts), frame.R[1], length=200)
        return zs, frame.local(hit)

    runs = staticmethod(mask_runs)

    def place_cranial_midline(self) -> None:
        F = self.frame
        zs, prof = self.front_profile(F, -40.0, 125.0)
        anterior = np.isfinite(prof[:, 1]) & (prof[:, 1] < -60.0)
        runs = self.runs(anterior)
        # The facial midline profile in three runs of bone that faces forwards: frontal + nasal bones (top), the
        # maxilla below the piriform aperture, (the mandible is handled in its own plane).
        nasofrontal = max(runs, key=lambda r: zs[r[1] - 1])
        below = [r for r in runs if zs[r[1] - 1] < zs[nasofrontal[0]] - 5]
        a0, a1 = nasofrontal
        nf_z, nf = zs[a0:a1], prof[a0:a1]
        na_i = 0  # the lowest ray that still meets the nasal bones
        self.put("na", F.world(nf[na_i]),
                 "rhinion: the anterior-inferior tip of the nasal bones = the lowest midline ray (0.25 mm steps, along "
                 "+y' in the Frankfort frame) that still meets the nasal bones before the profile drops into the "
                 "piriform aperture",
                 "thin nasal-bone tips can fall below the bone level in a 1 mm CT: the true tip may be 1-2 mm longer")
        sci_z = 0.5 * (F.local(self.orbits["L"]["sci"])[2] + F.local(self.orbits["R"]["sci"])[2])
        win = (nf_z > sci_z - 5.0) & (nf_z < sci_z + 20.0)
        g_i = np.nonzero(win)[0][np.argmin(nf[win, 1])]
        self.put("g", F.world(nf[g_i]),
                 "glabella: the most anterior (min y') point of the midsagittal profile between the supraorbital "
                 f"ridges (z' from 5 mm below to 20 mm above the mean supraorbital height, {sci_z:.1f} mm)")
        between = slice(na_i, g_i + 1)
        n_i = na_i + int(np.argmax(nf[between, 1]))
        self.put("n", F.world(nf[n_i]),
                 "nasion: the deepest (max y') point of the midline nasal-root concavity between na and g",
                 "the frontonasal suture is not visible in this 1 mm CT; the deepest point of the concavity stands in")
        self.profile = {"zs": zs, "prof": prof}
        if not below:
            why = ("no forward-facing bone on the midline below the nasal bones: the anterior maxilla lies below the "
                   "bone level in this CT")
            for name in ("tr", "a", "sd"):
                self.undefine(name, why + (" (tr's height needs the nasal spine)" if name == "tr" else ""))
            return
        maxilla = min(below, key=lambda r: prof[r[0]:r[1], 1].min())  # the run holding the ANS, the most anterior
        # tr: facial thirds canon, upper third (hairline to glabella) = middle third (glabella to subnasale ~ ANS).
        m0, m1 = maxilla
        mz, mx = zs[m0:m1], prof[m0:m1]
        ans_i = int(np.argmin(mx[:, 1]))
        self.ans_tip_local = mx[ans_i]
        tr_z = nf[g_i, 2] + (nf[g_i, 2] - mx[ans_i, 2])
        tr_i = int(np.argmin(np.abs(nf_z - tr_z)))
        self.put("tr", F.world(nf[tr_i]),
                 "supraglabella at the hairline: midline frontal profile at the height given by the facial-thirds "
                 f"canon (hairline-glabella = glabella-subnasale, subnasale ~ ANS tip): z' = {tr_z:.1f} mm",
                 "the hairline has no bony landmark; the canon is a population rule (SD ~ 5-8 mm in height)")
        self.extra["midline_profile_runs_z"] = {"nasofrontal": [float(nf_z[0]), float(nf_z[-1])],
                                                "maxilla": [float(mz[0]), float(mz[-1])]}  # fmt: skip
        # a: the concavity between the alveolar process (its most anterior point, >= 3 mm below the spine tip) and
        # the ANS tip; its deepest point is the most posterior one (max y'); then as high as possible at (near) that
        # depth.
        pr_i = int(np.argmin(mx[: max(ans_i - 12, 1), 1]))
        seg = mx[pr_i:ans_i + 1]
        deepest = float(seg[:, 1].max())
        cand = np.nonzero(seg[:, 1] >= deepest - 0.25)[0]
        a_i = pr_i + int(cand.max())
        self.put("a", F.world(mx[a_i]),
                 "mid-philtrum (A point): the deepest (max y') point of the midline concavity between the most "
                 "anterior point of the alveolar process and the ANS tip, moved up to the highest point still within "
                 "0.25 mm of that depth (Table 1: as high as possible before the curvature of the anterior nasal "
                 "spine begins)",
                 f"the concavity is shallow on this edentulous, resorbed maxilla "
                 f"({deepest - 0.5 * (seg[0, 1] + seg[-1, 1]):.1f} mm behind its ends on average)")
        self.alveolar_front_local = mx[pr_i]
        # sd: the upper central incisors are missing (edentulous maxilla): the alveolar crest in the midline.
        ys = np.arange(mx[ans_i, 1] - 2.0, mx[ans_i, 1] + 14.0 + 1e-9, 0.25)
        starts = np.stack([np.zeros_like(ys), ys, np.full_like(ys, mx[0, 2] - 6.0)], 1)
        hit, t = self.scene.cast(F.world(starts), F.R[2], length=25)
        loc = F.local(hit)
        i = int(np.nanargmin(loc[:, 2]))
        self.put("sd", hit[i],
                 "supradentale: the maxilla is edentulous (no central incisors), so the midline alveolar crest stands "
                 "in: the lowest point of the anterior alveolar ridge in the midsagittal plane (rays along +z')",
                 "no upper incisors: the CEJ level is unknown and the resorbed ridge lies higher than it did")

    # -- side of the skull ---------------------------------------------------------------------------------------
    def lateral_image(self, side: str, y_rng, z_rng, res: float = 0.5):
        """Rays along -s*x' from x' = s*95 over a (y', z') grid: (ys, zs, hits (Z, Y, 3) LPS, lateral x' (Z, Y))."""
        F, s = self.frame, SIDES[side]
        R = np.stack([F.R[1], -s * F.R[0], F.R[2]])
        c = F.world([0.0, 0.0, 0.0])
        us, vs, hit, t = range_image(self.scene, R, c, y_rng, z_rng, -95.0, res=res, length=95)
        lateral = s * F.local(hit.reshape(-1, 3))[:, 0].reshape(t.shape)
        return us, vs, hit, lateral

    def lateral_point(self, side: str, y: float, z: float) -> np.ndarray:
        """The skull surface met by a ray from the side (along -s*x') at frame height z' and depth y'."""
        s = SIDES[side]
        p = self.ray(self.frame, [s * 95.0, y, z], [-s, 0.0, 0.0], length=95)
        if p is None:
            raise RuntimeError(f"no bone on the {side} side at y'={y:.1f}, z'={z:.1f}")
        return p

    def place_lateral(self) -> None:
        F = self.frame
        for side, s in SIDES.items():
            po = F.local(self.porions[side])
            ex = F.local(self.orbits[side]["ex"])
            # zy: the arch from 10 mm behind the lateral orbital margin to 12 mm in front of the porion, in the band
            # z' -12..+6 mm around FH; the most lateral hit.
            y0, y1 = ex[1] + 10.0, po[1] - 12.0
            ys, zs, hit, lat = self.lateral_image(side, (y0, y1), (po[2] - 12.0, po[2] + 6.0))
            j, i = np.unravel_index(int(np.nanargmax(lat)), lat.shape)
            self.put(f"zy_{side}", hit[j, i],
                     "zygomatic arch: the most lateral point of the arch seen from the side/above (lateral rays over "
                     f"y' {y0:.0f}..{y1:.0f} mm, 10 mm behind ex to 12 mm before the porion, and z' within -12..+6 mm "
                     f"of FH); lies {100 * (ys[i] - y0) / (y1 - y0):.0f} % of the way back along that span")
            # sg: on the temporal bone above and slightly forward of the meatus.
            self.put(f"sg_{side}", self.lateral_point(side, po[1] - 6.0, po[2] + 6.0),
                     "supraglenoid: the lateral skull surface 6 mm anterior to and 6 mm above the porion (top of the "
                     "bony external auditory meatus, found in the CT as the opening of the air canal in the bone)",
                     "'above and slightly forward' is not quantified in Table 1; 6 mm / 6 mm is a choice")
            # mp: the mastoid's lateral surface bulges most near its base (it narrows towards the tip and merges into
            # the equally wide supramastoid region above), so take the most lateral point at the process's mid-height,
            # halfway between the porion and the mastoid tip (lowest bone 2-30 mm behind the porion, 45-60 mm lateral).
            yy = np.arange(po[1] + 2.0, po[1] + 30.0 + 1e-9, 0.5)
            xx = np.arange(45.0, 60.0 + 1e-9, 0.5)
            Y, X = np.meshgrid(yy, xx)
            starts = np.stack([s * X.ravel(), Y.ravel(), np.full(X.size, po[2] - 60.0)], 1)
            hit, t = self.scene.cast(F.world(starts), F.R[2], length=55)
            tip = F.local(hit[int(np.nanargmin(np.where(np.isnan(t), np.inf, t)))])
            z_mid = 0.5 * (po[2] + tip[2])
            ys, zs, hit, lat = self.lateral_image(side, (po[1] + 2.0, po[1] + 30.0), (z_mid, z_mid))
            i = int(np.nanargmax(lat[0]))
            self.put(f"mp_{side}", hit[0, i],
                     "mastoid process: the most lateral point (lateral rays, 2-30 mm behind the porion) at the "
                     f"process's mid-height, halfway between the porion and the mastoid tip (tip z' = {tip[2]:.1f} mm)",
                     "the lateral surface widens steadily upwards into the supramastoid region, so 'most lateral' "
                     "needs a height; mid-height is a choice")
            # lo: on the vertical line dropped from the lateral orbital margin (through ex), 10 mm below the orbit
            # (below the level of its lowest margin point, orbitale).
            orb = F.local(self.orbits[side]["or"])
            target = np.array([ex[0], ex[1], orb[2] - 10.0])
            d = unit([-s, 1.0, 0.0])  # from anterolateral
            p = self.ray(F, target - 30.0 * d, d, length=60)
            self.put(f"lo_{side}", p,
                     "lateral orbit: on the vertical (z') line dropped from the lateral orbital margin (through ex), "
                     "10 mm below the orbit (below the height of or), on the zygoma's anterolateral surface (ray from "
                     "anterolateral, 45 deg)",
                     "'10 mm below the orbit' is read as below the orbit's lowest margin level; read as 10 mm below ex "
                     "it would sit ~8 mm higher, on the frontal process")
            # im: lower border of the cheekbone below the orbit, midway between or and ex in x'.
            x = 0.5 * (orb[0] + ex[0])
            zs_, prof = self.front_profile(F, orb[2] - 40.0, orb[2] - 4.0, x=x)
            ok = np.isfinite(prof[:, 1]) & (prof[:, 1] < orb[1] + 12.0)
            # The anterior cheek surface below the orbit ends at the lower border of the malar, where the front rays
            # start to miss it (pass behind, into the infratemporal region or onto the far-back maxilla).
            run = max(self.runs(ok), key=lambda r: zs_[r[1] - 1])
            seg = prof[run[0]:run[1]]
            d = unit([0.0, -1.0, -1.0])
            k = int(np.argmax(seg @ d))
            self.put(f"im_{side}", F.world(seg[k]),
                     "inferior malar: in the parasagittal section midway (x') between or and ex, the lower end of the "
                     "cheekbone's anterior surface: the extreme point towards anterior-inferior (45 deg) of the "
                     "continuous front-facing bone below the orbit",
                     "a soft definition (Table 1: 'the lower portion of the maxilla, still on the cheekbone')")

    # -- mandible ------------------------------------------------------------------------------------------------
    def mandible_points(self) -> np.ndarray:
        """Skull-mesh vertices of the mandible below the mouth (z' < -35 mm) and in front of the spine (y' < -15)."""
        loc = self.frame.local(self.scene.skull.vertices)
        return self.scene.skull.vertices[(loc[:, 2] < -35.0) & (loc[:, 1] < -15.0)]

    def build_mandible_frame(self) -> Frame:
        """The mandible's own symmetry plane (mirror ICP on its body); it can sit askew of the cranium when open."""
        F = self.frame
        plane = symmetry_plane(self.mandible_points(), iterations=400, trim_pct=85.0)
        n, d = plane["normal"], plane["d"]
        n = n * np.sign(n @ F.R[0])
        d = d * np.sign(plane["normal"] @ F.R[0])
        self.mandible_plane = {**plane, "normal": n, "d": d}
        self.mframe = Frame(n, F.R[2], F.o - (F.o @ n - d) * n)
        angle = np.degrees(np.arccos(np.clip(n @ F.R[0], -1, 1)))
        shift = float(self.mframe.o @ F.R[0] - F.o @ F.R[0])
        self.log(f"mandible plane: n = {np.round(n, 5).tolist()}, {angle:.1f} deg from the cranial plane, "
                 f"{shift:+.1f} mm along x' at the porion level")  # fmt: skip
        # Opening of the jaw: the mandibular plane (tangent to the lower border through menton) against FH.
        loc = F.local(self.mandible_points())[:, 1:]
        from scipy.spatial import ConvexHull

        hull = ConvexHull(loc)
        best, angle_mp = 0.0, None
        for a, b in hull.simplices:
            e = loc[b] - loc[a]
            nrm = np.array([e[1], -e[0]])
            if nrm @ (loc[a] - loc.mean(0)) < 0:
                nrm = -nrm
            # lower-border edges: outward normal mostly downwards; take the longest (antegonial-menton tangent)
            if nrm[1] < -0.5 * np.linalg.norm(nrm) and np.linalg.norm(e) > best:
                best, angle_mp = float(np.linalg.norm(e)), abs(float(np.degrees(np.arctan2(e[1], e[0]))))
        angle_mp = min(angle_mp, 180.0 - angle_mp)
        self.extra["mandibular_plane_angle_to_FH_deg"] = round(angle_mp, 1)
        self.log(f"mandibular plane (lower-border tangent) vs FH: {angle_mp:.1f} deg (adult mean ~{FMA_MEAN_DEG:.0f}): "
                 "the jaw is not rotated open, so the mandible keeps the Frankfort orientation")  # fmt: skip
        return self.mframe

    def lower_central_incisors(self) -> dict[str, dict[str, np.ndarray]]:
        """Incisal edge and labial cemento-enamel junction of each lower central incisor (mandible frame).

        Crowns: in a slab 6 mm below the highest point of the lower front teeth (the cervical third, where
        neighbouring crowns no longer touch), CT > 1500 HU blobs; the centrals are the nearest blob on each side of
        the mandibular midline. Edge: the highest bone hit
        over the crown. CEJ: going down the labial surface (section through the crown's centre), the first point
        where the densest sample 1.0-2.0 mm beneath the surface drops below 1900 HU (enamel ~2300 HU, root dentine
        ~1550 HU in this scan), midway between that sample and the one above.
        """
        M = self.mframe
        xs = np.arange(-15.0, 15.0 + 1e-9, 0.25)
        ys = np.arange(-100.0, -75.0 + 1e-9, 0.25)
        X, Y = np.meshgrid(xs, ys)
        starts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, -42.0)], 1)
        hit, t = self.scene.cast(M.world(starts), -M.R[2], length=25)
        top = float(np.nanmax(M.local(hit)[:, 2]))
        Z = np.full(X.shape, top - 6.0)
        hu = self.scene.sample_hu(M.world(np.stack([X, Y, Z], -1).reshape(-1, 3))).reshape(X.shape)
        labels, n = ndimage.label(hu > 1500.0)
        cents = np.array(ndimage.center_of_mass(np.ones_like(hu), labels, range(1, n + 1)))
        cx = np.interp(cents[:, 1], np.arange(len(xs)), xs)
        cy = np.interp(cents[:, 0], np.arange(len(ys)), ys)
        sizes = ndimage.sum(np.ones_like(hu), labels, range(1, n + 1)) * 0.25**2
        keep = sizes > 2.0
        cx, cy = cx[keep], cy[keep]
        out = {}
        for side, sgn in SIDES.items():
            cand = np.nonzero(sgn * cx > 0)[0]
            k = cand[np.argmin(np.abs(cx[cand]))]
            x0, y0 = float(cx[k]), float(cy[k])
            # incisal edge: highest hit within 1.5 mm of the crown centre
            near = np.hypot(X.ravel() - x0, Y.ravel() - y0) < 1.5
            loc = M.local(hit[near])
            edge = hit[near][int(np.nanargmax(loc[:, 2]))]
            zs = np.arange(top, top - 14.0, -0.25)
            starts = np.stack([np.full_like(zs, x0), np.full_like(zs, -130.0), zs], 1)
            lab_hits, tt = self.scene.cast(M.world(starts), M.R[1], length=80)
            dens = np.full(len(zs), np.nan)
            for i, h in enumerate(lab_hits):
                if np.isfinite(tt[i]):
                    dens[i] = self.scene.sample_hu(h[None] + np.outer([1.0, 1.5, 2.0], M.R[1])).max()
            enamel = np.nonzero(dens >= 1900.0)[0]
            if not len(enamel):
                raise RuntimeError(f"lower central incisor {side}: no enamel found")
            i = int(enamel[0])
            while i + 1 < len(zs) and not (dens[i + 1] < 1900.0):
                i += 1
            cej = 0.5 * (lab_hits[i] + lab_hits[i + 1])
            out[side] = {"edge": edge, "cej": cej, "centre_local": np.array([x0, y0, top - 6.0])}
        self.extra["lower_incisor_slab_crowns_x_mm"] = sorted(round(float(v), 1) for v in cx)
        return out

    def place_mandible_midline(self) -> None:
        M = self.mframe
        inc = self.lower_central_incisors()
        self.incisors = inc
        cej = 0.5 * (inc["L"]["cej"] + inc["R"]["cej"])
        self.put("id", cej,
                 "infradentale: midway between the labial cemento-enamel junctions of the two lower central incisors "
                 "(CEJ = lower end of the enamel, where the CT 1-2 mm beneath the labial surface drops below 1900 HU)",
                 "the alveolar bone has receded well below the CEJ (exposed roots), so the point lies on the teeth; "
                 "enamel thins to nothing at the CEJ, which a 1 mm CT blurs (+-1 mm)")
        zs, prof = self.front_profile(M, -100.0, -40.0)
        ok = np.isfinite(prof[:, 1]) & (prof[:, 1] < -70.0)
        run = min(self.runs(ok), key=lambda r: zs[r[0]])  # the symphysis and the lower front teeth
        cz, cp = zs[run[0]:run[1]], prof[run[0]:run[1]]
        id_z = M.local(cej)[2]
        win = (cz > cz[0] + 2.0) & (cz < id_z - 10.0)
        pog_i = np.nonzero(win)[0][np.argmin(cp[win, 1])]
        self.extra["mandible_offset_at_pog_mm"] = round(float(self.frame.local(M.world(cp[pog_i]))[0]), 2)
        self.put("pog", M.world(cp[pog_i]),
                 "pogonion: the most anterior (min y') point of the chin on the mandible's own midsagittal profile "
                 "(from 2 mm above its lowest ray to 10 mm below id)",
                 "a retrusive chin: the profile is flat over ~10 mm, so the vertical position is soft (+-3 mm)")
        # b: the midline profile dips into the embrasure between the central incisors' necks, so the concavity is
        # taken on the anterior envelope of the sections x'' = -2.5..+2.5 mm (most anterior hit per height).
        idl = M.local(cej)
        env = []
        for x in np.arange(-2.5, 2.5 + 1e-9, 0.5):
            env.append(self.front_profile(M, cp[pog_i, 2], idl[2], x=x)[1])
        env = np.array(env)  # (X, Z, 3)
        k = np.nanargmin(np.where(np.isnan(env[..., 1]), np.inf, env[..., 1]), axis=0)
        seg = env[k, np.arange(env.shape[1])]
        chord = unit(idl[1:] - cp[pog_i, 1:])
        rel = seg[:, 1:] - cp[pog_i, 1:]
        depth = rel[:, 0] * chord[1] - rel[:, 1] * chord[0]  # behind the upward chord (posterior) is positive
        b_i = int(np.nanargmax(depth))
        mid = env[env.shape[0] // 2, b_i]
        b_pt = mid if np.isfinite(mid[1]) and mid[1] - seg[b_i, 1] < 1.0 else seg[b_i]
        self.put("b", M.world(b_pt),
                 "supramentale: the deepest point, measured from the chord pog-id, of the anterior envelope of the "
                 "mandible's profile (most anterior hit of the sections within 2.5 mm of its midline, so that the "
                 "embrasure between the incisors does not count); the midline hit at that height",
                 f"a shallow concavity ({depth[b_i]:.1f} mm) on roots bared by alveolar recession")
        self.place_menton(cp[pog_i])

    def place_menton(self, pog_local: np.ndarray) -> None:
        """me: lowest point of the symphysis: rays upwards in the mandible's midline plane, behind pogonion."""
        M = self.mframe
        ys = np.arange(pog_local[1] - 3.0, pog_local[1] + 15.0 + 1e-9, 0.25)
        starts = np.stack([np.zeros_like(ys), ys, np.full_like(ys, pog_local[2] - 30.0)], 1)
        hit, t = self.scene.cast(M.world(starts), M.R[2], length=40)
        i = int(np.nanargmin(M.local(hit)[:, 2]))
        self.put("me", hit[i],
                 "menton: the lowest point of the symphysis in the mandible's midsagittal plane (rays along +z' up to "
                 "15 mm behind pog)")

    def place_gonion(self) -> None:
        """go: needs me (the lower-border tangent runs through it); the construction is the detector's own
        (:func:`facerecon.fitting.autolandmarks.gonial_angle`), in the side view of the Frankfort frame."""
        F = self.frame
        verts = self.scene.skull.vertices
        L = F.local(verts)
        me = F.local(self.points["me"])[1:] * np.array([-1.0, 1.0])  # (anterior, superior): y' is posterior
        for side, s in SIDES.items():
            m = (s * L[:, 0] > 35.0) & (L[:, 1] < -5.0) & (L[:, 1] > -80.0) & (L[:, 2] < -20.0) & (L[:, 2] > -95.0)
            p2 = L[m][:, 1:] * np.array([-1.0, 1.0])
            g2, ang = gonial_angle(p2, me)
            near = np.nonzero(m)[0][np.linalg.norm(p2 - g2, axis=1) < 5.0]
            k = near[int(np.argmax(s * L[near, 0]))]
            self.put(f"go_{side}", verts[k],
                     "gonion: in the side projection (y', z') of the mandible, where the bisector of the "
                     "posterior-ramus tangent (convex-hull edge) and the lower-border tangent through menton, drawn "
                     f"from their intersection, meets the outline (gonial angle {ang:.0f} deg); go = the most lateral "
                     "mandible point within 5 mm of it in that projection")
            self.extra[f"gonion_constructed_{side}_yz"] = [round(float(-g2[0]), 2), round(float(g2[1]), 2)]

    def place_frontal_eminences(self) -> None:
        """fe: the frontal bosses as bulges above a sphere fitted to the forehead.

        Frontal range image (1 mm); a least-squares sphere through the forehead hits (|x'| < 50 mm, 10-70 mm above
        the supraorbital level); fe = the largest outward residual on each side, 10-45 mm from the midline and
        20-55 mm above the supraorbital level (above the superciliary arches, which show as a second, lower bulge).
        """
        F = self.frame
        sci = 0.5 * (F.local(self.orbits["L"]["sci"])[2] + F.local(self.orbits["R"]["sci"])[2])
        us, vs, hit, t = range_image(self.scene, F.R, F.o, (-60, 60), (sci - 5.0, sci + 80.0), -170, res=1.0,
                                     length=200)  # fmt: skip
        loc = F.local(hit.reshape(-1, 3)).reshape(hit.shape)
        U, W = np.meshgrid(us, vs)
        sel = np.isfinite(loc[..., 0]) & (np.abs(U) < 50.0) & (W > sci + 10.0) & (W < sci + 70.0)
        X = loc[sel]
        sol, *_ = np.linalg.lstsq(np.c_[2 * X, np.ones(len(X))], (X**2).sum(1), rcond=None)
        c = sol[:3]
        r = float(np.sqrt(sol[3] + c @ c))
        resid = np.linalg.norm(loc - c, axis=-1) - r
        self.extra["forehead_sphere"] = {"centre_frame_mm": c.round(2).tolist(), "radius_mm": round(r, 2),
                                         "rms_mm": round(float(np.sqrt(np.mean(resid[sel] ** 2))), 2)}  # fmt: skip
        for side, s in SIDES.items():
            win = (s * U >= 10.0) & (s * U <= 45.0) & (W >= sci + 20.0) & (W <= sci + 55.0) & np.isfinite(resid)
            j, i = np.unravel_index(int(np.argmax(np.where(win, resid, -np.inf))), resid.shape)
            self.put(f"fe_{side}", hit[j, i],
                     "frontal eminence: the most projecting point of each frontal boss = the largest outward residual "
                     f"from a sphere fitted to the forehead (r = {r:.0f} mm), 10-45 mm from the midline and 20-55 mm "
                     "above the supraorbital margins",
                     f"the bosses are low ({resid[j, i]:.1f} mm above the sphere)")
    # -- teeth and alveolar arches -------------------------------------------------------------------------------
    def arch(self, frame: Frame, jaw: str) -> dict:
        """The alveolar arch of one jaw as a symmetric curve in the frame's (x', y') plane.

        Height map of the jaw surface facing the open mouth (rays from z' = -42 mm, in the gap between the jaws:
        downwards onto the mandible, upwards onto the maxilla); along radial lines from (0, -45) every degree, the
        crest is the highest (mandible) or lowest (maxilla) point; r(theta) of both sides (mirrored) is fitted by one
        4th-degree polynomial, so the arch is symmetric about the frame's midline; arc length runs from the midline.
        """
        sign = -1.0 if jaw == "lower" else 1.0
        R = np.stack([frame.R[0], sign * frame.R[2], frame.R[1]])  # u = x', rays along -+z', v = y'
        us, vs, hit, t = range_image(self.scene, R, frame.world([0.0, -50.0, self.gap_z]), (-55, 55), (-50, 40), 0.0,
                                     res=0.5, length=self.arch_ray_mm[jaw])  # fmt: skip
        z = frame.local(hit.reshape(-1, 3))[:, 2].reshape(t.shape)
        z[t == 0] = np.nan  # rays that start inside bone (rami, coronoids)
        f = RegularGridInterpolator((vs - 50.0, us), z, bounds_error=False, fill_value=np.nan)
        centre = np.array([0.0, -45.0])
        rs = np.arange(5.0, 65.0, 0.25)
        th_all, r_all = [], []
        for sgn in (1.0, -1.0):
            for th in np.arange(0.0, 91.0, 1.0):
                dv = np.array([sgn * np.sin(np.radians(th)), -np.cos(np.radians(th))])
                zz = f((centre + rs[:, None] * dv)[:, ::-1])
                if np.all(np.isnan(zz)):
                    continue
                k = int(np.nanargmax(zz) if jaw == "lower" else np.nanargmin(zz))
                th_all.append(th)
                r_all.append(rs[k])
        coef = np.polyfit(th_all, r_all, 4)
        th = np.arange(0.0, max(th_all) + 1e-9, 0.25)
        r = np.polyval(coef, th)
        rms = float(np.sqrt(np.mean((np.polyval(coef, th_all) - np.array(r_all)) ** 2)))

        def curve(sgn: float) -> tuple[np.ndarray, np.ndarray]:
            xy = centre + r[:, None] * np.stack([sgn * np.sin(np.radians(th)), -np.cos(np.radians(th))], 1)
            arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
            return xy, arc

        return {"curve": curve, "height": f, "fit_rms_mm": rms}

    def station(self, frame: Frame, arch: dict, side: str, arc_mm: float, jaw: str) -> dict:
        """Point of the arch `arc_mm` from the midline: crest (frame coordinates) and the outward (buccal) normal."""
        xy, arc = arch["curve"](SIDES[side])
        i = min(int(np.searchsorted(arc, arc_mm)), len(arc) - 2)
        tangent = unit(xy[i + 1] - xy[i])
        normal = np.array([tangent[1], -tangent[0]])
        if normal @ np.array([SIDES[side], 0.0]) < 0:
            normal = -normal
        # crest height: the extreme height across the ridge (+-4 mm along the normal)
        offs = np.arange(-4.0, 4.0 + 1e-9, 0.25)
        zz = arch["height"]((xy[i] + offs[:, None] * normal)[:, ::-1])
        k = int(np.nanargmax(zz) if jaw == "lower" else np.nanargmin(zz))
        crest = np.array([*(xy[i] + offs[k] * normal), zz[k]])
        return {"crest": crest, "normal": np.array([normal[0], normal[1], 0.0]), "arc_mm": float(arc[i])}

    def buccal_point(self, frame: Frame, crest: np.ndarray, normal: np.ndarray, z: float, out: float) -> np.ndarray:
        """First bone met by a horizontal ray towards the crest along -normal, at height z', from `out` mm outside."""
        start = np.array([crest[0], crest[1], z]) + out * normal
        p = self.ray(frame, start, -normal, length=out + 15.0)
        if p is None:
            raise RuntimeError(f"no bone buccal of {crest} at z'={z}")
        return p

    def place_dental(self) -> None:
        F, M = self.frame, self.mframe
        lower_m2 = sum(list(CROWN_WIDTHS_LOWER.values())[:-1]) + 0.5 * CROWN_WIDTHS_LOWER["M2"]
        upper_m2 = sum(list(CROWN_WIDTHS_UPPER.values())[:-1]) + 0.5 * CROWN_WIDTHS_UPPER["M2"]
        lower = self.arch(M, "lower")
        upper = self.arch(F, "upper") if self.upper_ridge_in_ct else None
        self.arches = {"lower": lower, "upper": upper}
        self.extra["arch_fit_rms_mm"] = {"lower": round(lower["fit_rms_mm"], 2),
                                         "upper": None if upper is None else round(upper["fit_rms_mm"], 2)}
        edge = self.lower_incisal_point()
        occl = {}
        for side in SIDES:
            st = self.station(M, lower, side, lower_m2, "lower")
            c = st["crest"]
            # lower border below the crest
            below = self.ray(M, [c[0], c[1], -140.0], [0.0, 0.0, 1.0], length=100)
            zb = M.local(below)[2]
            p = self.buccal_point(M, c, st["normal"], 0.5 * (c[2] + zb), 25.0)
            self.put(f"sbm2_{side}", p,
                     "sub M2: the lower second molars are missing, so their place is estimated along the mandibular "
                     f"alveolar arch (crest curve, symmetric fit) {lower_m2:.2f} mm from the midline (mean crown "
                     "widths I1..M1 + M2/2, Wheeler); on the buccal surface of the body, midway between the crest "
                     "and the lower border there",
                     "no lower molars (edentulous posterior mandible): the M2 position is a population estimate "
                     "(+-5 mm along the arch)")
            occl[side] = M.world(c + np.array([0.0, 0.0, CROWN_HEIGHT_M2_LOWER + CEJ_TO_CREST]))
            self.extra[f"m2_station_{side}"] = {"lower_crest_frame": np.round(F.local(M.world(c)), 2).tolist()}
            if upper is None:
                self.undefine(f"spm2_{side}", "the maxillary alveolar ridge lies below the bone level in this CT (no "
                                              "upper arch to place the second molar's station on)")
                continue
            st_u = self.station(F, upper, side, upper_m2, "upper")
            cu = st_u["crest"]
            p = self.buccal_point(F, cu, st_u["normal"], cu[2] + SPM2_ABOVE_CREST, 12.0)
            self.put(f"spm2_{side}", p,
                     "supra M2: the maxilla is edentulous, so the second molar's place is estimated along the "
                     f"maxillary alveolar ridge (crest curve, symmetric fit) {upper_m2:.2f} mm from the midline (mean "
                     f"crown widths, Wheeler); on the buccal alveolar bone {SPM2_ABOVE_CREST:.0f} mm above the ridge "
                     "crest (ray from the vestibule, 12 mm out, inside the coronoid process)",
                     "edentulous maxilla: the ridge has resorbed inwards and upwards, so both the arch position and "
                     "the height are estimates (+-5 mm)")
            self.extra[f"m2_station_{side}"]["upper_crest_frame"] = np.round(cu, 2).tolist()
        # Lower occlusal plane: the lower incisal edge and both estimated M2 occlusal points.
        pts = np.array([edge, occl["L"], occl["R"]])
        nrm = unit(np.cross(pts[1] - pts[0], pts[2] - pts[0]))
        nrm *= np.sign(nrm @ F.R[2])
        self.occlusal_plane = {"point": edge, "normal": nrm}
        tilt = np.degrees(np.arccos(np.clip(nrm @ F.R[2], -1, 1)))
        self.extra["lower_occlusal_plane_tilt_to_FH_deg"] = round(float(tilt), 1)
        for side, s in SIDES.items():
            st = self.station(M, lower, side, lower_m2, "lower")
            c = F.local(M.world(st["crest"]))
            # height of the occlusal plane along the arch behind the M2 station (z' as a function of x', y')
            ys = np.arange(c[1], c[1] + 35.0, 0.25)
            hits = []
            for y in ys:
                zq = self._plane_z(F, s * 60.0, y)
                hits.append(self.ray(F, [s * 95.0, y, zq], [-s, 0.0, 0.0], length=95))
            lat = np.array([np.nan if h is None else s * F.local(h)[0] for h in hits])
            # the ramus: first lateral hit behind the M2 station that stands > 8 mm outside the crest
            on = np.nonzero(np.nan_to_num(lat, nan=-1e9) > s * c[0] * 1.0 + 8.0)[0]
            j = min(int(on[0]) + 20, len(ys) - 1)  # 5 mm (20 steps of 0.25) behind the anterior border
            self.put(f"ol_{side}", hits[j],
                     "occlusal line: on the lateral face of the mandibular ramus, 5 mm behind its anterior border, at "
                     "the height of the lower occlusal plane (through the lower incisal edge and the estimated M2 "
                     f"occlusal points = crest + {CROWN_HEIGHT_M2_LOWER + CEJ_TO_CREST:.1f} mm)",
                     "no molars in either jaw: the occlusal plane behind the incisors is estimated (+-4 mm in height)")
        self.lower_m2_arc, self.upper_m2_arc = lower_m2, upper_m2

    def lower_incisal_point(self) -> np.ndarray:
        """The front point of the lower occlusal plane: the midpoint of the lower central incisors' edges."""
        return 0.5 * (self.incisors["L"]["edge"] + self.incisors["R"]["edge"])

    def _plane_z(self, frame: Frame, x: float, y: float) -> float:
        """z' of the lower occlusal plane above (x', y')."""
        p0 = frame.local(self.occlusal_plane["point"])
        n = self.occlusal_plane["normal"] @ frame.R.T
        return float(p0[2] - (n[0] * (x - p0[0]) + n[1] * (y - p0[1])) / n[2])

    # -- guides (paper section 4.3) ------------------------------------------------------------------------------
    def place_guides(self) -> None:
        self.place_nasal_guides()
        self.place_teeth_guides()

    def place_nasal_guides(self) -> None:
        F = self.frame
        g, notes = self.guides, self.guide_notes
        # Piriform aperture: frontal range image; the opening = rays that pass >= 15 mm behind the A point (or
        # meet nothing), connected to a seed on each side of the septum; widest = the outermost opening pixel of each
        # side; the guide point = the bone hit just outside it (the aperture's lateral margin).
        na, a = F.local(self.points["na"]), F.local(self.points["a"])
        z_lo, z_hi = a[2] - 2.0, na[2]
        us, vs, hit, t = range_image(self.scene, F.R, F.o, (-30, 30), (z_lo, z_hi), -170, res=0.25, length=200)
        y = F.local(hit.reshape(-1, 3))[:, 1].reshape(t.shape)
        deep = ~(y < a[1] + 15.0)  # NaN (no bone) counts as deep
        labels, _ = ndimage.label(deep)
        U, W = np.meshgrid(us, vs)
        zc = 0.5 * (a[2] + na[2]) - 5.0
        for side, s in SIDES.items():
            j = int(np.argmin(np.abs(vs - zc)))
            i = int(np.argmin(np.abs(us - s * 6.0)))
            comp = labels == labels[j, i]
            if comp[:, 0].any() or comp[:, -1].any():
                raise RuntimeError("nasal aperture mask leaks to the edge of the view")
            jj, ii = np.nonzero(comp & (s * U > 0))
            k = int(np.argmax(s * us[ii]))
            j, i = jj[k], ii[k]
            while 0 <= i < len(us) and comp[j, i]:
                i += int(s)
            g[f"nasal_aperture_{side}"] = hit[j, i]
        notes["nasal_aperture"] = ("widest points of the piriform aperture in the frontal (Frankfort) view: lateral "
                                   "margin bone just outside the outermost ray that passes into the nasal cavity")
        # Anterior nasal spine: tip = the most anterior point of the maxilla in the midline; base = on the spine's axis
        # at the depth of the A point, midway between the spine's upper surface there and the A point below.
        tip = self.ans_tip_local
        above = self.ray(F, [0.0, a[1], tip[2] + 12.0], [0.0, 0.0, -1.0], length=14)
        base = np.array([0.0, a[1], 0.5 * (F.local(above)[2] + a[2])])
        g["nasal_spine_tip"] = F.world(tip)
        g["nasal_spine_base"] = F.world(base)
        notes["nasal_spine"] = ("tip = most anterior midline point of the maxilla below the aperture; base = where "
                                "the spine leaves the maxilla, on its axis at the depth (y') of the A point. The thin "
                                "spine tip may be truncated by the 1 mm CT / bone level (likely 1-2 mm longer)")

    def place_teeth_guides(self) -> None:
        F = self.frame
        g, notes = self.guides, self.guide_notes
        # Lower front teeth (present): canines and the left first premolar, from a crown slab as for the incisors.
        low = self.lower_canines()
        # The maxilla is edentulous: the upper canine features are estimated from the lower canines with the mean
        # difference between upper and lower intercanine widths (+4 mm each side, Bishara et al. 1997 adults), at
        # the estimated upper crown level.
        upper_cej = self.points["sd"]
        axis = np.array([0.0, -np.sin(np.radians(UPPER_INCISOR_PROCLINATION_DEG)),
                         -np.cos(np.radians(UPPER_INCISOR_PROCLINATION_DEG))])  # fmt: skip
        upper_edge = F.world(F.local(upper_cej) + CROWN_HEIGHT_UPPER_I1 * axis)
        z_mid_crown = 0.5 * (F.local(upper_cej)[2] + F.local(upper_edge)[2])
        for side, s in SIDES.items():
            for key, src in (("canine_premolar", "c_pm1"), ("canine_lateral", "lateral")):
                q = F.local(low[side][src])
                g[f"{key}_{side}"] = F.world([q[0] + s * UPPER_MINUS_LOWER_INTERCANINE / 2.0, q[1], z_mid_crown])
        notes["canines"] = (
            "NO UPPER TEETH (edentulous maxilla). Estimated from the lower canines: x' (transverse, the coordinate the "
            f"frontal-view rules use) = the lower canine point + {UPPER_MINUS_LOWER_INTERCANINE / 2:.0f} mm outwards "
            "(mean upper-lower intercanine difference); y' as the lower point; z' at the estimated upper mid-crown. "
            "Lower measurements (supporting_points): the lower canine/first premolar junction (left: contact with "
            "the present first premolar; right: the first premolar is missing, the canine's distal edge) and the "
            "outermost point of each lower canine's crown (its distal contour). Teeth are identified by count from "
            "the mandibular midline (third crown = canine, fourth = first premolar). The upper estimates carry the "
            "uncertainty of the population offset (SD of intercanine widths ~2 mm per jaw).")
        g["upper_cej"], g["upper_incisor_edge"] = upper_cej, upper_edge
        notes["upper_incisors"] = (
            "NO UPPER INCISORS. upper_cej = the midline alveolar ridge crest (= sd), the nearest bone to the former "
            "CEJ (the resorbed ridge lies above it); upper_incisor_edge = upper_cej + "
            f"{CROWN_HEIGHT_UPPER_I1} mm (mean maxillary central crown height, Wheeler) along an axis proclined "
            f"{UPPER_INCISOR_PROCLINATION_DEG:.0f} deg from FH-vertical, so upper_crown_height is not a measurement.")
        inc = self.incisors
        g["lower_cej"] = self.points["id"]
        g["lower_incisor_edge"] = 0.5 * (inc["L"]["edge"] + inc["R"]["edge"])
        notes["lower_incisors"] = (
            "lower central incisors present: edge = midpoint of the two incisal edges (highest crown points); CEJ = "
            "id (midpoint of the labial enamel ends, CT 1-2 mm under the surface < 1900 HU). The incisal edges are "
            "worn (crown height below the 9 mm unworn mean). Alveolar bone has receded below the CEJ.")
        self.supporting = {
            **{f"lower_canine_premolar_{sd}": low[sd]["c_pm1"] for sd in SIDES},
            **{f"lower_canine_lateral_{sd}": low[sd]["lateral"] for sd in SIDES},
            **{f"lower_incisor_cej_{sd}": inc[sd]["cej"] for sd in SIDES},
            **{f"lower_incisor_edge_{sd}": inc[sd]["edge"] for sd in SIDES},
        }

    def lower_canines(self) -> dict[str, dict[str, np.ndarray]]:
        """Lower canine per side: its junction with the first premolar and its most lateral crown point.

        The crowns are CT > 1500 HU blobs in slabs 0.5-4 mm below the incisal level (mandible frame). 1 mm below it
        the crowns stand apart: the canine is the third blob from the midline, the first premolar the fourth (when
        present and within 4 mm of it). Junction: midway between the closest canine and premolar pixels there (their
        contact); where the premolar is missing, the canine's distal-most pixel over all slabs, 0.5 mm inwards.
        It is taken to the labial surface by a ray from the front (a frontal-view guide keeps its x'). Most lateral
        point: the outermost crown pixel of all slabs that is not beyond the junction and within 2.5 mm (y') of the
        canine's cusp (the canine's distal contour, not the premolar behind it).
        """
        M = self.mframe
        xs = np.arange(-30.0, 30.0 + 1e-9, 0.25)
        ys = np.arange(-100.0, -65.0 + 1e-9, 0.25)
        X, Y = np.meshgrid(xs, ys)
        top = max(M.local(self.incisors[sd]["edge"])[2] for sd in SIDES)
        slabs = {}
        for dz in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0):
            hu = self.scene.sample_hu(M.world(np.stack([X, Y, np.full(X.shape, top - dz)], -1).reshape(-1, 3)))
            slabs[dz] = ndimage.label(hu.reshape(X.shape) > 1500.0)
        labels, n = slabs[1.0]
        idx = np.arange(1, n + 1)
        sizes = ndimage.sum(np.ones(X.shape), labels, idx) * 0.25**2
        cx = np.asarray(ndimage.mean(X, labels, idx))
        out = {}
        for side, s in SIDES.items():
            blobs = sorted((k for k in range(n) if sizes[k] > 1.5 and s * cx[k] > 0), key=lambda k: s * cx[k])
            if len(blobs) < 3:
                raise RuntimeError(f"lower canine {side}: fewer than three crowns beside the midline")
            canine = labels == idx[blobs[2]]
            cxs, cys = X[canine], Y[canine]
            d_i = int(np.argmax(s * cxs))
            distal = np.array([cxs[d_i], cys[d_i]])
            has_pm1 = False
            if len(blobs) > 3:
                pm1 = labels == idx[blobs[3]]
                pm1_px = np.stack([X[pm1], Y[pm1]], 1)
                can_px = np.stack([cxs, cys], 1)
                dd, nn = cKDTree(pm1_px).query(can_px)
                ci = int(np.argmin(dd))
                gap, pi = float(dd[ci]), int(nn[ci])
                has_pm1 = gap < 4.0
            if has_pm1:
                xy = 0.5 * (can_px[ci] + pm1_px[pi])  # the closest canine / premolar pixels: their contact
            else:
                best = distal
                for lab, _ in slabs.values():
                    outer = [k for k in np.unique(lab[(s * X > s * cx[blobs[1]]) & (lab > 0)])]
                    for k in outer:
                        m = lab == k
                        j = int(np.argmax(s * X[m]))
                        if s * X[m][j] > s * best[0]:
                            best = np.array([X[m][j], Y[m][j]])
                xy = best - np.array([0.5 * s, 0.0])
            junction = self.ray(M, np.array([xy[0], xy[1] - 20.0, top - 1.0]), [0.0, 1.0, 0.0], length=30)
            # most lateral canine point: outermost crown pixel of any slab, inside the canine's band
            inner = 0.5 * (cx[blobs[1]] + cx[blobs[2]])
            best, best_dz = None, None
            for dz, (lab, _) in slabs.items():
                m = (lab > 0) & (s * X > s * inner) & (s * X <= s * xy[0] + 0.25) & (np.abs(Y - cys.mean()) < 2.5)
                if m.any():
                    j = int(np.argmax(s * X[m]))
                    if best is None or s * X[m][j] > s * best[0]:
                        best, best_dz = np.array([X[m][j], Y[m][j]]), dz
            lateral = M.world([best[0], best[1], top - best_dz])  # a crown-boundary pixel, snapped later
            out[side] = {"lateral": lateral, "c_pm1": junction, "has_pm1": bool(has_pm1)}
        return out

# ---------------------------------------------------------------------------------------------------------------
# Renders
# ---------------------------------------------------------------------------------------------------------------
LABEL_NUDGE = {"canine_lateral_L": (0, 0, -3.5), "canine_lateral_R": (0, 0, -3.5), "nasal_spine_tip": (0, 0, 3.0),
               "lc_lateral_L": (0, 0, -3.0), "lc_lateral_R": (0, 0, -3.0), "lc_premolar_L": (0, 0, 1.5),
               "lc_premolar_R": (0, 0, 1.5), "sd": (0, 0, -2.5), "lower_incisor_edge": (0, 0, 1.0),
               "id": (0, 0, -2.5)}  # fmt: skip


def render_view(skull: Mesh, frame: Frame, path: Path, *, title: str, direction, up, centre_local, half_height: float,
                points: dict[str, np.ndarray], guide_points: dict[str, np.ndarray] | None = None,
                extra_points: dict[str, np.ndarray] | None = None, clip_local: tuple | None = None,
                size=(1100, 1100), radius: float = 1.0) -> Path:  # fmt: skip
    """One labelled close-up (parallel projection) of the skull with landmark spheres, written as PNG."""
    import pyvista as pv

    from facerecon.render import offscreen_plotter, to_pyvista, write_png

    poly = to_pyvista(skull, normals=False)
    if clip_local is not None:
        lo, hi = np.asarray(clip_local[0], float), np.asarray(clip_local[1], float)
        keep = np.all((frame.local(skull.vertices) >= lo) & (frame.local(skull.vertices) <= hi), axis=1)
        poly = poly.extract_points(keep, adjacent_cells=False).extract_surface(algorithm="dataset_surface")
    plotter = offscreen_plotter((1, 1), size)
    try:
        plotter.set_background("#1d232b")
        plotter.add_mesh(poly, color=(0.95, 0.92, 0.82), smooth_shading=True, specular=0.2)
        d = unit(np.asarray(direction, float) @ frame.R)
        groups = ((points, "#e8342c", "#ffe14d"), (guide_points or {}, "#27c4f5", "#8ff0ff"),
                  (extra_points or {}, "#3ad16a", "#aaf5bf"))  # fmt: skip
        for group, colour, label_colour in groups:
            if not group:
                continue
            for p in group.values():
                plotter.add_mesh(pv.Sphere(radius=radius, center=p, theta_resolution=16, phi_resolution=16),
                                 color=colour)  # fmt: skip
            names = list(group)
            # Labels sit a little in front of the points (towards the camera) so that the surface does not hide them;
            # a few are nudged (frame mm) where two points share a frontal position.
            pos = np.array([group[k] + np.asarray(LABEL_NUDGE.get(k, (0, 0, 0)), float) @ frame.R for k in names])
            pos = pos + 2.0 * d
            plotter.add_point_labels(pos, names, font_size=15, point_size=1, text_color=label_colour,
                                     shape_color="#1d232b", shape_opacity=0.55, always_visible=True,
                                     show_points=False)  # fmt: skip
        plotter.add_text(title, font_size=11, color="white")
        centre = frame.world(np.asarray(centre_local, float))
        cam = plotter.camera
        cam.parallel_projection = True
        cam.focal_point = centre.tolist()
        cam.position = (centre + d * 500.0).tolist()
        cam.up = tuple(unit(np.asarray(up, float) @ frame.R))
        cam.parallel_scale = half_height
        plotter.reset_camera_clipping_range()
        image = plotter.screenshot(return_img=True)
    finally:
        plotter.close()
    write_png(image, Path(path))
    return Path(path)


# ---------------------------------------------------------------------------------------------------------------
# Manual corrections after looking at the renders (LPS mm, with the reason). Empty = every rule's result is kept.
# ---------------------------------------------------------------------------------------------------------------
OVERRIDES: dict[str, tuple[tuple[float, float, float], str]] = {}


# ---------------------------------------------------------------------------------------------------------------
# Pipeline
# ---------------------------------------------------------------------------------------------------------------
def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def place_all(scene: Scene, log=print, placer: type[Placer] | None = None) -> Placer:
    P = (placer or Placer)(scene, log)
    P.build_frame()
    for side in SIDES:
        o = P.orbits[side]
        P.put(f"sci_{side}", o["sci"],
              "supraorbital: in parasagittal sections 1 mm apart across the middle third of the orbit's width, the "
              "upper-margin crest = the extreme point towards anterior-inferior (45 deg: where the surface turns from "
              "facing forwards to facing down into the orbit); sci = the highest such crest")
        P.put(f"or_{side}", o["or"],
              "suborbital / orbitale: in parasagittal sections 1 mm apart across the middle third of the orbit's "
              "width, the lower-margin crest = the extreme point towards anterior-superior (45 deg: where the "
              "surface turns from facing forwards to facing up into the orbit); or = the lowest such crest (the middle "
              "of the crests within 0.5 mm of the lowest, where the margin is flat)")
        P.put(f"en_{side}", o["en"],
              "endocanthion (bony): in the horizontal section through the centre of the orbital opening, the medial "
              "margin crest = the extreme point towards anterior-lateral (45 deg) on the medial rim (anterior "
              "lacrimal crest / frontal process of the maxilla, dacryon region)",
              "the eye fissure's height is taken as the orbit's mid-height")
        P.put(f"ex_{side}", o["ex"],
              "exocanthion (bony): in the horizontal section through the centre of the orbital opening, the most "
              "anterior point of the lateral orbital rim (its crest; lateral orbital tubercle region)",
              "the eye fissure's height is taken as the orbit's mid-height")
    P.place_cranial_midline()
    P.place_lateral()
    P.build_mandible_frame()
    P.place_mandible_midline()
    P.place_gonion()
    P.place_frontal_eminences()
    P.place_dental()
    P.place_guides()
    return P


def finish(P: Placer) -> dict:
    """Apply overrides, snap everything to the skull mesh, and collect the outputs."""
    ids = skull_landmark_ids()
    missing = [k for k in ids if k not in P.points and k not in P.undefined]
    if missing:
        raise RuntimeError(f"no rule placed: {missing}")
    for k in P.undefined:
        P.points[k] = np.full(3, np.nan)
    computed = {k: P.points[k].copy() for k in ids}
    for name, (xyz, why) in OVERRIDES.items():
        P.points[name] = np.asarray(xyz, float)
        P.rules[name] = f"{P.rules[name]} -- MANUAL OVERRIDE: {why}"
    placed = [k for k in ids if k not in P.undefined]
    snapped, dist = closest_on_mesh(P.scene.skull, np.array([P.points[k] for k in placed]))
    final = {k: np.full(3, np.nan) for k in ids} | dict(zip(placed, snapped, strict=True))
    guide_snap = [k for k in ("nasal_aperture_L", "nasal_aperture_R", "nasal_spine_tip", "lower_incisor_edge")
                  if k in P.guides]  # fmt: skip
    g_snapped, g_dist = closest_on_mesh(P.scene.skull, np.array([P.guides[k] for k in guide_snap]).reshape(-1, 3))
    for k, q in zip(guide_snap, g_snapped, strict=True):
        P.guides[k] = q
    sup_names = list(P.supporting)
    s_snapped, s_dist = closest_on_mesh(P.scene.skull, np.array([P.supporting[k] for k in sup_names]).reshape(-1, 3))
    P.supporting = dict(zip(sup_names, s_snapped, strict=True))
    if "lower_incisor_edge" in P.guides:  # the teeth guides were placed
        P.guides["lower_cej"] = final["id"]
        P.guides["upper_cej"] = final["sd"]
    return {"ids": ids, "final": final, "computed": computed, "snap_mm": dict(zip(placed, dist, strict=True)),
            "guide_snap_mm": dict(zip(guide_snap, g_dist, strict=True)),
            "supporting_snap_mm": dict(zip(sup_names, s_dist, strict=True))}  # fmt: skip


def frame_dict(frame: Frame) -> dict:
    return {"origin_lps": np.round(frame.o, 4).tolist(), "x_axis_lps": np.round(frame.R[0], 6).tolist(),
            "y_axis_lps": np.round(frame.R[1], 6).tolist(), "z_axis_lps": np.round(frame.R[2], 6).tolist()}  # fmt: skip


def guide_values(points: dict[str, list[float]], axis: np.ndarray) -> dict[str, float]:
    """The derived mm values from the (rounded) guide points; `axis` is the transverse (x') axis."""
    p = {k: np.asarray(v, float) for k, v in points.items()}

    def width(a: str, b: str) -> float:
        return round(abs(float((p[a] - p[b]) @ axis)), 2)

    def dist(a: str, b: str) -> float:
        return round(float(np.linalg.norm(p[a] - p[b])), 2)

    return {
        "nasal_aperture_width": width("nasal_aperture_L", "nasal_aperture_R"),
        "nasal_spine_length": dist("nasal_spine_base", "nasal_spine_tip"),
        "intercanine_width": width("canine_lateral_L", "canine_lateral_R"),
        "canine_premolar_width": width("canine_premolar_L", "canine_premolar_R"),
        "upper_crown_height": dist("upper_cej", "upper_incisor_edge"),
        "lower_crown_height": dist("lower_cej", "lower_incisor_edge"),
    }


GUIDE_KEYS = ["nasal_aperture_L", "nasal_aperture_R", "nasal_spine_base", "nasal_spine_tip", "canine_premolar_L",
              "canine_premolar_R", "canine_lateral_L", "canine_lateral_R", "upper_cej", "lower_cej",
              "upper_incisor_edge", "lower_incisor_edge"]  # fmt: skip


def write_reference_markups(P: Placer, res: dict, path: Path, *, name: str, provenance: dict,
                            helpers: dict[str, tuple[np.ndarray, str]] | None = None) -> None:  # fmt: skip
    """The catalogue landmarks (description = rule and doubt; undefined where no rule could place them) and any
    helper points, as 3D Slicer markups, validated against the schema when ``../shared`` has it."""
    ids, final, helpers = res["ids"], res["final"], helpers or {}
    descriptions = [P.rules[k] + (f" [doubt: {P.doubts[k]}]" if k in P.doubts else "") for k in ids]
    lms = LandmarkSet([*ids, *helpers], np.array([*(final[k] for k in ids), *(p for p, _ in helpers.values())]),
                      ["undefined" if k in P.undefined else "defined" for k in ids] + ["defined"] * len(helpers),
                      descriptions + [why for _, why in helpers.values()])  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    write_markups(lms, path, name=name, provenance=provenance)
    schema_path = ROOT.parent / "shared" / "data" / "formats" / "markups-schema-v1.0.3.json"
    if schema_path.is_file():
        import jsonschema

        jsonschema.validate(json.loads(path.read_text()), json.loads(schema_path.read_text()))
        P.log(f"{path.relative_to(ROOT)}: valid against {schema_path.name}")


def write_outputs(P: Placer, res: dict, provenance: dict) -> tuple[dict, dict]:
    write_reference_markups(P, res, MARKUPS, name="vhf_skull_landmarks", provenance=provenance)
    F = P.frame
    pts = {k: [round(float(c), 3) for c in P.guides[k]] for k in GUIDE_KEYS}
    values = guide_values(pts, F.R[0])
    guides = {
        "frame": "LPS",
        "units": "mm",
        "points": pts,
        "values_mm": values,
        "definitions": {
            "nasal_aperture_width": "|(nasal_aperture_L - nasal_aperture_R) . transverse_axis| (frontal-view width)",
            "nasal_spine_length": "|nasal_spine_tip - nasal_spine_base|",
            "intercanine_width": "|(canine_lateral_L - canine_lateral_R) . transverse_axis|",
            "canine_premolar_width": "|(canine_premolar_L - canine_premolar_R) . transverse_axis|",
            "upper_crown_height": "|upper_cej - upper_incisor_edge|",
            "lower_crown_height": "|lower_cej - lower_incisor_edge|",
        },
        "transverse_axis_lps": np.round(F.R[0], 6).tolist(),
        "frankfort_frame": frame_dict(F),
        "supporting_points": {k: [round(float(c), 3) for c in v] for k, v in P.supporting.items()},
        "provenance": provenance,
        "notes": {**P.guide_notes,
                  "dentition": "upper jaw edentulous; lower jaw: canine to canine and the left first premolar present, "
                               "all molars and the right premolars missing; lower incisal edges worn; alveolar "
                               "recession around the lower front teeth",
                  "mouth": "the mouth is slightly open, but the mandibular plane lies at "
                           f"{P.extra['mandibular_plane_angle_to_FH_deg']} deg to FH (adult mean ~25), so the jaw is "
                           "not rotated far; its midline sits "
                           f"{abs(P.extra['mandible_offset_at_pog_mm']):.1f} mm to the patient's "
                           f"{'right' if P.extra['mandible_offset_at_pog_mm'] < 0 else 'left'} of the cranial midline "
                           "at the chin"},  # fmt: skip
    }
    atomic_write_bytes(GUIDES, [(json.dumps(guides, indent=2) + "\n").encode("utf-8")])
    return guides, values


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-render", action="store_true", help="skip the PNG renders")
    ap.add_argument("--bone-hu", type=float, help="bone level (HU) instead of extract's own; the committed "
                    "references record the level they were placed at")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    volume = load_volume(SAMPLE)
    scene, thresholds = Scene.build(volume, args.bone_hu)
    print(f"skull: {scene.skull.n_triangles:,} triangles at bone level {scene.level:.2f} HU")
    P = place_all(scene)
    res = finish(P)
    snap = res["snap_mm"]
    worst = max(snap, key=snap.get)
    print(f"snap to the skull mesh: max {snap[worst]:.3f} mm ({worst}), mean {np.mean(list(snap.values())):.3f} mm")
    n, d = P.plane["normal"], P.plane["d"]
    provenance = {
        "script": SCRIPT,
        "ct": "resources/samples/vhf/vhf_head_1mm.mha",
        "ct_sha256": sha256(SAMPLE),
        "bone_level_hu": round(scene.level, 3),
        "thresholds": thresholds,
        "skull_mesh": {"extract_surfaces": "defaults", "triangles": scene.skull.n_triangles},
        "midsagittal_plane": {"normal_lps": np.round(n, 6).tolist(), "d_mm": round(d, 4),
                              "definition": "n . p = d (LPS mm); mirror-ICP symmetry plane of the cranium",
                              "mean_residual_mm": round(P.plane["residual_mm"], 3)},
        "mandible_plane": {"normal_lps": np.round(P.mandible_plane["normal"], 6).tolist(),
                           "d_mm": round(P.mandible_plane["d"], 4)},
        "frankfort_frame": frame_dict(P.frame),
        "porion_lps": {k: np.round(v, 3).tolist() for k, v in P.porions.items()},
        "snap_max_mm": round(float(snap[worst]), 4),
        "overrides": {k: why for k, (_, why) in OVERRIDES.items()},
        "measurements": json.loads(json.dumps(P.extra, default=float)),
    }  # fmt: skip
    guides, values = write_outputs(P, res, provenance)
    print(f"wrote {MARKUPS.relative_to(ROOT)} and {GUIDES.relative_to(ROOT)}: {values}")
    if not args.no_render:
        for path in render_docs(P, res["final"], guides):
            print(f"wrote {path.relative_to(ROOT)}")
    write_docs_table(P, res, values)
    print(f"wrote {(DOCS / 'README.md').relative_to(ROOT)} in {time.perf_counter() - t0:.0f} s")
    return 0


VIEWS_DOC = {
    # name: (title, direction (frame), up (frame), centre (frame), half height, landmark set (None = all), guides,
    #        clip box in frame coordinates or None)
    "front": ("front (Frankfort frame, anterior view)", [0, -1, 0], [0, 0, 1], [0, -80, 5], 112, None, False, None),
    "left": ("left side (patient left)", [1, 0, 0], [0, 0, 1], [0, -35, 0], 105, "L", False, None),
    "right": ("right side (patient right)", [-1, 0, 0], [0, 0, 1], [0, -35, 0], 105, "R", False, None),
    "mandible_below": ("mandible from below and in front (cranial base and spine clipped)", [0, -0.45, -1],
                       [0, -1, 0.45], [0, -50, -70], 62, "mandible", False, ([-90, -120, -120], [90, -9, -38])),
    "orbits": ("orbits close-up (anterior view)", [0, -1, 0], [0, 0, 1], [0, -80, 12], 52, "orbit", False, None),
    "mouth": ("mouth and teeth with the hint guides (blue; green = measured lower canines)", [0, -1, 0], [0, 0, 1],
              [0, -85, -33], 40, "mouth", True, None),
    "mouth_oblique": ("nose and mouth from front-left: nasal spine, A point, lower teeth", [0.75, -1, 0.1],
                      [0, 0, 1], [0, -85, -33], 40, "mouth", True, None),
}  # fmt: skip

_SIDE_SETS = {
    "L": ["tr", "g", "n", "na", "a", "sd", "id", "b", "pog", "me", "fe_L", "sci_L", "or_L", "en_L", "ex_L", "im_L",
          "lo_L", "zy_L", "sg_L", "go_L", "spm2_L", "ol_L", "sbm2_L", "mp_L"],
    "mandible": ["id", "b", "pog", "me", "go_L", "go_R", "sbm2_L", "sbm2_R", "ol_L", "ol_R"],
    "orbit": ["g", "n", "na", "sci_L", "sci_R", "or_L", "or_R", "en_L", "en_R", "ex_L", "ex_R", "lo_L", "lo_R",
              "im_L", "im_R"],
    "mouth": ["a", "sd", "id", "b", "im_L", "im_R"],
}  # fmt: skip
_SIDE_SETS["R"] = [k.replace("_L", "_R") for k in _SIDE_SETS["L"]]


def render_docs(P: Placer, final: dict[str, np.ndarray], guides: dict | None, *, docs: Path = DOCS,
                prefix: str = "vhf", label: str = "VHF") -> list[Path]:  # fmt: skip
    docs.mkdir(parents=True, exist_ok=True)
    out = []
    front_hidden = {"sg_L", "sg_R", "mp_L", "mp_R", "go_L", "go_R", "ol_L", "ol_R", "zy_L", "zy_R", "spm2_L", "spm2_R"}
    for name, (title, direction, up, centre, half, which, with_guides, clip) in VIEWS_DOC.items():
        names = [k for k in final if k not in front_hidden] if which is None else _SIDE_SETS[which]
        gpts = extra = None
        if with_guides and guides is None:
            continue
        if with_guides:
            gpts = {k: np.asarray(v) for k, v in guides["points"].items()}
            extra = {k.replace("lower_canine_", "lc_"): np.asarray(v) for k, v in guides["supporting_points"].items()
                     if k.startswith("lower_canine")}  # fmt: skip
        size = (1100, 1300) if name == "front" else (1200, 1100) if name in ("left", "right") else (1100, 1100)
        placed = {k: final[k] for k in names if np.isfinite(final[k]).all()}
        out.append(render_view(P.scene.skull, P.frame, docs / f"{prefix}_landmarks_{name}.png",
                               title=f"{label} skull landmarks: {title}", direction=direction, up=up,
                               centre_local=centre, half_height=half, points=placed, guide_points=gpts,
                               extra_points=extra, clip_local=clip, size=size,
                               radius=1.6 if half > 60 else 0.9))  # fmt: skip
    return out


def table_rows(P: Placer, res: dict) -> list[str]:
    """The landmark table's rows: id, LPS position, the rule used and its doubt."""
    rows = []
    for k in res["ids"]:
        p = res["final"][k]
        rule = P.rules[k].replace("|", "/")
        doubt = P.doubts.get(k, "").replace("|", "/")
        rows.append(f"| `{k}` | {p[0]:.2f} | {p[1]:.2f} | {p[2]:.2f} | {rule} | {doubt} |")
    return rows


def write_docs_table(P: Placer, res: dict, values: dict) -> None:
    F = P.frame
    n, d = P.plane["normal"], P.plane["d"]
    lines = [
        "# Bundled sample: skull landmarks of the Visible Human Female head",
        "",
        "Generated by `python scripts/place_vhf_landmarks.py` (do not edit by hand): the 38 skull landmarks of",
        "Kähler, Haber & Seidel 2003 (Table 1; `resources/landmarks/catalogue.csv`) placed by explicit geometric rules",
        "on the skull that `extract_surfaces` gives at its default bone level, written to",
        "`resources/samples/vhf/skull_landmarks.mrk.json` (3D Slicer markups, LPS mm) together with the hint guides",
        "of the paper's section 4.3 in `resources/samples/vhf/guides.json`.",
        "",
        f"- Bone level {P.scene.level:.1f} HU; skull mesh {P.scene.skull.n_triangles:,} triangles.",
        f"- Midsagittal plane (mirror-ICP of the cranium above the palate): n = ({n[0]:.5f}, {n[1]:.5f}, {n[2]:.5f}),"
        f" n·p = {d:.3f} mm (LPS); mean mirror residual {P.plane['residual_mm']:.2f} mm.",
        f"- Frankfort frame: x' = n, z' ⟂ FH (both porions, mean orbitale) = ({F.R[2][0]:.5f}, {F.R[2][1]:.5f}, "
        f"{F.R[2][2]:.5f}); 'anterior', 'lowest', 'most lateral' below refer to it.",
        f"- The mandible has its own symmetry plane (n = {np.round(P.mandible_plane['normal'], 4).tolist()}); its "
        f"midline is {abs(P.extra['mandible_offset_at_pog_mm']):.1f} mm right of the cranial midline at the chin; "
        "id, b, pog, me lie on it.",
        f"- Mandibular plane at {P.extra['mandibular_plane_angle_to_FH_deg']} deg to FH: the slightly open jaw is "
        "not rotated far, so it is judged in the Frankfort orientation.",
        "- Dentition: **the maxilla is edentulous**; in the mandible only canine to canine and the left first premolar",
        "  remain (no molars). Landmarks that need missing teeth (sd, spm2, sbm2, ol) and the upper-teeth guides are",
        "  estimates, flagged below and in the files.",
        f"- Every point is snapped to the skull mesh (closest point); largest snap "
        f"{max(res['snap_mm'].values()):.2f} mm.",
        "",
        "| id | L (mm) | P (mm) | S (mm) | rule | doubt |",
        "|---|---:|---:|---:|---|---|",
    ]
    lines += table_rows(P, res)
    lines += ["", "## Hint guides (`guides.json`)", "", "| value | mm |", "|---|---:|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in values.items()]
    lines += ["", "Notes:", ""]
    lines += [f"- **{k}**: {v}" for k, v in P.guide_notes.items()]
    lines += ["", "## Renders", ""]
    for name, (title, *_rest) in VIEWS_DOC.items():
        lines.append(f"- `vhf_landmarks_{name}.png`: {title}")
    lines.append("")
    atomic_write_bytes(DOCS / "README.md", ["\n".join(lines).encode("utf-8")])


if __name__ == "__main__":
    sys.exit(main())
