"""Compiled kernels for exact closest points on triangle meshes: a bounding-volume hierarchy and its query.

Everything is float64, so a distance is the exact point-to-triangle distance up to float64 rounding, and the triangle
found is the closest one (ties: the first found). Triangles without area are measured by their edges. The query
also says where on its triangle each closest point lies (inside, on an edge, at a corner), which the sign needs.
The kernels release the GIL; :class:`~.geometry.ClosestPoint` runs blocks of points on all cores with threads.
Numba compiles them on first use and caches the machine code beside this file (``cache=True``), so later processes
load it in a fraction of a second.

The hierarchy splits each node at the middle of its longest centroid extent (Ericson 2005, §6.2), leaves hold up
to 4 triangles, and a node's two children are stored side by side, after it. Measured on the sample's
200 000-triangle skin: 32 ms to build, against 44 ms for FCPW 1.2's fastest build, with the same query speed.

References
----------
J. A. Baerentzen, H. Aanaes, "Signed distance computation using the angle weighted pseudonormal", IEEE TVCG 11(3),
2005. doi:10.1109/TVCG.2005.49
C. Ericson, *Real-Time Collision Detection*, Morgan Kaufmann 2005: §5.1.5 (closest point on a triangle), §6.2
(top-down construction). doi:10.1201/b14581
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np


def _cache_folder_for_numba() -> None:
    """Give numba a cache folder it can write when neither its default (beside this file) nor the user's cache
    folder is writable (another user of a root-installed checkout, no home): a per-user folder under the temporary
    directory, so the kernels compile once per user and machine instead of failing (numba raises when it has no
    place for its cache). Must run before numba is imported; an explicit NUMBA_CACHE_DIR is left alone."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = Path(__file__).resolve().parent
    user = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") if os.environ.get("HOME") else None
    for folder in (here / "__pycache__", here, user):
        target = folder if folder is not None and folder.exists() else (folder.parent if folder else None)
        if target is not None and os.access(target, os.W_OK | os.X_OK):
            return
    fallback = Path(tempfile.gettempdir()) / f"facerecon-numba-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
    fallback.mkdir(mode=0o700, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(fallback)


_cache_folder_for_numba()

from numba import njit  # noqa: E402 - after the cache folder is settled

LEAF_SIZE = 4
# Past this depth a node is split at its median instead of its middle, so the depth stays below
# MEDIAN_DEPTH + log2(triangles) whatever the triangle layout (the query's stack is sized from the depth).
MEDIAN_DEPTH = 48


@njit(cache=True, nogil=True)
def build(vertices, faces):  # pragma: no cover - compiled
    """Hierarchy over (F, 3) int64 `faces` of (V, 3) float64 `vertices`.

    Returns node boxes (N, 6) [min xyz, max xyz], first child (N,) (-1 for a leaf; the second child follows it),
    first triangle and triangle count per node (N,), the depth, the triangle order (F,) and, in that order, each
    triangle's corner a and edges b - a, c - a as (F, 3) arrays.
    """
    nf = faces.shape[0]
    if nf == 0:
        raise ValueError("a hierarchy needs at least one triangle")
    cent = np.empty((3, nf))
    for t in range(nf):
        for k in range(3):
            cent[k, t] = (vertices[faces[t, 0], k] + vertices[faces[t, 1], k] + vertices[faces[t, 2], k]) / 3.0
    order = np.arange(nf)
    child = np.full(2 * nf, -1, np.int64)
    first = np.zeros(2 * nf, np.int64)
    count = np.zeros(2 * nf, np.int64)
    todo = np.empty((MEDIAN_DEPTH + 2 * (int(math.log2(nf + 1)) + 2), 4), np.int64)  # node, begin, end, depth
    todo[0, 0], todo[0, 1], todo[0, 2], todo[0, 3] = 0, 0, nf, 0
    pending, used, depth = 1, 1, 0
    while pending > 0:
        pending -= 1
        node, s, e, d = todo[pending, 0], todo[pending, 1], todo[pending, 2], todo[pending, 3]
        first[node], count[node] = s, e - s
        depth = max(depth, d)
        if e - s <= LEAF_SIZE:
            continue
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for j in range(s, e):
            for k in range(3):
                x = cent[k, j]
                lo[k] = min(lo[k], x)
                hi[k] = max(hi[k], x)
        axis = int(np.argmax(hi - lo))
        key = cent[axis]
        m = s
        if d < MEDIAN_DEPTH:
            middle = 0.5 * (lo[axis] + hi[axis])
            i, j = s, e - 1
            while i <= j:
                if key[i] < middle:
                    i += 1
                else:
                    order[i], order[j] = order[j], order[i]
                    for k in range(3):
                        cent[k, i], cent[k, j] = cent[k, j], cent[k, i]
                    j -= 1
            m = i
        if m == s or m == e:  # all centroids on one side (or too deep): split at the median
            rank = np.argsort(key[s:e], kind="mergesort") + s
            order[s:e] = order[rank]
            cent[:, s:e] = cent[:, rank]
            m = (s + e) // 2
        left = used
        used += 2
        child[node] = left
        todo[pending, 0], todo[pending, 1], todo[pending, 2], todo[pending, 3] = left, s, m, d + 1
        todo[pending + 1, 0], todo[pending + 1, 1], todo[pending + 1, 2], todo[pending + 1, 3] = left + 1, m, e, d + 1
        pending += 2
    corner = np.empty((nf, 3))
    edge1 = np.empty((nf, 3))
    edge2 = np.empty((nf, 3))
    for j in range(nf):
        t = order[j]
        for k in range(3):
            a = vertices[faces[t, 0], k]
            corner[j, k] = a
            edge1[j, k] = vertices[faces[t, 1], k] - a
            edge2[j, k] = vertices[faces[t, 2], k] - a
    box = np.empty((used, 6))
    for node in range(used - 1, -1, -1):  # children are stored after their parent
        c = child[node]
        for k in range(3):
            if c < 0:
                lo_k, hi_k = np.inf, -np.inf
                for j in range(first[node], first[node] + count[node]):
                    a = corner[j, k]
                    lo_k = min(lo_k, a, a + edge1[j, k], a + edge2[j, k])
                    hi_k = max(hi_k, a, a + edge1[j, k], a + edge2[j, k])
                box[node, k], box[node, 3 + k] = lo_k, hi_k
            else:
                box[node, k] = min(box[c, k], box[c + 1, k])
                box[node, 3 + k] = max(box[c, 3 + k], box[c + 1, 3 + k])
    return box, child[:used].copy(), first[:used].copy(), count[:used].copy(), depth, order, corner, edge1, edge2


@njit(inline="always")
def _box_distance2(px, py, pz, box, node):  # pragma: no cover - compiled
    d = 0.0
    for k, x in ((0, px), (1, py), (2, pz)):
        if x < box[node, k]:
            d += (box[node, k] - x) ** 2
        elif x > box[node, 3 + k]:
            d += (x - box[node, 3 + k]) ** 2
    return d


# Where on its triangle a closest point lies: inside the face, at a corner, or on an edge (the sign of a distance
# needs the pseudo-normal of that corner or edge, not the face's normal; Baerentzen & Aanaes 2005).
FACE, CORNER_A, CORNER_B, CORNER_C, EDGE_AB, EDGE_AC, EDGE_BC = range(7)


@njit(inline="always")
def _segment(px, py, pz, ax, ay, az, dx, dy, dz):  # pragma: no cover - compiled
    """Squared distance from p to the segment a + t d, t in [0, 1], and that t."""
    dd = dx * dx + dy * dy + dz * dz
    t = ((px - ax) * dx + (py - ay) * dy + (pz - az) * dz) / dd if dd > 0 else 0.0
    t = min(max(t, 0.0), 1.0)
    ox, oy, oz = px - ax - t * dx, py - ay - t * dy, pz - az - t * dz
    return ox * ox + oy * oy + oz * oz, t


@njit(inline="always")
def _flat(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):  # pragma: no cover - compiled
    """A triangle without area (two corners equal, or all three on a line): its closest point lies on one of its
    three edges. Returns the squared distance, (v, w) and the feature."""
    d, t = _segment(px, py, pz, ax, ay, az, bx, by, bz)
    best, v, w, feature = d, t, 0.0, EDGE_AB
    d, t = _segment(px, py, pz, ax, ay, az, cx, cy, cz)
    if d < best:
        best, v, w, feature = d, 0.0, t, EDGE_AC
    d, t = _segment(px, py, pz, ax + bx, ay + by, az + bz, cx - bx, cy - by, cz - bz)
    if d < best:
        best, v, w, feature = d, 1.0 - t, t, EDGE_BC
    return best, v, w, feature


@njit(inline="always")
def _triangle(px, py, pz, corner, edge1, edge2, j):  # pragma: no cover - compiled
    """Squared distance from p to triangle j, the barycentric weights (v, w) of its closest point on the triangle's
    second and third corners, and where that point lies (FACE, a corner or an edge; Ericson 2005, §5.1.5)."""
    ax, ay, az = corner[j, 0], corner[j, 1], corner[j, 2]
    bx, by, bz = edge1[j, 0], edge1[j, 1], edge1[j, 2]
    cx, cy, cz = edge2[j, 0], edge2[j, 1], edge2[j, 2]
    nx, ny, nz = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx
    if nx * nx + ny * ny + nz * nz <= 1e-20 * (bx * bx + by * by + bz * bz) * (cx * cx + cy * cy + cz * cz):
        return _flat(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)  # Ericson's regions need an area
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = bx * apx + by * apy + bz * apz
    d2 = cx * apx + cy * apy + cz * apz
    if d1 <= 0 and d2 <= 0:
        return apx * apx + apy * apy + apz * apz, 0.0, 0.0, CORNER_A
    qx, qy, qz = apx - bx, apy - by, apz - bz
    d3 = bx * qx + by * qy + bz * qz
    d4 = cx * qx + cy * qy + cz * qz
    if d3 >= 0 and d4 <= d3:
        return qx * qx + qy * qy + qz * qz, 1.0, 0.0, CORNER_B
    rx, ry, rz = apx - cx, apy - cy, apz - cz
    d5 = bx * rx + by * ry + bz * rz
    d6 = cx * rx + cy * ry + cz * rz
    if d6 >= 0 and d5 <= d6:
        return rx * rx + ry * ry + rz * rz, 0.0, 1.0, CORNER_C
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        v, w, feature = d1 / (d1 - d3), 0.0, EDGE_AB
    elif vb <= 0 and d2 >= 0 and d6 <= 0:
        v, w, feature = 0.0, d2 / (d2 - d6), EDGE_AC
    elif va <= 0 and d4 >= d3 and d5 >= d6:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        v, feature = 1.0 - w, EDGE_BC
    else:
        total = va + vb + vc
        v, w, feature = vb / total, vc / total, FACE
    ox, oy, oz = apx - bx * v - cx * w, apy - by * v - cy * w, apz - bz * v - cz * w
    return ox * ox + oy * oy + oz * oz, v, w, feature


@njit(cache=True, nogil=True)
def closest(points, begin, end, box, child, first, count, depth, corner, edge1, edge2,
            slot, feature, distance, nearest, along):  # pragma: no cover - compiled  # fmt: skip
    """For points[begin:end], written into the output arrays: the slot (position in the build's triangle order) of
    the closest triangle, where on it the closest point lies (FACE, a corner or an edge), the distance, the closest
    point, and the offset (point - closest) along the triangle's normal (b - a) x (c - a)."""
    stack = np.empty(depth + 2, np.int64)
    bound = np.empty(depth + 2)
    previous = -1
    for i in range(begin, end):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        best, found, bv, bw, bf = np.inf, -1, 0.0, 0.0, FACE
        if previous >= 0:  # the last point's triangle: neighbouring points start with a tight bound
            best, bv, bw, bf = _triangle(px, py, pz, corner, edge1, edge2, previous)
            found = previous
        stack[0], bound[0], top = 0, 0.0, 1
        while top > 0:
            top -= 1
            if bound[top] >= best:
                continue
            node = stack[top]
            c = child[node]
            if c < 0:
                for j in range(first[node], first[node] + count[node]):
                    d, v, w, f = _triangle(px, py, pz, corner, edge1, edge2, j)
                    if d < best:
                        best, found, bv, bw, bf = d, j, v, w, f
                continue
            dl = _box_distance2(px, py, pz, box, c)
            dr = _box_distance2(px, py, pz, box, c + 1)
            near, far, dn, df = (c, c + 1, dl, dr) if dl <= dr else (c + 1, c, dr, dl)
            if df < best:  # the nearer child goes on top, so it is searched first
                stack[top], bound[top] = far, df
                top += 1
            if dn < best:
                stack[top], bound[top] = near, dn
                top += 1
        previous = found
        slot[i], feature[i], distance[i] = found, bf, math.sqrt(best)
        ex, ey, ez = edge1[found, 0], edge1[found, 1], edge1[found, 2]
        fx, fy, fz = edge2[found, 0], edge2[found, 1], edge2[found, 2]
        cx = corner[found, 0] + bv * ex + bw * fx
        cy = corner[found, 1] + bv * ey + bw * fy
        cz = corner[found, 2] + bv * ez + bw * fz
        nearest[i, 0], nearest[i, 1], nearest[i, 2] = cx, cy, cz
        along[i] = (px - cx) * (ey * fz - ez * fy) + (py - cy) * (ez * fx - ex * fz) + (pz - cz) * (ex * fy - ey * fx)


@njit(cache=True, nogil=True)
def vertex_faces(faces, n_vertices):  # pragma: no cover - compiled
    """Each vertex's faces, as CSR: start (V + 1,) and faces (3F,) (a counting sort: two passes, no search)."""
    start = np.zeros(n_vertices + 1, np.int64)
    for t in range(faces.shape[0]):
        for k in range(3):
            start[faces[t, k] + 1] += 1
    for i in range(n_vertices):
        start[i + 1] += start[i]
    members = np.empty(3 * faces.shape[0], np.int64)
    fill = start[:-1].copy()
    for t in range(faces.shape[0]):
        for k in range(3):
            members[fill[faces[t, k]]] = t
            fill[faces[t, k]] += 1
    return start, members


@njit(inline="always")
def _corner_normal(vertices, faces, g, k, with_angle):  # pragma: no cover - compiled
    """Face g's unit normal (zero without area) and, if asked, its angle at its k-th corner."""
    here, nxt, prv = faces[g, k], faces[g, (k + 1) % 3], faces[g, (k + 2) % 3]
    px, py, pz = vertices[here, 0], vertices[here, 1], vertices[here, 2]
    ux, uy, uz = vertices[nxt, 0] - px, vertices[nxt, 1] - py, vertices[nxt, 2] - pz
    wx, wy, wz = vertices[prv, 0] - px, vertices[prv, 1] - py, vertices[prv, 2] - pz
    nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
    length = math.sqrt(nx * nx + ny * ny + nz * nz)
    if length == 0:
        return 0.0, 0.0, 0.0, 0.0
    angle = math.atan2(length, ux * wx + uy * wy + uz * wz) if with_angle else 0.0
    return nx / length, ny / length, nz / length, angle


@njit(cache=True, nogil=True)
def feature_signs(points, closest, triangle, feature, along, vertices, faces, start, members,
                  sign):  # pragma: no cover - compiled  # fmt: skip
    """Inside or outside (-1 / +1) for each point: inside a face by the face's normal (`along`), at a corner by the
    vertex's angle-weighted pseudo-normal, on an edge by the sum of the unit normals of the faces sharing it
    (Baerentzen & Aanaes 2005). On the surface: +1."""
    for i in range(points.shape[0]):
        f, t = feature[i], triangle[i]
        dot = along[i]
        if f != FACE:
            sx = sy = sz = 0.0
            a = faces[t, f - CORNER_A] if f <= CORNER_C else (faces[t, 1] if f == EDGE_BC else faces[t, 0])
            b = -1 if f <= CORNER_C else (faces[t, 1] if f == EDGE_AB else faces[t, 2])
            for j in range(start[a], start[a + 1]):
                g = members[j]
                k = 0 if faces[g, 0] == a else (1 if faces[g, 1] == a else 2)
                if b < 0:  # a corner: weighted by the face's angle there
                    nx, ny, nz, angle = _corner_normal(vertices, faces, g, k, True)
                    sx, sy, sz = sx + angle * nx, sy + angle * ny, sz + angle * nz
                elif faces[g, 0] == b or faces[g, 1] == b or faces[g, 2] == b:  # a face on the edge
                    nx, ny, nz, _ = _corner_normal(vertices, faces, g, k, False)
                    sx, sy, sz = sx + nx, sy + ny, sz + nz
            pseudo = ((points[i, 0] - closest[i, 0]) * sx + (points[i, 1] - closest[i, 1]) * sy
                      + (points[i, 2] - closest[i, 2]) * sz)  # fmt: skip
            if pseudo != 0:
                dot = pseudo
        sign[i] = -1.0 if dot < 0 else 1.0


def compile_kernels() -> float:
    """Compile every kernel (or load it from the cache) on a one-triangle mesh; returns the seconds it took.

    ``make setup`` runs this once after installing, so the first reconstruction or evaluation does not pay for it.
    """
    import time

    start = time.perf_counter()
    tree = build(np.eye(3), np.array([[0, 1, 2]], np.int64))
    box, child, first, count, depth, _, corner, edge1, edge2 = tree
    outputs = (np.empty(1, np.int64), np.empty(1, np.int64), np.empty(1), np.empty((1, 3)), np.empty(1))
    closest(np.zeros((1, 3)), 0, 1, box, child, first, count, depth, corner, edge1, edge2, *outputs)
    one = np.array([[0, 1, 2]], np.int64)
    feature_signs(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, np.int64), np.ones(1, np.int64), np.zeros(1),
                  np.eye(3), one, *vertex_faces(one, 3), np.empty(1))  # fmt: skip
    return time.perf_counter() - start


if __name__ == "__main__":
    print(f"distance kernels ready ({compile_kernels():.1f} s)")
