"""Mesh queries used by the fitting: ray casting (Embree), exact closest points (FCPW + float64), smoothed normals.

All inputs and outputs are in LPS mm. Embree works in float32, so meshes are shifted to their own centroid first
(CT coordinates reach ~2000 mm, where float32 keeps only ~1e-4 mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from facerecon.volume.mesh import Mesh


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


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles (a, b, c) to points p, all (N, 3) (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    total = va + vb + vc
    denom = np.where(np.abs(total) > 1e-300, total, 1.0)
    v, w = vb / denom, vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # inside the face
    # Edge regions, then vertex regions (they take precedence); only the rows concerned are computed.
    m = np.flatnonzero((vc <= 0) & (d1 >= 0) & (d3 <= 0))
    if m.size:
        out[m] = a[m] + ab[m] * (d1[m] / np.where(d1[m] != d3[m], d1[m] - d3[m], 1.0))[:, None]
    m = np.flatnonzero((vb <= 0) & (d2 >= 0) & (d6 <= 0))
    if m.size:
        out[m] = a[m] + ac[m] * (d2[m] / np.where(d2[m] != d6[m], d2[m] - d6[m], 1.0))[:, None]
    m = np.flatnonzero((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0))
    if m.size:
        den = (d4[m] - d3[m]) + (d5[m] - d6[m])
        out[m] = b[m] + (c[m] - b[m]) * ((d4[m] - d3[m]) / np.where(den != 0, den, 1.0))[:, None]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    return out


class ClosestPoint:
    """Exact closest points on a triangle mesh, with a robust inside/outside sign.

    The closest triangle of each point comes from FCPW's vectorised bounding-volume hierarchy (Sawhney 2021, built
    once, float32 about the mesh's centre); the closest point on that triangle and its distance are then computed in
    float64 (:func:`_closest_on_triangles`), so the figures are exact point-to-triangle distances. A float32 near-tie
    between two triangles (distances equal to ~1e-4 mm) can pick the other one, which changes the distance by less
    than that.
    """

    def __init__(self, mesh: Mesh):
        import fcpw

        if mesh.n_triangles == 0:
            raise ValueError("closest points need a mesh with at least one triangle")
        self.mesh = mesh
        self.shift = mesh.vertices.mean(0) if len(mesh.vertices) else np.zeros(3)
        self._scene = fcpw.scene_3D()
        self._scene.set_object_count(1)
        self._scene.set_object_vertices(np.asfortranarray((mesh.vertices - self.shift).astype(np.float32)), 0)
        self._scene.set_object_triangles(np.asfortranarray(mesh.faces.astype(np.int32)), 0)
        # Big meshes (the 200 000-triangle skin): longest-axis splits and scalar nodes build 2.5x faster than the
        # surface-area heuristic with wide nodes, for about the same query time. Small meshes (the 22 000-triangle
        # reconstruction, queried by every skin vertex): the surface-area tree queries ~25 % faster and builds in
        # milliseconds anyway (measured, fcpw 1.2).
        if mesh.n_triangles > 50_000:
            self._scene.build(fcpw.aggregate_type.bvh_longest_axis_center, False)
        else:
            self._scene.build(fcpw.aggregate_type.bvh_surface_area, True)
        self._fcpw = fcpw

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distances (N,), closest points (N, 3) and triangle ids (N,) for (N, 3) `points` (mm)."""
        return self._query(np.atleast_2d(np.asarray(points, float)))[:3]

    def _query(self, points: np.ndarray):
        q = np.asfortranarray((points - self.shift).astype(np.float32))
        hits = self._fcpw.interaction_3D_list()
        self._scene.find_closest_points(q, np.full(len(q), np.inf, np.float32), hits)
        tri = np.fromiter((h.primitive_index for h in hits), np.int64, len(q))
        corners = self.mesh.vertices[self.mesh.faces[tri]]
        closest = _closest_on_triangles(points, corners[:, 0], corners[:, 1], corners[:, 2])
        return np.linalg.norm(points - closest, axis=1), closest, tri, corners

    def signed(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distances (positive outside, along the outward normals), closest points and triangles.

        Where the closest point lies on an edge or vertex, the normals of every triangle touching it are summed
        (a pseudo-normal), so such points are classified consistently.
        """
        points = np.atleast_2d(np.asarray(points, float))
        dist, closest, tri, corners = self._query(points)
        offset = points - closest
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # the hit faces only
        along = np.einsum("ij,ij->i", offset, normals)
        sign = np.sign(along)
        cos = np.abs(along) / np.maximum(dist * np.linalg.norm(normals, axis=1), 1e-300)
        ambiguous = np.flatnonzero((cos < 0.3) & (dist > 1e-9))
        if ambiguous.size:
            # Near an edge or a vertex the face normal can point either way; use the vertex normals interpolated
            # at the closest point instead (they blend the normals of every triangle around that edge or vertex).
            f = self.mesh.faces[tri[ambiguous]]
            c = corners[ambiguous]
            bary = _barycentric(closest[ambiguous], c[:, 0], c[:, 1], c[:, 2])
            n = np.einsum("ij,ijk->ik", bary, self.mesh.vertex_normals(f))  # from the faces around them only
            s = np.sign(np.einsum("ij,ij->i", offset[ambiguous], n))
            sign[ambiguous] = np.where(s != 0, s, sign[ambiguous])
        sign[sign == 0] = 1.0
        return sign * dist, closest, tri


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric coordinates of points p in triangles (a, b, c), clipped to the triangle."""
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-300, d00 * d11 - d01 * d01, 1.0)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    out = np.clip(np.stack([1.0 - w1 - w2, w1, w2], axis=1), 0.0, 1.0)
    return out / np.maximum(out.sum(1, keepdims=True), 1e-300)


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
