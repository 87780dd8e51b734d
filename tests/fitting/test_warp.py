"""The thin-plate RBF warp (paper §4.2) and the similarity pre-alignment."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RBFInterpolator

from facerecon.fitting.warp import ThinPlateWarp, WarpError, fit_similarity
from tests.phantoms import rotation

# CT-like coordinates (around z = 1600 mm) so round-off in the solve is exercised.
OFFSET = np.array([250.0, 230.0, 1600.0])


def _landmarks(n: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    source = rng.normal(size=(n, 3)) * [60.0, 80.0, 70.0] + OFFSET
    target = source + rng.normal(size=(n, 3)) * 6.0
    return source, target


def test_exact_at_the_landmarks():
    source, target = _landmarks()
    warp = ThinPlateWarp(source, target)
    assert np.abs(warp(source) - target).max() <= 1e-6


def test_reproduces_any_affine_map():
    source, _ = _landmarks()
    rng = np.random.default_rng(3)
    a = rotation((0.3, 1.0, -0.2), 25.0) @ np.diag([1.2, 0.8, 1.05]) + 0.1 * rng.normal(size=(3, 3))
    b = np.array([12.0, -40.0, 7.0])
    warp = ThinPlateWarp(source, source @ a.T + b)
    query = rng.normal(size=(5000, 3)) * 90 + OFFSET
    # The affine part absorbs an affine map entirely; the kernel weights vanish (to round-off, ~1e-9 mm here).
    np.testing.assert_allclose(warp(query), query @ a.T + b, atol=1e-6)
    assert np.abs(warp.weights).max() < 1e-9


def test_equals_scipy_rbf_linear_kernel():
    """scipy's RBFInterpolator(kernel='linear', degree=1) is the same interpolant (its kernel is -r)."""
    source, target = _landmarks(60, seed=5)
    query = np.random.default_rng(9).normal(size=(20000, 3)) * 80 + OFFSET
    ours = ThinPlateWarp(source, target)(query)
    ref = RBFInterpolator(source, target, kernel="linear", degree=1)(query)
    np.testing.assert_allclose(ours, ref, atol=1e-6)


@pytest.mark.parametrize(
    ("source", "match"),
    [
        (np.zeros((3, 3)), "At least 4 non-coplanar landmarks"),
        (np.c_[np.random.default_rng(0).normal(size=(10, 2)), np.zeros(10)], "coplanar"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0.0]]), "coincide"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]]), "finite"),
        (np.zeros((4, 2)), r"shape \(N, 3\)"),
    ],
)
def test_degenerate_landmarks_are_refused(source, match):
    target = np.zeros((len(source), source.shape[1]))
    with pytest.raises(WarpError, match=match):
        ThinPlateWarp(source, target)


def test_coincident_landmarks_are_named():
    source, target = _landmarks(6)
    source[4] = source[1]
    names = ["g", "n", "na", "a", "pog", "me"]
    with pytest.raises(WarpError, match="'n' and 'pog'"):
        ThinPlateWarp(source, target, names=names)


def test_similarity_recovers_rotation_scale_translation():
    source, _ = _landmarks()
    r = rotation((1.0, -0.5, 0.2), 40.0)
    target = 0.87 * source @ r.T + np.array([5.0, -3.0, 100.0])
    sim = fit_similarity(source, target)
    np.testing.assert_allclose(sim.rotation, r, atol=1e-10)
    assert sim.scale == pytest.approx(0.87, rel=1e-10)
    np.testing.assert_allclose(sim(source), target, atol=1e-8)
