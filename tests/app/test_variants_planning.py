"""Scans as they come, derived from the real planning CT `rt-head-chus082` (mask, bite block, 3 mm slices, scanned
down to the chest): tilted back 30°, a missing slice (the DICOM series with one file gone), a field of view cutting
23 mm off the vault. Each runs fully automatically — extraction with the skull told from the spine, landmarks,
fit, evaluation — the landmarks stay near this CT's reference (placed by definition, moved with the head where it
was turned) or say by their confidence that they may not, and the orientation found is the one the reference's
Frankfort horizontal gives."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pydicom
import pytest

from facerecon.bench import landmark_errors, turned_copy
from facerecon.fitting.autolandmarks import LOW_CONFIDENCE
from facerecon.fitting.landmarks import read_markups
from facerecon.fitting.reconstruct import folded
from facerecon.fitting.register import rotation_about
from facerecon.resources import resource_path
from facerecon.session import TableChoice
from facerecon.volume.formats import write_metaimage
from facerecon.volume.io import load_volume

from .automatic import frankfort_pitch, run_automatic

REFERENCE = resource_path("references", "rt-head-chus082", "skull_landmarks.mrk.json")
# Measured (mean / max landmark error, mm): tilted 2.07 / 6.2 (id, confidence 0.29), missing slice 1.78 / 5.6,
# vault cut 1.94 / 12.5 (sbm2_L, confidence 0.19: the lower molar station, with the vault's registration cue gone);
# the CT as scanned 1.92 / 5.3 (test_clinical.py).
VARIANTS = ("tilted_30", "missing_slice", "vault_cut")


def _variant(name: str, folder, tmp):
    if name == "missing_slice":  # one file near the orbits gone: the series has a 6 mm step there
        series = tmp / "series"
        shutil.copytree(folder, series)
        files = sorted(p for p in series.iterdir() if p.is_file())
        z = [float(pydicom.dcmread(p, stop_before_pixels=True).ImagePositionPatient[2]) for p in files]
        files[int(np.argmin(np.abs(np.array(z) - 40.0)))].unlink()
        return series, None
    vol = load_volume(folder)
    if name == "tilted_30":
        turned, mapping = turned_copy(vol, rotation_about([1.0, 0.0, 0.0], 30.0))
        return write_metaimage(turned, tmp / "tilted.mha"), mapping
    # The top 40 mm of the scan are not in it: 17 mm of air and 23 mm of the vault (slices run upwards here).
    assert vol.direction[2, 2] > 0
    n = int(round(40.0 / vol.spacing[2]))
    return write_metaimage(dataclasses.replace(vol, hu=vol.hu[:-n]), tmp / "cut.mha"), None


@pytest.fixture(scope="module", params=VARIANTS)
def variant(request, shared_data, tmp_path_factory):
    folder = shared_data / "rt-head-chus082" / "dicom"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    path, mapping = _variant(request.param, folder, tmp_path_factory.mktemp(request.param))
    return request.param, run_automatic(path, TableChoice(sex="F")), mapping or (lambda p: p)


def test_the_skull_is_told_from_the_spine(variant):
    _, case, _ = variant
    iso = case.surfaces.info["skull"]["isolation"]
    assert 0.9 < iso["registration_scale"] < 1.05 and iso["triangles_other"] > 10_000
    assert np.ptp(case.surfaces.skull.vertices, axis=0)[0] < 160  # an adult skull's width, no shoulders


def test_landmarks_stay_near_the_reference_or_say_they_may_not(variant):
    name, case, mapping = variant
    e = landmark_errors(case.detection, read_markups(REFERENCE), mapping)
    assert e["compared"] >= 25 and e["mean_mm"] <= 2.5, e["errors_mm"]
    far = [n for n, x in e["errors_mm"].items() if x > 6.0]
    assert all(case.detection.confidence[n] < LOW_CONFIDENCE for n in far), {n: e["errors_mm"][n] for n in far}
    undefined = {n for n, lm in case.landmarks.items() if lm.status == "undefined"}
    assert ("tr" in undefined) == (name == "vault_cut")


def test_the_orientation_is_found_and_reported(variant):
    """The head's pitch against the scanner, from the extraction's registration and from the detected Frankfort
    horizontal, is the pitch of the reference's Frankfort horizontal (porions and orbitales placed by definition)
    moved with the head: -5.0 degrees in the CT as scanned, +25.0 tilted (the registration alone: -7.4 and +22.8)."""
    _, case, mapping = variant
    ref = read_markups(REFERENCE)
    expected = frankfort_pitch(*(mapping(ref[n][None])[0] for n in ("or_L", "or_R", "po_L", "po_R")))
    detected = case.detection.orientation["pitch_deg"]
    extracted = case.surfaces.info["skull"]["isolation"]["orientation"]["pitch_deg"]
    assert abs(detected - expected) < 2.0, (detected, expected)
    assert abs(extracted - expected) < 4.0, (extracted, expected)  # the reference skull's own FH, registered


def test_the_fit_has_no_folds_and_the_evaluation_runs(variant):
    name, case, _ = variant
    r = case.reconstruction
    assert not folded(r.aligned_template, r.mesh).any() and r.folds["triangles"] == 0
    m = case.comparison.evaluation.metrics
    assert m["within_2_5mm_pct"] > 35  # measured 42-55 % (the true skin keeps the mask where it lies on the face)
    assert any(e.startswith("supraglabella") for e in m["face_region"]["estimated"]) == (name == "vault_cut")
    if name == "missing_slice":
        assert any("resampled" in w for w in case.volume.meta["warnings"])
