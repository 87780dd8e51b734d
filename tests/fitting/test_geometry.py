"""Ray casting and exact closest points against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest

from facerecon.fitting.geometry import ClosestPoint, RayCaster, _closest_on_triangles, brute_force_first_hit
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


def test_closest_point_is_exact_and_signed(skin, small_phantom):
    rng = np.random.default_rng(2)
    idx = rng.choice(len(skin.vertices), 40, replace=False)
    normals = skin.vertex_normals()[idx]
    offsets = rng.uniform(-4, 4, size=40)
    points = skin.vertices[idx] + offsets[:, None] * normals
    signed, closest, tri = ClosestPoint(skin).signed(points)
    v, f = skin.vertices, skin.faces
    for k, p in enumerate(points):
        ref = _closest_on_triangles(np.repeat(p[None], len(f), 0), v[f[:, 0]], v[f[:, 1]], v[f[:, 2]])
        # The distance to the chosen triangle is computed in float64; the choice itself is made in float32 about
        # the mesh centre, so between two triangles whose distances differ by less than ~1e-5 mm either may win.
        assert abs(signed[k]) == pytest.approx(np.linalg.norm(ref - p, axis=1).min(), abs=1e-5)
        assert np.linalg.norm(closest[k] - p) == pytest.approx(abs(signed[k]), abs=1e-12)
    # Outside the skin (along the outward normal) is positive; the analytic ellipsoid agrees on the sign.
    truth = np.sign(small_phantom.skin.distance(points))
    clear = np.abs(offsets) > 0.5
    assert np.all(np.sign(signed[clear]) == truth[clear])
