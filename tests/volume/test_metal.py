"""Streaks from dental metal across the face: they do not punch notches into the skin or stand out of it as fins;
metal without streaks (the sample's enamel) changes nothing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facerecon.volume.metal import calm_metal_streaks
from facerecon.volume.surfaces import choose_thresholds, extract_surfaces
from tests.phantoms import head_phantom

FILLING_HU, STREAK_HU = 3071.0, 1200.0


def _with_filling(streaks: bool):
    """The head phantom with a 4 mm metal ball 14 mm behind the front of the face at mouth level and, with
    `streaks`, nine lines through it in every slice it lies in, 1.4 mm wide, alternately bright and dark, their
    strength falling off as exp(-r / 80 mm): at the lips they turn soft tissue to air and air to soft tissue."""
    ph = head_phantom(spacing=(1.0, 1.0, 1.5), direction=np.eye(3), table=False, debris=False)
    vol, skin = ph.volume, ph.skin
    z = -35.0
    metal = skin.center + np.array([0.0, -skin.axes[1] * np.sqrt(1 - (z / skin.axes[2]) ** 2) + 14.0, z])
    kk, jj, ii = np.meshgrid(*(np.arange(n) for n in vol.hu.shape), indexing="ij")
    pts = vol.index_to_lps(np.stack([ii, jj, kk], -1).reshape(-1, 3).astype(float)).reshape(*vol.hu.shape, 3)
    hu = vol.hu.astype(float)
    hu[np.linalg.norm(pts - metal, axis=-1) < 4.0] = FILLING_HU
    if streaks:
        rng = np.random.default_rng(1)
        for k in np.flatnonzero(np.abs(pts[:, 0, 0, 2] - metal[2]) <= 4.0):
            dx, dy = pts[k, ..., 0] - metal[0], pts[k, ..., 1] - metal[1]
            r = np.hypot(dx, dy)
            for n, angle in enumerate(np.linspace(0, np.pi, 9, endpoint=False) + rng.uniform(0, 0.3)):
                line = (np.abs(np.cos(angle) * dy - np.sin(angle) * dx) < 0.7) & (r > 4.0)
                hu[k][line] += (STREAK_HU if n % 2 else -STREAK_HU) * np.exp(-r[line] / 80.0)
    return ph, replace(vol, hu=np.round(np.clip(hu, -1024, 3071)).astype(np.int16))


@pytest.fixture(scope="module")
def streaked():
    return _with_filling(streaks=True)


def test_streaks_do_not_punch_holes_in_the_face(streaked):
    ph, vol = streaked
    raw = extract_surfaces(vol, target_triangles=80_000, calm_streaks=False)
    d = ph.skin.distance(raw.skin.vertices)
    # The streaks cut notches into the lips and stand out as fins: measured down to -15.9 mm, up to 9.6 mm; 1 % of
    # the skin more than 11 mm off.
    assert d.min() < -8.0 and d.max() > 4.0 and np.percentile(np.abs(d), 99) > 5.0
    surf = extract_surfaces(vol, target_triangles=80_000)
    d = ph.skin.distance(surf.skin.vertices)
    # Measured: 1st-99.9th percentile -0.68 .. 0.96 mm, extremes -2.33 / 1.37 mm, 99 % within 0.76 mm (at the
    # lips the streaks are 5 mm apart and shift the skin's ramp by up to a voxel).
    assert -1.0 < np.percentile(d, 1) and np.percentile(d, 99.9) < 1.5 and np.abs(d).max() < 3.0
    assert np.percentile(np.abs(d), 99) < 1.0
    streaks = surf.info["metal_streaks"]
    assert streaks["metal_found"] and streaks["streaks_found"] and len(streaks["slices_changed"]) >= 5
    # The skull is left as it was (nothing at or above the bone level is changed): 99 % of its vertices where they
    # were, the rest within a voxel (the ramp beside the jaw, where a dark streak's air was made soft tissue).
    moved, _ = cKDTree(raw.skull.vertices).query(surf.skull.vertices)
    assert np.percentile(moved, 99) < 0.01 and moved.max() < 1.5


def test_metal_without_streaks_changes_nothing():
    _, vol = _with_filling(streaks=False)
    th = choose_thresholds(vol)
    out, info = calm_metal_streaks(vol, th.skin, th.bone)
    assert info["metal_found"] and not info["streaks_found"] and out is vol
