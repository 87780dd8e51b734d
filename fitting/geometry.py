"""Mesh queries used by the fitting: ray casting (Embree), exact closest points (float64 BVH), smoothed normals.

All inputs and outputs are in LPS mm. Embree works in float32, so meshes are shifted to their own centroid first
(CT coordinates reach ~2000 mm, where float32 keeps only ~1e-4 mm).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from facerecon.volume.mesh import Mesh

# Points per block of a closest-point query; blocks are spread over the cores (small enough to balance 2-8 cores on
# the 100 000 skin vertices, large enough that thread hand-offs cost nothing).
_BLOCK = 4096


@dataclass
class Hits:
    """First ray hits: distance along the (unit) direction, triangle id and barycentric (u, v); misses: inf, -1."""

    distance: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0

    def points(self, mesh: Mesh) -> np.ndarray:
        """(N, 3) hit positions on `mesh` (any mesh with the same triangles, e.g. the unwarped template)."""
        tri = mesh.vertices[mesh.faces[np.maximum(self.triangle, 0)]]
        u, v = self.barycentric[:, 0:1], self.barycentric[:, 1:2]
        pts = (1.0 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]
        pts[~self.hit] = np.nan
        return pts


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


class RayCaster:
    """First-hit ray queries against a triangle mesh through Embree (embreex)."""

    def __init__(self, mesh: Mesh):
        from embreex import mesh_construction, rtcore_scene

        self.mesh = mesh
        self.shift = mesh.vertices.mean(0) if len(mesh.vertices) else np.zeros(3)
        self._scene = rtcore_scene.EmbreeScene()
        vertices = (mesh.vertices - self.shift).astype(np.float32)
        self._geometry = mesh_construction.TriangleMesh(self._scene, vertices, mesh.faces.astype(np.int32))

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Nearest intersection along each ray (origins (N, 3), directions (N, 3), not necessarily unit)."""
        origins = np.atleast_2d(np.asarray(origins, float))
        d = _unit(np.atleast_2d(directions))
        res = self._scene.run((origins - self.shift).astype(np.float32), d.astype(np.float32), output=1)
        tri = res["primID"].astype(np.int64)
        hit = (res["geomID"] >= 0) & (tri >= 0)
        tri[~hit] = -1
        dist = np.where(hit, res["tfar"].astype(float), np.inf)
        bary = np.stack([res["u"], res["v"]], axis=1).astype(float)
        return Hits(dist, tri, bary)


def ray_triangles(origin: np.ndarray, direction: np.ndarray, v0: np.ndarray, e1: np.ndarray, e2: np.ndarray, *,
                  eps: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One ray (unit `direction`) against triangles v0 + u e1 + v e2 (Möller–Trumbore, vectorised).

    Returns (t, u, v, hit) per triangle; `eps` widens the triangles and the t > 0 test by that much (0: exact).
    """
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    w = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= -eps) & (w >= -eps) & (u + w <= 1 + eps) & (t > eps)
    return t, u, w, hit


def brute_force_first_hit(mesh: Mesh, origins: np.ndarray, directions: np.ndarray) -> Hits:
    """Reference ray caster: every ray against every triangle (Möller–Trumbore, vectorised per ray)."""
    v = mesh.vertices[mesh.faces]
    v0, e1, e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    origins = np.atleast_2d(np.asarray(origins, float))
    dirs = _unit(np.atleast_2d(directions))
    dist = np.full(len(origins), np.inf)
    tri = np.full(len(origins), -1, np.int64)
    bary = np.zeros((len(origins), 2))
    for k, (o, d) in enumerate(zip(origins, dirs, strict=True)):
        t, u, w, good = ray_triangles(o, d, v0, e1, e2)
        if np.any(good):
            i = np.flatnonzero(good)[np.argmin(t[good])]
            dist[k], tri[k], bary[k] = t[i], i, (u[i], w[i])
    return Hits(dist, tri, bary)


def _in_blocks(n: int, work) -> None:
    """`work(begin, end)` over fixed blocks of `n` items, on all cores (the compiled kernels release the GIL)."""
    starts = range(0, n, _BLOCK)
    if len(starts) > 1:
        with ThreadPoolExecutor(max_workers=min(len(starts), os.cpu_count() or 1)) as pool:
            list(pool.map(lambda begin: work(begin, min(begin + _BLOCK, n)), starts))
    elif n:
        work(0, n)


class ClosestPoint:
    """Exact closest points on a triangle mesh, with a robust inside/outside sign.

    A bounding-volume hierarchy over the triangles (:mod:`facerecon.fitting._bvh`, compiled, float64) gives each
    point its closest triangle and the closest point on it, so a distance is the exact point-to-triangle distance up
    to float64 rounding. The points are queried in fixed blocks on all cores; the block layout does not depend on the
    number of cores, so results are the same on every machine.
    """

    def __init__(self, mesh: Mesh):
        from facerecon.fitting import _bvh

        if mesh.n_triangles == 0:
            raise ValueError("closest points need a mesh with at least one triangle")
        if not np.isfinite(mesh.vertices).all():
            raise ValueError("closest points need finite mesh vertices; got NaN or infinite coordinates")
        self.mesh = mesh
        self._bvh = _bvh
        self._vertices = np.ascontiguousarray(mesh.vertices, np.float64)
        self._faces = np.ascontiguousarray(mesh.faces, np.int64)
        self._vertex_faces = None  # what the signs need; made at the first signed() call
        (self._box, self._child, self._first, self._count, self._depth, self._order, self._corner, self._edge1,
         self._edge2) = _bvh.build(self._vertices, self._faces)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distances (N,), closest points (N, 3) and triangle ids (N,) for (N, 3) `points` (mm)."""
        return self._query(points)[:3]

    def _query(self, points: np.ndarray) -> tuple[np.ndarray, ...]:
        points = np.ascontiguousarray(np.atleast_2d(np.asarray(points, np.float64)))
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("points must be finite; got NaN or infinite coordinates")
        n = len(points)
        tree = (self._box, self._child, self._first, self._count, self._depth, self._corner, self._edge1, self._edge2)
        slot, feature, dist = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n)
        closest, along = np.empty((n, 3)), np.empty(n)

        _in_blocks(n, lambda begin, end: self._bvh.closest(points, begin, end, *tree, slot, feature, dist, closest,
                                                            along))  # fmt: skip
        return dist, closest, self._order[slot], feature, along, points

    def signed(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distances (positive outside, along the outward normals), closest points and triangles.

        Inside a face the face's normal decides. On an edge or at a corner, where the triangles around it disagree,
        the angle-weighted pseudo-normal does (the edge's faces' unit normals summed; a corner's weighted by their
        angles there), which classifies every point of a closed, outward-oriented mesh correctly (Baerentzen &
        Aanaes 2005).
        """
        dist, closest, tri, feature, along, points = self._query(points)
        if self._vertex_faces is None:  # once per mesh: a few ms for the 200 000-triangle skin
            self._vertex_faces = self._bvh.vertex_faces(self._faces, len(self._vertices))
        sign = np.empty(len(dist))
        mesh = (self._vertices, self._faces, *self._vertex_faces)
        _in_blocks(len(dist), lambda begin, end: self._bvh.feature_signs(
            points[begin:end], closest[begin:end], tri[begin:end], feature[begin:end], along[begin:end], *mesh,
            sign[begin:end]))  # fmt: skip
        return sign * dist, closest, tri


def smoothed_normals(mesh: Mesh, points: np.ndarray, *, radius_mm: float, tree: cKDTree | None = None,
                     face_normals: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Unit normals at `points`: area-weighted mean of the face normals within `radius_mm` of each point.

    Single-triangle normals on scanned skulls are unreliable (Kähler et al. 2003 §7); averaging over a few mm follows
    the bone's shape instead of its noise.
    """
    tri = mesh.vertices[mesh.faces]
    if tree is None:
        tree = cKDTree(tri.mean(1))
    area_normals = face_normals if face_normals is not None else mesh.face_normals(unit=False)
    out = np.zeros((len(points), 3))
    for i, ids in enumerate(tree.query_ball_point(np.atleast_2d(points), radius_mm)):
        if not ids:
            ids = [int(tree.query(points[i])[1])]
        out[i] = area_normals[ids].sum(0)
    return _unit(out)


def open_loops(faces: np.ndarray, where: np.ndarray) -> list[np.ndarray]:
    """The open edges of a triangle mesh (edges of one triangle only) that run mostly through the vertices
    `where` marks (per vertex, bool or 0-1), each as an ordered loop of vertex ids: a head's eye openings with
    its eyelids, its mouth with its lips."""
    edges = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    following: dict[int, list[int]] = {}
    for a, b in unique[count == 1]:
        following.setdefault(int(a), []).append(int(b))
        following.setdefault(int(b), []).append(int(a))
    loops, seen = [], set()
    for start in following:
        if start in seen:
            continue
        loop, prev, here = [start], -1, start
        seen.add(start)
        while True:
            ahead = [v for v in following[here] if v != prev]
            if not ahead or ahead[0] == start or ahead[0] in seen:
                break
            prev, here = here, ahead[0]
            loop.append(here)
            seen.add(here)
        if len(loop) >= 3 and np.asarray(where, float)[loop].mean() > 0.5:
            loops.append(np.array(loop, np.int64))
    return loops
