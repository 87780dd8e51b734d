"""Automatic extra landmark pairs on the cranium and mandible (Kähler et al. 2003 §4.2).

Skull points are laid on arcs between existing skull landmarks (``resources/landmarks/extra_arcs.csv``), projected
onto the skull by ray casting, and given a depth interpolated between the arc's end landmarks. Their skin partners
on the template are found by casting the depth ray against the currently warped template skin and taking the same
barycentric point on the unwarped template.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass

import numpy as np

from facerecon.resources import resource_path
from facerecon.volume.mesh import Mesh

from .frame import HeadFrame
from .geometry import RayCaster


@dataclass(frozen=True)
class Arc:
    name: str
    part: str
    start: str
    via: str
    end: str
    points: int


def load_arcs() -> list[Arc]:
    path = resource_path("landmarks", "extra_arcs.csv")
    rows = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln and not ln.startswith("#")]
    return [Arc(r["name"], r["part"], r["start"], r["via"], r["end"], int(r["points"])) for r in csv.DictReader(rows)]


def _slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    omega = np.arccos(np.clip(a @ b, -1.0, 1.0))
    if omega < 1e-9:
        return a
    v = (np.sin((1 - t) * omega) * a + np.sin(t * omega) * b) / np.sin(omega)
    return v / np.linalg.norm(v)


def _path(a: np.ndarray, b: np.ndarray, via: np.ndarray | None, ts: np.ndarray) -> np.ndarray:
    """Unit directions along a -> (via) -> b, at parameters `ts` in (0, 1), piecewise by angle."""
    if via is None:
        return np.array([_slerp(a, b, t) for t in ts])
    a, b, via = a / np.linalg.norm(a), b / np.linalg.norm(b), via / np.linalg.norm(via)
    l1 = np.arccos(np.clip(a @ via, -1, 1))
    l2 = np.arccos(np.clip(via @ b, -1, 1))
    out = []
    for t in ts:
        s = t * (l1 + l2)
        out.append(_slerp(a, via, s / l1) if s <= l1 else _slerp(via, b, (s - l1) / l2))
    return np.array(out)


@dataclass
class ExtraSkullPoints:
    names: list[str]
    points_lps: np.ndarray  # (M, 3) on the skull
    depth_mm: np.ndarray  # (M,)
    arcs: list[str]
    ray_origins: np.ndarray  # every ray cast onto the skull (K, 3), hits and misses, for benchmarking
    ray_directions: np.ndarray


def extra_skull_points(skull_caster: RayCaster, skull_points: dict[str, np.ndarray], depths: dict[str, float],
                       frame: HeadFrame, skull: Mesh) -> tuple[ExtraSkullPoints, list[str]]:  # fmt: skip
    """Lay the arcs whose end landmarks are present; return the points and notes on arcs skipped."""
    notes: list[str] = []
    named = dict(skull_points)
    named_depth = dict(depths)
    if "mp_L" in named and "mp_R" in named:  # a virtual end for the sagittal arc: behind, between the mastoids
        named_depth["occiput"] = 0.5 * (depths["mp_L"] + depths["mp_R"])
    centres = {}
    sup = frame.coords(skull.vertices)[:, 2]
    sg = [frame.coords(named[n][None])[0, 2] for n in ("sg_L", "sg_R") if n in named]
    vault = skull.vertices[sup > (np.mean(sg) if sg else np.percentile(sup, 60))]
    centres["cranium"] = vault.mean(0) if len(vault) else skull.vertices.mean(0)
    jaw = [named[n] for n in ("go_L", "go_R", "pog", "me") if n in named]
    if len(jaw) == 4:
        centres["mandible"] = np.mean(jaw, axis=0)
    radius = float(np.ptp(skull.vertices, axis=0).max()) * 1.5
    names, pts, dep, arcs, ray_o, ray_d = [], [], [], [], [], []
    for arc in load_arcs():
        centre = centres.get(arc.part)
        ends = [arc.start, arc.end]
        if arc.end == "occiput" and "mp_L" in named and "mp_R" in named:
            mid = 0.5 * (named["mp_L"] + named["mp_R"]) - frame.anterior * 40.0
            named["occiput"] = mid
        if centre is None or any(e not in named for e in ends) or any(e not in named_depth for e in ends):
            notes.append(f"arc {arc.name}: skipped (needs {arc.part} centre and {arc.start}, {arc.end})")
            continue
        a, b = named[arc.start] - centre, named[arc.end] - centre
        via = frame.direction(arc.via) if arc.via else None
        ts = np.arange(1, arc.points + 1) / (arc.points + 1)
        dirs = _path(a, b, via, ts)
        hits = skull_caster.first_hit(centre + dirs * radius, -dirs)
        ray_o.append(centre + dirs * radius)
        ray_d.append(-dirs)
        for k, (t, ok) in enumerate(zip(ts, hits.hit, strict=True)):
            if not ok:
                notes.append(f"arc {arc.name} point {k + 1}: ray missed the skull")
                continue
            names.append(f"x_{arc.name}_{k + 1}")
            pts.append(centre + dirs[k] * radius - dirs[k] * hits.distance[k])
            dep.append((1 - t) * named_depth[arc.start] + t * named_depth[arc.end])
            arcs.append(arc.name)
    rays = (np.vstack(ray_o) if ray_o else np.zeros((0, 3)), np.vstack(ray_d) if ray_d else np.zeros((0, 3)))
    return ExtraSkullPoints(names, np.array(pts).reshape(-1, 3), np.array(dep), arcs, *rays), notes


def skin_partners(warped_skin: Mesh, template_skin: Mesh, skull_points: np.ndarray, normals: np.ndarray,
                  targets: np.ndarray, *, behind_mm: float = 20.0,
                  max_correction_mm: float = 15.0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Template skin points whose warped positions lie on each depth ray (skull point along its normal).

    The ray starts `behind_mm` inside the bone so a skin that currently cuts into the skull is still found. A hit
    counts only where the ray leaves the skin outwards (the skin's normal along the ray: not the inside of a lip or
    the mouth) and the warp needs to move it by at most `max_correction_mm` to reach its target; anything else
    would fold the skin. Returns (M, 3) template points (NaN where unusable) and the mask of usable ones.
    """
    caster = RayCaster(warped_skin)
    hits = caster.first_hit(skull_points - behind_mm * normals, normals)
    ok = hits.hit.copy()
    face_normals = warped_skin.face_normals()[np.maximum(hits.triangle, 0)]
    ok &= np.einsum("ij,ij->i", face_normals, normals) > 0.3
    ok &= np.linalg.norm(hits.points(warped_skin) - targets, axis=1) <= max_correction_mm
    points = hits.points(template_skin)
    points[~ok] = np.nan
    return points, ok


def partner_rays(skull_points: np.ndarray, normals: np.ndarray, *, behind_mm: float = 20.0):
    """The rays :func:`skin_partners` casts (origins, directions), for benchmarks."""
    return skull_points - behind_mm * normals, normals
