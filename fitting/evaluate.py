"""Comparing a reconstruction with the true skin of the same CT: exact signed distances both ways, the face
region and its sub-regions from the skull landmarks, and the true tissue depth at each landmark.

Sign convention everywhere: **positive = the reconstruction lies outside the true skin** (too thick); for the
truth → reconstruction direction the sign is expressed the same way (a true-skin point inside the reconstruction
counts positive), so both directions read alike.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from facerecon.volume.errors import FaceReconError
from facerecon.volume.mesh import Mesh

from .frame import HeadFrame, head_frame
from .geometry import ClosestPoint, RayCaster
from .landmarks import LandmarkSet

#: Colour ramp of the error map (mm): blue = too thin, white = right, red = too thick; clipped at ±limit.
COLOUR_LIMIT_MM = 10.0

REGIONS = ("forehead", "orbits", "nose", "cheeks", "mouth", "chin", "jaw")
SIGN_NOTE = "positive = reconstruction outside the true skin (too thick), negative = inside (too thin)"


class EvaluationError(FaceReconError, ValueError):
    """The comparison cannot be made (e.g. the landmarks that bound the face region are undefined)."""


def _mean(landmarks: LandmarkSet, frame: HeadFrame, names: list[str], axis: int) -> float | None:
    vals = [frame.coords(landmarks[n][None])[0, axis] for n in names if n in landmarks]
    return float(np.mean(vals)) if vals else None


@dataclass(frozen=True)
class FaceBounds:
    """Face region boundaries in head coordinates (mm about nasion): left, anterior, superior."""

    top: float  # superior limit (supraglabella height)
    bottom: float  # inferior limit (10 mm below menton)
    back: float  # anterior limit of the ears (5 mm in front of the supraglenoid points)
    brow: float  # supraorbital height
    orbit_floor: float  # suborbital height
    nose_bottom: float  # mid-philtrum height
    lip_bottom: float  # chin-lip fold height
    nose_half_width: float
    mouth_half_width: float
    chin_half_width: float
    occlusal: float  # occlusal line height

    estimated: tuple[str, ...] = ()  # bounds taken from neighbouring landmarks (their own are undefined)

    @classmethod
    def from_landmarks(cls, lm: LandmarkSet, frame: HeadFrame) -> FaceBounds:
        """The bounds from the landmarks that define them; where those are undefined (a field of view that cuts
        the vault, an open mouth with a bite block), from neighbouring landmarks by typical adult proportions
        (named in `estimated`). Only when a whole part of the face is missing is it an error."""
        estimated: list[str] = []

        def need(what: str, axis: int, own: list[str], *fallbacks: tuple[list[str], float, str]) -> float:
            v = _mean(lm, frame, own, axis)
            if v is not None:
                return v
            for names, offset, how in fallbacks:
                v = _mean(lm, frame, names, axis)
                if v is not None:
                    estimated.append(f"{what}: {how}")
                    return v + offset
            raise EvaluationError(f"the face region needs {what} ({' or '.join(own)}), which the skull landmarks "
                                  "leave undefined, as they do its neighbours (is that part of the skull missing "
                                  "from the scan?); the reconstruction cannot be compared with the true skin")

        half = lambda a, b: abs(frame.coords(lm[a][None])[0, 0] - frame.coords(lm[b][None])[0, 0]) / 2  # noqa: E731
        en = half("en_L", "en_R") if "en_L" in lm and "en_R" in lm else 10.0
        go = half("go_L", "go_R") if "go_L" in lm and "go_R" in lm else 45.0
        # Offsets: typical adult heights in the head frame (nasion at 0): supraglabella ~18 mm above glabella,
        # mid-philtrum ~10 mm above prosthion and ~25 mm below orbitale, the chin-lip fold ~12 mm above pogonion,
        # menton ~10 mm below it.
        bounds = cls(
            top=need("supraglabella", 2, ["tr"], (["g"], 18.0, "glabella + 18 mm"),
                     (["sci_L", "sci_R"], 25.0, "supraorbital points + 25 mm")),
            bottom=need("menton", 2, ["me"], (["pog"], -10.0, "pogonion - 10 mm")) - 10.0,
            back=need("the supraglenoid points", 1, ["sg_L", "sg_R"], (["zy_L", "zy_R"], 15.0, "zygions + 15 mm"))
            + 5.0,
            brow=need("the supraorbital points", 2, ["sci_L", "sci_R", "g"]),
            orbit_floor=need("the suborbital points", 2, ["or_L", "or_R"]),
            nose_bottom=need("mid-philtrum", 2, ["a"], (["sd"], 10.0, "prosthion + 10 mm"),
                             (["or_L", "or_R"], -25.0, "orbitale - 25 mm")),
            lip_bottom=need("the chin-lip fold", 2, ["b", "id"], (["pog"], 12.0, "pogonion + 12 mm")),
            nose_half_width=en + 8.0,
            mouth_half_width=0.5 * go,
            chin_half_width=0.4 * go,
            occlusal=need("the occlusal line", 2, ["ol_L", "ol_R", "id"], (["sd"], -5.0, "prosthion - 5 mm")),
        )
        return dataclasses.replace(bounds, estimated=tuple(estimated))

    def regions(self, coords: np.ndarray) -> np.ndarray:
        """Region index (into REGIONS) per (N, 3) head coordinate; -1 outside the face."""
        x, y, z = np.abs(coords[:, 0]), coords[:, 1], coords[:, 2]
        out = np.full(len(coords), -1, np.int8)
        inside = (z <= self.top) & (z >= self.bottom) & (y >= self.back)
        r = {name: i for i, name in enumerate(REGIONS)}
        forehead = inside & (z > self.brow)
        orbits = inside & (z <= self.brow) & (z > self.orbit_floor) & (x > self.nose_half_width * 0.6)
        nose = inside & (z <= self.brow) & (z > self.nose_bottom) & (x <= self.nose_half_width) & ~orbits
        mouth = inside & (z <= self.nose_bottom) & (z > self.lip_bottom) & (x <= self.mouth_half_width)
        chin = inside & (z <= self.lip_bottom) & (x <= self.chin_half_width)
        jaw = inside & (z <= self.occlusal) & ~mouth & ~chin
        cheeks = inside & ~(forehead | orbits | nose | mouth | chin | jaw)
        for name, mask in (("forehead", forehead), ("orbits", orbits), ("nose", nose), ("mouth", mouth),
                           ("chin", chin), ("jaw", jaw), ("cheeks", cheeks)):  # fmt: skip
            out[mask & (out < 0)] = r[name]
        return out


def cavity_mask(mesh: Mesh, *, reach_mm: float = 25.0) -> np.ndarray:
    """Vertices inside the nostrils, the mouth or other folds: a ray along the outward normal meets the surface
    again within `reach_mm` (an open face surface looks out at nothing)."""
    caster = RayCaster(mesh)
    n = mesh.vertex_normals()
    hits = caster.first_hit(mesh.vertices + 0.3 * n, n)
    return hits.hit & (hits.distance < reach_mm)


#: The literature's headline tolerance: % of the face within this distance of the true skin.
WITHIN_MM = 2.5


def summary(signed: np.ndarray, weights: np.ndarray | None = None, *, decimals: bool | None = True) -> dict[str, Any]:
    """The literature's figures for signed distances (mm); area-weighted when `weights` (mm²) are given.

    The one definition of every accuracy figure facerecon reports (% within 2.5 and 5 mm, mean, RMS, percentiles,
    Hausdorff). Rounded for records (distances to 0.001 mm, percentages to 0.01 %) unless `decimals` is None.
    """
    if signed.size == 0:
        return {"n": 0}
    w = np.ones_like(signed) if weights is None else weights
    a = np.abs(signed)
    order = np.argsort(a)
    cw = np.cumsum(w[order]) / w.sum()
    r = (lambda x, k: round(x, k)) if decimals else (lambda x, k: x)

    def pct(q: float) -> float:
        return float(a[order][min(np.searchsorted(cw, q / 100.0), len(a) - 1)])

    return {
        "n": int(signed.size),
        "area_mm2": r(float(w.sum()), 1) if weights is not None else None,
        "mean_abs_mm": r(float(np.average(a, weights=w)), 3),
        "mean_signed_mm": r(float(np.average(signed, weights=w)), 3),
        "rms_mm": r(float(np.sqrt(np.average(signed**2, weights=w))), 3),
        "median_abs_mm": r(pct(50), 3),
        "p90_abs_mm": r(pct(90), 3),
        "p95_abs_mm": r(pct(95), 3),
        "hausdorff_mm": r(float(a.max()), 3),
        "within_2_5mm_pct": r(float(100 * w[a <= WITHIN_MM].sum() / w.sum()), 2),
        "within_5mm_pct": r(float(100 * w[a <= 5.0].sum() / w.sum()), 2),
    }


@dataclass
class Evaluation:
    recon_signed: np.ndarray  # (V,) reconstruction -> truth, NaN outside the face
    recon_region: np.ndarray  # (V,) index into REGIONS, -1 outside the face
    truth_signed: np.ndarray  # (T,) truth -> reconstruction (same sign convention), NaN outside the face
    truth_region: np.ndarray
    metrics: dict[str, Any]


def evaluate(recon: Mesh, truth: Mesh, skull_landmarks: LandmarkSet) -> Evaluation:
    """Exact signed distances in both directions over the face region derived from `skull_landmarks`."""
    frame = head_frame(skull_landmarks)
    bounds = FaceBounds.from_landmarks(skull_landmarks, frame)
    r_region = bounds.regions(frame.coords(recon.vertices))
    t_region = bounds.regions(frame.coords(truth.vertices))
    t_region[cavity_mask(truth) & (t_region >= 0)] = -1
    r_region[cavity_mask(recon) & (r_region >= 0)] = -1
    r_mask, t_mask = r_region >= 0, t_region >= 0
    if not t_mask.any() or not r_mask.any():
        which = "true skin" if not t_mask.any() else "reconstruction"
        raise EvaluationError(f"the {which} has no point in the face region the skull landmarks bound: is the true "
                              "skin from the same person's CT, in the same frame?")  # fmt: skip
    recon_signed = np.full(len(recon.vertices), np.nan)
    truth_signed = np.full(len(truth.vertices), np.nan)
    recon_signed[r_mask] = ClosestPoint(truth).signed(recon.vertices[r_mask])[0]
    # A true-skin point outside the reconstruction means the reconstruction is too thin there: flip the sign.
    truth_signed[t_mask] = -ClosestPoint(recon).signed(truth.vertices[t_mask])[0]
    ra, ta = recon.vertex_areas(), truth.vertex_areas()
    both = np.concatenate([recon_signed[r_mask], truth_signed[t_mask]])
    both_w = np.concatenate([ra[r_mask], ta[t_mask]])
    metrics: dict[str, Any] = {
        **summary(recon_signed[r_mask], ra[r_mask]),
        "direction": "reconstruction -> true skin: every face vertex of the reconstruction to its exact closest point "
        "on the true skin; the figures are area-weighted",
        "sign": SIGN_NOTE,
        "truth_to_reconstruction": summary(truth_signed[t_mask], ta[t_mask]),
        "symmetric": summary(both, both_w),
        "regions": {name: summary(recon_signed[r_region == i], ra[r_region == i]) for i, name in enumerate(REGIONS)},
        "face_region": {"definition": "from the skull landmarks in the head frame: supraglabella height down to 10 mm "
                        "below menton, in front of the ears (5 mm ahead of the supraglenoid points); nostrils, mouth "
                        "and folds excluded (a ray along the normal meets the skin again within 25 mm)",
                        "bounds_mm": {k: v for k, v in bounds.__dict__.items() if k != "estimated"},
                        "estimated": list(bounds.estimated)},  # fmt: skip
    }
    return Evaluation(recon_signed, r_region, truth_signed, t_region, metrics)


#: A skin hit farther than this along a depth direction is not this landmark's skin (the ray left the face).
MAX_DEPTH_MM = 80.0


def depths_along(skin: Mesh) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A function giving, for skull points (N, 3) and their depth directions (N, 3), the distance to the first
    hit on `skin` (mm; NaN where none within MAX_DEPTH_MM), as :func:`measured_depths` measures the landmarks'."""
    caster = RayCaster(skin)

    def along(points: np.ndarray, directions: np.ndarray) -> np.ndarray:
        hits = caster.first_hit(points, directions)
        return np.where(hits.hit & (hits.distance < MAX_DEPTH_MM), hits.distance, np.nan)

    return along


def measured_depths(skull_landmarks: LandmarkSet, normals: dict[str, Any], skin: Mesh) -> dict[str, float | None]:
    """Per landmark with a direction: the distance from its skull point along that direction to the first hit on
    `skin` (mm), None where the ray meets no skin within MAX_DEPTH_MM."""
    names = [n for n in skull_landmarks.names if n in normals and n in skull_landmarks]
    if not names:
        return {}
    s = np.array([skull_landmarks[n] for n in names])
    d = np.array([normals[n] for n in names], float)
    hits = RayCaster(skin).first_hit(s, d)
    return {n: float(hits.distance[k]) if hits.hit[k] and hits.distance[k] < MAX_DEPTH_MM else None
            for k, n in enumerate(names)}  # fmt: skip


def true_depths(skull_landmarks: LandmarkSet, normals: dict[str, list[float]], table_depths: dict[str, float],
                truth: Mesh) -> list[dict[str, Any]]:  # fmt: skip
    """Per landmark: the tissue depth measured on the CT along the same vector (skull point along its depth
    direction to the first true-skin hit) beside the table's value."""
    rows = []
    for n, measured in measured_depths(skull_landmarks, normals, truth).items():
        table = table_depths.get(n)
        diff = None if measured is None or table is None else round(table - measured, 2)
        rows.append({"id": n, "table_mm": table, "measured_mm": None if measured is None else round(measured, 2),
                     "table_minus_measured_mm": diff})  # fmt: skip
    return rows


def error_colours(signed: np.ndarray, limit: float = COLOUR_LIMIT_MM) -> np.ndarray:
    """(N, 3) uint8 diverging colours for signed distances; grey where the value is NaN (outside the face)."""
    t = np.clip(np.nan_to_num(signed, nan=0.0) / limit, -1.0, 1.0)
    blue, white, red = np.array([33, 102, 172]), np.array([247, 247, 247]), np.array([178, 24, 43])
    out = np.where(t[:, None] < 0, white + (blue - white) * (-t[:, None]), white + (red - white) * t[:, None])
    out[np.isnan(signed)] = (150, 150, 150)
    return np.rint(out).astype(np.uint8)
