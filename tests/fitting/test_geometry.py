"""Ray casting and exact closest points against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest

from facerecon.fitting import _bvh
from facerecon.fitting.geometry import ClosestPoint, RayCaster, brute_force_first_hit
from facerecon.volume.mesh import Mesh
from facerecon.volume.surfaces import choose_thresholds, isosurface, keep_largest


@pytest.fixture(scope="module")
def skin(small_phantom):
    mesh, _ = keep_largest(isosurface(small_phantom.volume, choose_thresholds(small_phantom.volume).skin))
    return mesh


def test_embree_matches_brute_force(skin):
    rng = np.random.default_rng(1)
    centre = skin.vertices.mean(0)
    d = rng.normal(size=(60, 3))
    origins = centre + 200 * d / np.linalg.norm(d, axis=1, keepdims=True)
    fast = RayCaster(skin).first_hit(origins, centre - origins)
    slow = brute_force_first_hit(skin, origins, centre - origins)
    assert fast.hit.all() and slow.hit.all()
    # Embree runs in float32 on centred coordinates: hit distances agree to ~1e-4 mm.
    np.testing.assert_allclose(fast.distance, slow.distance, atol=2e-3)
    np.testing.assert_allclose(fast.points(skin), slow.points(skin), atol=2e-3)


def test_rays_that_miss(skin):
    hits = RayCaster(skin).first_hit(np.array([[0.0, 0.0, 1e4]]), np.array([[0.0, 0.0, 1.0]]))
    assert not hits.hit[0] and np.isinf(hits.distance[0]) and np.isnan(hits.points(skin)[0]).all()


def _triangle(p, a, b, c):
    """The compiled point-triangle kernel on one point and one triangle: (distance, v, w, feature)."""
    d2, v, w, feature = _bvh._triangle(*p, a[None], (b - a)[None], (c - a)[None], 0)
    return np.sqrt(d2), v, w, feature


def _brute_force(mesh, points):
    """Distances and triangles from every point to every triangle of `mesh` (one leaf holding them all)."""
    v, f = mesh.vertices, mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = len(points)
    dist = np.empty(n)
    leaf = (np.array([[-np.inf] * 3 + [np.inf] * 3]), np.array([-1]), np.array([0]), np.array([len(f)]), 0)
    outputs = (np.empty(n, np.int64), np.empty(n, np.int64), dist, np.empty((n, 3)), np.empty(n))
    _bvh.closest(np.ascontiguousarray(points), 0, n, *leaf, a, b - a, c - a, *outputs)
    return dist


def test_point_triangle_kernel_against_dense_sampling():
    """Every Voronoi region of the triangle (face, three edges, three corners), and triangles without area (two
    corners equal, three in a line), against a brute-force minimum over a fine barycentric grid, independent of the
    kernel's case analysis."""
    rng = np.random.default_rng(5)
    s, t = np.meshgrid(np.linspace(0, 1, 401), np.linspace(0, 1, 401))
    keep = s + t <= 1
    s, t = s[keep], t[keep]
    features = set()
    for k in range(400):
        a, b, c = rng.normal(scale=10.0, size=(3, 3))
        if k % 4 == 1:
            b = a.copy()  # two corners equal
        elif k % 4 == 2:
            c = a + rng.uniform(-2, 2) * (b - a)  # three in a line, c anywhere on it
        p = (a + b + c) / 3 + rng.normal(scale=15.0, size=3)
        exact, v, w, feature = _triangle(p, a, b, c)
        features.add(int(feature))
        assert v >= 0 and w >= 0 and v + w <= 1 + 1e-12
        assert np.linalg.norm(a + v * (b - a) + w * (c - a) - p) == pytest.approx(exact, abs=1e-9)
        sampled = np.linalg.norm(a + s[:, None] * (b - a) + t[:, None] * (c - a) - p, axis=1).min()
        # The exact minimum is never above the sampled one, and the grid (spacing 1/400 of the edges) is never
        # more than one cell's diagonal away from it.
        edge = max(np.linalg.norm(b - a), np.linalg.norm(c - a))
        assert exact <= sampled + 1e-9
        assert sampled - exact <= 2 * edge / 400
        # The feature agrees with the weights: 0 inside the face, 1-3 at a corner, 4-6 on an edge.
        zeros = int(np.sum(np.isclose([1 - v - w, v, w], 0.0, atol=1e-12)))
        if k % 4 in (0, 3):
            assert zeros == {0: 0, 1: 2, 2: 2, 3: 2}.get(int(feature), 1)
    assert features == set(range(7))


def test_closest_point_is_exact_and_signed(skin, small_phantom):
    rng = np.random.default_rng(2)
    idx = rng.choice(len(skin.vertices), 40, replace=False)
    normals = skin.vertex_normals()[idx]
    offsets = rng.uniform(-4, 4, size=40)
    points = skin.vertices[idx] + offsets[:, None] * normals
    signed, closest, tri = ClosestPoint(skin).signed(points)
    # Brute force: every point against every triangle with the same (separately tested) kernel, as one leaf that
    # holds all triangles. Both run in float64 and agree to rounding (1e-9 mm is ~1e5 ulps at these distances).
    ref = _brute_force(skin, points)
    np.testing.assert_allclose(np.abs(signed), ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(closest - points, axis=1), ref, rtol=0, atol=1e-9)
    # The triangle returned attains that distance (it may be another one than brute force's where the closest point
    # is a shared edge or vertex, as it is for many of these points: they sit on vertex normals).
    on_tri = [_triangle(p, *skin.vertices[skin.faces[t]])[0] for p, t in zip(points, tri, strict=True)]
    np.testing.assert_allclose(on_tri, ref, rtol=0, atol=1e-9)
    # Outside the skin (along the outward normal) is positive; the analytic ellipsoid agrees on the sign.
    truth = np.sign(small_phantom.skin.distance(points))
    clear = np.abs(offsets) > 0.5
    assert np.all(np.sign(signed[clear]) == truth[clear])


def _convex_solid(rng, n=300):
    """A closed, outward-oriented convex polyhedron with many sharp edges and corners (hull of random points)."""
    from scipy.spatial import ConvexHull

    points = rng.normal(size=(n, 3)) * [30.0, 25.0, 20.0]
    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    # Orient outward: each face's normal away from the centroid.
    v = points[faces]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    flip = np.einsum("ij,ij->i", normal, v.mean(1) - points.mean(0)) < 0
    faces[flip] = faces[flip][:, ::-1]
    return Mesh(points, faces), hull.equations


def test_sign_at_edges_and_corners_of_a_closed_mesh():
    """Points near sharp edges and corners, where neighbouring faces' normals disagree: inside/outside must match
    the solid's half-spaces exactly (a face normal alone gets some of these wrong)."""
    rng = np.random.default_rng(11)
    mesh, planes = _convex_solid(rng)
    v, f = mesh.vertices, mesh.faces
    k = 3000
    corners = v[np.unique(f)][rng.integers(0, len(np.unique(f)), k)]
    t = rng.uniform(0, 1, (k, 1))
    e = f[rng.integers(0, len(f), k)]
    edges = v[e[:, 0]] * (1 - t) + v[e[:, 1]] * t
    base = np.concatenate([corners, edges])
    points = base + rng.normal(size=base.shape) * rng.uniform(0.001, 0.5, size=(len(base), 1))
    signed, _, _ = ClosestPoint(mesh).signed(points)
    inside = (points @ planes[:, :3].T + planes[:, 3] < 0).all(axis=1)
    clear = np.abs(signed) > 1e-9
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(signed[clear] < 0, inside[clear])


def _winding_number(mesh, points):
    """Generalised winding number (van Oosterom & Strackee solid angles): ~1 inside a closed mesh, ~0 outside."""
    v, f = mesh.vertices, mesh.faces
    out = np.empty(len(points))
    for i, p in enumerate(points):
        a, b, c = v[f[:, 0]] - p, v[f[:, 1]] - p, v[f[:, 2]] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb
               + np.einsum("ij,ij->i", b, c) * la)  # fmt: skip
        out[i] = 2 * np.arctan2(num, den).sum() / (4 * np.pi)
    return out


def test_sign_near_concave_and_sharp_features():
    """A closed, bumpy (non-convex) mesh: points just off its corners and edges, concave ones included, against the
    winding number. Here a face normal alone misclassifies a few percent of such points."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(4)
    d = rng.normal(size=(600, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    faces = ConvexHull(d).simplices.copy()
    normal = np.cross(d[faces[:, 1]] - d[faces[:, 0]], d[faces[:, 2]] - d[faces[:, 0]])
    flip = np.einsum("ij,ij->i", normal, d[faces].mean(1)) < 0
    faces[flip] = faces[flip][:, ::-1]
    mesh = Mesh(d * (30 * (1 + 0.35 * rng.uniform(-1, 1, len(d)))[:, None]), faces)  # radius 30 mm +- 35 %
    v, f = mesh.vertices, mesh.faces
    k = 1000
    t = rng.uniform(0, 1, (k, 1))
    e = f[rng.integers(0, len(f), k)]
    base = np.concatenate([v[rng.integers(0, len(v), k)], v[e[:, 0]] * (1 - t) + v[e[:, 1]] * t])
    points = base + rng.normal(size=base.shape) * rng.uniform(0.01, 1.0, size=(len(base), 1))
    signed, _, _ = ClosestPoint(mesh).signed(points)
    inside = _winding_number(mesh, points) > 0.5
    np.testing.assert_array_equal(signed < 0, inside)


def test_sign_on_a_tetrahedron_edge():
    """Outside an edge of a tetrahedron, along any blend of its two faces' normals: outside, at distance 0.5."""
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    blend = [(1 - s) * n[0] + s * n[1] for s in np.linspace(0, 1, 11)]
    points = np.array([(v[0] + v[1]) / 2 + 0.5 * b / np.linalg.norm(b) for b in blend])
    signed, _, _ = ClosestPoint(Mesh(v, f)).signed(points)
    np.testing.assert_allclose(signed, 0.5, atol=1e-12)
    signed, _, _ = ClosestPoint(Mesh(v, f)).signed(v * 0.9)  # just inside each corner
    assert np.all(signed < 0)


def test_closest_point_on_layouts_that_deepen_the_tree():
    """Centroids at 2^-k: every middle split peels off one triangle, so without the median fallback the tree would be
    hundreds of levels deep (and the query's stack too small); plus many copies of one triangle (equal centroids)."""
    k = np.arange(300, dtype=float)
    x = 2.0**-k * 100.0
    base = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    vertices = np.concatenate([base, base + [0.0, 1.0, 0.0], base + [0.0, 0.0, 1.0], [[5, 5, 5], [6, 5, 5], [5, 6, 5]]])
    n = len(x)
    faces = np.concatenate([np.stack([np.arange(n), np.arange(n) + n, np.arange(n) + 2 * n], axis=1),
                            np.tile([3 * n, 3 * n + 1, 3 * n + 2], (200, 1))])  # fmt: skip
    mesh = Mesh(vertices, faces)
    points = np.random.default_rng(3).uniform(-3, 8, size=(500, 3))
    cp = ClosestPoint(mesh)
    assert cp._depth < _bvh.MEDIAN_DEPTH + 2 * np.log2(len(faces)) + 2
    np.testing.assert_allclose(cp.query(points)[0], _brute_force(mesh, points), rtol=0, atol=1e-9)


def test_closest_point_rejects_bad_points(skin):
    cp = ClosestPoint(skin)
    with pytest.raises(ValueError, match=r"shape \(N, 3\), got \(5, 2\)"):
        cp.query(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="finite"):
        cp.signed(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="at least one triangle"):
        ClosestPoint(Mesh(np.zeros((3, 3)), np.zeros((0, 3), int)))
    with pytest.raises(ValueError, match="finite mesh vertices"):
        ClosestPoint(Mesh(np.full((3, 3), np.nan), np.array([[0, 1, 2]])))
    dist, closest, tri = cp.query(np.zeros((0, 3)))
    assert dist.shape == (0,) and closest.shape == (0, 3) and tri.shape == (0,)
