"""Skin and skull surfaces on the analytic phantom and on the real VHF head."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facerecon.volume import SurfaceError, Volume
from facerecon.volume.mesh import read_ply, write_ply
from facerecon.volume.surfaces import (
    choose_thresholds,
    decimate,
    extract_surfaces,
    isosurface,
    keep_largest,
    outward_fraction,
    smooth,
)
from tests.phantoms import AIR_HU, BONE_HU, SOFT_HU, head_phantom


def level_offset(level: float, low: float, high: float, width: float) -> float:
    """How far (mm) an iso-level sits from the mid-ramp boundary when values ramp low -> high over `width`."""
    return abs(0.5 - (level - low) / (high - low)) * width


def skull_distance(ph, points: np.ndarray, level: float) -> np.ndarray:
    """Error (mm) against the nearest of the four analytic bone boundaries, shifted by the level's offset."""
    vol = ph.volume
    off = level_offset(level, SOFT_HU, BONE_HU, 2.0 * float(vol.spacing.max()))  # ramp width of the phantom
    d = [np.abs(np.abs(e.distance(points)) - off) for e in (ph.skull_outer, ph.skull_inner, ph.jaw_outer, ph.jaw_inner)]
    return np.min(d, axis=0)


def test_thresholds_follow_the_histogram_modes(phantom):
    th = choose_thresholds(phantom.volume)
    # Air is exactly -1000 and the soft-tissue plateau exactly +40 in the phantom; bins are ~3 HU wide.
    assert th.air_mode == pytest.approx(AIR_HU, abs=5)
    assert th.soft_mode == pytest.approx(SOFT_HU, abs=5)
    assert th.skin == pytest.approx((AIR_HU + SOFT_HU) / 2, abs=5)
    assert SOFT_HU + 200 < th.bone < BONE_HU - 200
    assert "histogram" in th.skin_method and "histogram" in th.bone_method


def test_thresholds_can_be_overridden(phantom):
    th = choose_thresholds(phantom.volume, skin_hu=-300, bone_hu=500)
    assert (th.skin, th.bone) == (-300, 500)
    assert th.skin_method.startswith("given")


def test_surfaces_lie_on_the_analytic_boundaries(phantom):
    """Oblique direction, anisotropic spacing: every vertex within 0.5 of the smallest voxel edge."""
    vol = phantom.volume
    surf = extract_surfaces(vol, target_triangles=150_000)
    tol = 0.5 * vol.spacing.min()
    skin_err = np.abs(phantom.skin.distance(surf.skin.vertices))
    skull_err = skull_distance(phantom, surf.skull.vertices, surf.thresholds.bone)
    # Quadric decimation keeps vertices on the surface of this smooth shape to a few hundredths of a mm.
    assert skin_err.max() < tol, f"skin max error {skin_err.max():.3f} mm"
    assert skull_err.max() < tol, f"skull max error {skull_err.max():.3f} mm"
    assert surf.skin.n_triangles <= 150_000 and surf.skull.n_triangles <= 150_000


def test_raw_isosurface_is_sub_tenth_voxel(phantom):
    vol = phantom.volume
    th = choose_thresholds(vol)
    raw, _ = keep_largest(isosurface(vol, th.skin))
    # The value ramps linearly with the exact distance across each boundary, so linear interpolation on grid
    # edges is exact up to the curvature of the surface within a voxel and 1-HU int16 rounding: < 0.1 voxel.
    err = np.abs(phantom.skin.distance(raw.vertices))
    assert err.max() < 0.1 * vol.spacing.min()


def test_skin_is_one_piece_without_table_or_debris(phantom):
    surf = extract_surfaces(phantom.volume, target_triangles=60_000)
    skin_info = surf.info["skin"]
    assert skin_info["pieces_kept"] == 1
    # The CT also holds the table slab (cut open by the field of view, it has more triangles than the head at
    # this size): the body step finds it lying apart from the body and leaves it out (800-850 ml of the phantom's
    # slab, within its 10 mm reach of the head); without that step it is a second piece of the isosurface.
    assert 700 < surf.info["body"]["detached_ml"] < 1000
    raw = extract_surfaces(phantom.volume, target_triangles=60_000, isolate_body=False)
    assert raw.info["skin"]["pieces_found"] >= 2 and raw.info["skin"]["pieces_kept"] == 1
    assert sum(p["kept"] for p in skin_info["pieces"]) == 1
    assert len(np.unique(surf.skin.face_regions())) == 1
    # Nothing of the slab survives: every skin vertex is on the ellipsoid.
    assert np.abs(phantom.skin.distance(surf.skin.vertices)).max() < 0.5 * phantom.volume.spacing.min()
    assert not surf.info["body"]["mask"]["found"] and "under_mask" not in skin_info  # no mask: nothing lowered


def test_skull_keeps_cranium_and_mandible_drops_debris(phantom):
    surf = extract_surfaces(phantom.volume, target_triangles=60_000)
    regions = surf.skull.face_regions()
    # Cranium and mandible shells each have an outer and an inner boundary: 4 pieces. The specks are dropped.
    assert len(np.unique(regions)) == 4
    assert surf.info["skull"]["pieces_found"] > 4
    jaw = np.abs(phantom.jaw_outer.distance(surf.skull.vertices)) < 1.0
    assert jaw.sum() > 100, "the mandible was dropped"


def test_normals_point_outwards(phantom):
    surf = extract_surfaces(phantom.volume, target_triangles=60_000)
    skin = surf.skin
    c = skin.vertices
    radial = (c - phantom.skin.center) / phantom.skin.axes**2  # gradient direction of the ellipsoid function
    assert np.mean(np.einsum("ij,ij->i", skin.vertex_normals(), radial) > 0) > 0.999
    assert outward_fraction(surf.skull, phantom.volume) > 0.98


def test_negative_determinant_grid_still_outward():
    """A left-handed grid (one axis flipped) reverses triangle winding; orientation must be corrected."""
    flip = np.diag([1.0, -1.0, 1.0])
    ph = head_phantom(scale=0.5, spacing=(1.9, 1.6, 2.4), direction=flip, debris=False, table=False)
    raw = isosurface(ph.volume, choose_thresholds(ph.volume).skin)
    radial = raw.vertices - ph.skin.center
    assert np.mean(np.einsum("ij,ij->i", raw.vertex_normals(), radial) > 0) > 0.999


def test_air_at_minus_500_still_gives_the_skin(phantom):
    """A linearly mis-calibrated scanner: soft tissue still +40, air reads -500, bone scaled alike."""
    gain = (SOFT_HU + 500.0) / (SOFT_HU - AIR_HU)
    hu = (SOFT_HU + (phantom.volume.hu.astype(np.float32) - SOFT_HU) * gain).astype(np.float32)
    vol = phantom.volume.with_values(hu)
    th = choose_thresholds(vol)
    assert th.air_mode == pytest.approx(-500, abs=5)
    assert th.skin == pytest.approx((-500 + SOFT_HU) / 2, abs=5)
    surf = extract_surfaces(vol, target_triangles=60_000)
    tol = 0.5 * vol.spacing.min()
    assert np.abs(phantom.skin.distance(surf.skin.vertices)).max() < tol
    # The bone level scales with the gap, so it sits where +415 HU sat on the calibrated phantom.
    calibrated_level = SOFT_HU + (th.bone - SOFT_HU) / gain
    assert skull_distance(phantom, surf.skull.vertices, calibrated_level).max() < tol


def test_padding_value_does_not_pull_the_air_mode(phantom):
    """Scanners pad outside the field of view with one value (here -3024); air must still read -1000."""
    hu = phantom.volume.hu.copy()
    hu[:, :, :6] = -3024
    th = choose_thresholds(phantom.volume.with_values(hu))
    assert th.air_mode == pytest.approx(AIR_HU, abs=5)


def test_wire_on_the_skin_is_erased():
    """A metal wire lying on the skin: dropped from the skull as debris and erased from the skin surface."""
    ph = head_phantom(scale=0.6, spacing=(1.2, 1.0, 1.4), wire=True, debris=False, table=False)
    tol = 0.5 * ph.volume.spacing.min()
    with_wire = extract_surfaces(ph.volume, target_triangles=60_000, remove_foreign_objects=False)
    assert np.abs(ph.skin.distance(with_wire.skin.vertices)).max() > 2.0  # the wire bulges out of the skin
    clean = extract_surfaces(ph.volume, target_triangles=60_000)
    assert clean.info["foreign_objects"]["objects_removed"] == 1
    err = np.abs(ph.skin.distance(clean.skin.vertices))
    # Where the wire lay the skin is re-interpolated from its surroundings: within one (largest) voxel edge;
    # elsewhere it is untouched: the band the wire touched is a few % of this small head's skin.
    assert err.max() < ph.volume.spacing.max(), err.max()
    assert np.percentile(err, 90) < tol
    assert skull_distance(ph, clean.skull.vertices, clean.thresholds.bone).max() < tol


def test_smoothing_keeps_the_shape(small_phantom):
    raw, _ = keep_largest(isosurface(small_phantom.volume, choose_thresholds(small_phantom.volume).skin))
    sm = smooth(raw, iterations=15)
    assert sm.n_triangles == raw.n_triangles
    # Windowed sinc does not shrink: the mean radius error stays within 0.1 voxel.
    assert abs(np.mean(small_phantom.skin.distance(sm.vertices))) < 0.1 * small_phantom.volume.spacing.min()
    assert smooth(raw, iterations=0) is raw


def test_decimate_reaches_target(small_phantom):
    raw = isosurface(small_phantom.volume, choose_thresholds(small_phantom.volume).skin)
    dec = decimate(raw, 5000)
    assert 4500 <= dec.n_triangles <= 5000
    with pytest.raises(ValueError, match="target_triangles"):
        decimate(raw, 0)


def test_bad_levels_raise(small_phantom):
    vol = small_phantom.volume
    with pytest.raises(SurfaceError, match="outside the data range"):
        isosurface(vol, 5000)
    with pytest.raises(SurfaceError, match="above skin level"):
        choose_thresholds(vol, skin_hu=100, bone_hu=50)
    flat = Volume(np.zeros((5, 5, 5), np.int16), (1, 1, 1), (0, 0, 0))
    with pytest.raises(SurfaceError, match="same value"):
        choose_thresholds(flat)


def test_ply_round_trip(tmp_path, small_phantom):
    mesh = isosurface(small_phantom.volume, choose_thresholds(small_phantom.volume).skin)
    write_ply(mesh, tmp_path / "m.ply", comments=["test"], vertex_scalars={"d": np.arange(len(mesh.vertices))})
    back = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(back.faces, mesh.faces)
    # float32 storage: 1e-4 mm at coordinates of a few hundred mm.
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-4)
    assert b"comment frame LPS, units mm" in (tmp_path / "m.ply").read_bytes()[:400]
    assert list(tmp_path.iterdir()) == [tmp_path / "m.ply"], "temporary file left behind"


def _vhf_volume(vhf_mha):
    from facerecon.volume.io import load_volume

    return load_volume(vhf_mha)


@pytest.mark.real_data
def test_vhf_surfaces(vhf_mha):
    vol = _vhf_volume(vhf_mha)
    surf = extract_surfaces(vol)
    th = surf.thresholds
    # The data notes put skin at about -400 HU and bone at about +400 HU on this series.
    assert -550 < th.skin < -350 and 300 < th.bone < 500
    assert surf.info["skin"]["pieces_kept"] == 1 and surf.info["skin"]["pieces_found"] > 10
    assert all(199_000 <= m.n_triangles <= 200_000 for m in (surf.skin, surf.skull))  # decimation target
    assert surf.info["skin"]["outward_normal_fraction"] > 0.97
    assert surf.info["skull"]["outward_normal_fraction"] > 0.97
    assert "under_mask" not in surf.info["skin"]  # a cadaver scanned without a mask: its skin as extracted
    # Its incisors' enamel reads above the metal level (79 mm3) but throws no streaks: no slice is changed.
    assert surf.info["metal_streaks"]["metal_found"] and not surf.info["metal_streaks"]["streaks_found"]
    # The head fills the field of view left-right and runs the whole height; skull is inside the skin.
    lo, hi = surf.skull.vertices.min(0), surf.skull.vertices.max(0)
    slo, shi = surf.skin.vertices.min(0), surf.skin.vertices.max(0)
    assert np.all(lo >= slo) and np.all(hi <= shi)
    assert 120 < hi[0] - lo[0] < 170  # skull breadth of an adult (mm)


@pytest.mark.real_data
def test_vhf_air_reading_minus_500(vhf_mha):
    """Re-calibrate the real series linearly so that air reads -500 and soft tissue stays: same surfaces."""
    vol = _vhf_volume(vhf_mha)
    ref = extract_surfaces(vol, target_triangles=100_000)
    gain = (SOFT_HU - (-500.0)) / (SOFT_HU - AIR_HU)
    shifted = vol.with_values((SOFT_HU + (vol.hu.astype(np.float32) - SOFT_HU) * gain).astype(np.float32))
    th = choose_thresholds(shifted)
    assert th.air_mode == pytest.approx(-500 + (ref.thresholds.air_mode - AIR_HU) * gain, abs=15)
    got = extract_surfaces(shifted, target_triangles=100_000)
    for name in ("skin", "skull"):
        a, b = getattr(ref, name), getattr(got, name)
        d = cKDTree(a.vertices).query(b.vertices)[0]
        # Same surface re-extracted at a proportionally moved level: vertices differ by decimation only
        # (median well under a voxel; the tail comes from thin structures decimated differently).
        assert np.median(d) < 0.5, f"{name}: median {np.median(d):.2f} mm"
        assert np.percentile(d, 95) < 1.5, f"{name}: p95 {np.percentile(d, 95):.2f} mm"
