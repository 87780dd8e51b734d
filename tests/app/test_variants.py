"""Scans as they come, derived from the bundled sample: tilted back 30°, 3 mm slices, a missing slice (a DICOM
series with one file gone), a field of view cutting the vault, one cutting the occiput. Each runs fully
automatically — extraction with the skull told from the spine, landmarks, fit, evaluation — and the landmarks stay
near the sample's reference (moved with the head where it was turned)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import ndimage

from facerecon.bench import turned_copy
from facerecon.fitting.landmarks import read_markups
from facerecon.fitting.reconstruct import folded
from facerecon.fitting.register import rotation_about
from facerecon.resources import resource_path
from facerecon.session import TableChoice
from facerecon.volume.dicom import write_dicom_series
from facerecon.volume.formats import write_metaimage
from facerecon.volume.io import load_volume
from facerecon.volume.surfaces import extract_surfaces

from .automatic import frankfort_pitch, run_automatic

SAMPLE = resource_path("samples", "vhf")
# Measured (mean / max landmark error, mm): tilted 1.8 / 5.4, 3 mm slices 1.55 / 6.7, missing slice 1.28 / 3.7,
# vault cut 2.68 / 13.2 (the cut vault leaves the registration less to hold on to: scale 0.967 against 0.996).
# Occiput cut (the back 25 mm of the skull out of the scan): 0.91 / 2.6.
LIMITS = {"tilted_30": (3.0, 8.0), "slices_3mm": (3.0, 8.0), "missing_slice": (3.0, 8.0), "vault_cut": (3.5, 15.0),
          "occiput_cut": (3.0, 8.0)}


def _variant(name: str, tmp):
    vol = load_volume(SAMPLE / "vhf_head_1mm.mha")
    if name == "tilted_30":
        turned, mapping = turned_copy(vol, rotation_about([1.0, 0.0, 0.0], 30.0))
        return write_metaimage(turned, tmp / "tilted.mha"), mapping
    if name == "slices_3mm":  # each new slice the mean of three, as a 3 mm reconstruction would give
        hu = ndimage.uniform_filter1d(vol.hu.astype(np.float32), 3, axis=0)[1::3]
        thick = dataclasses.replace(vol, hu=np.round(hu).astype(np.int16), spacing=vol.spacing * [1, 1, 3],
                                    origin=vol.origin + vol.direction @ [0.0, 0.0, vol.spacing[2]])  # fmt: skip
        return write_metaimage(thick, tmp / "thick.mha"), None
    if name == "missing_slice":
        files = write_dicom_series(vol, tmp / "series")
        files[100].unlink()
        return tmp / "series", None
    if name == "occiput_cut":  # the back 25 mm of the skull are not in the scan (rows run backwards, +y)
        assert vol.direction[1, 1] > 0
        back = extract_surfaces(vol).skull.vertices[:, 1].max() - 25.0
        rows = int((back - vol.origin[1]) / vol.spacing[1])
        return write_metaimage(dataclasses.replace(vol, hu=vol.hu[:, :rows]), tmp / "occiput.mha"), None
    cut = dataclasses.replace(vol, hu=vol.hu[:-60])  # the top 60 mm of the head are not in the scan
    return write_metaimage(cut, tmp / "cut.mha"), None


@pytest.fixture(scope="module", params=list(LIMITS))
def variant(request, tmp_path_factory):
    path, mapping = _variant(request.param, tmp_path_factory.mktemp(request.param))
    case = run_automatic(path, TableChoice(sex="F", exclude=("spm2", "sbm2", "ol")))
    return request.param, case, mapping or (lambda p: p)


def test_the_skull_is_told_from_the_spine(variant):
    _, case, _ = variant
    iso = case.surfaces.info["skull"]["isolation"]
    assert 0.9 < iso["registration_scale"] < 1.1 and iso["triangles_other"] > 10_000


def test_landmarks_stay_near_the_reference(variant):
    name, case, mapping = variant
    reference = read_markups(SAMPLE / "skull_landmarks.mrk.json")
    errors = [float(np.linalg.norm(case.landmarks[n].point_lps - mapping(reference[n][None])[0]))
              for n in reference.names if case.landmarks[n].point_lps is not None]  # fmt: skip
    mean_max, max_max = LIMITS[name]
    assert np.mean(errors) <= mean_max and np.max(errors) <= max_max, (np.mean(errors), np.max(errors))
    undefined = {n for n, lm in case.landmarks.items() if lm.status == "undefined"}
    assert undefined == ({"tr"} if name == "vault_cut" else set())


def test_the_orientation_is_found_and_reported(variant):
    """The head's pitch from the extraction's registration and from the detected Frankfort horizontal is the pitch
    of the reference's Frankfort horizontal (its porions and orbitales) moved with the head (+30 tilted)."""
    import json

    name, case, mapping = variant
    doc = json.loads((SAMPLE / "skull_landmarks.mrk.json").read_text())
    reference = read_markups(SAMPLE / "skull_landmarks.mrk.json")
    po = {k: mapping(np.array(v)[None])[0] for k, v in doc["facerecon"]["porion_lps"].items()}
    expected = frankfort_pitch(*(mapping(reference[f"or_{k}"][None])[0] for k in ("L", "R")), po["L"], po["R"])
    detected = case.detection.orientation["pitch_deg"]
    extracted = case.surfaces.info["skull"]["isolation"]["orientation"]["pitch_deg"]
    assert abs(detected - expected) < 2.0, (detected, expected)
    assert abs(extracted - expected) < 4.0, (extracted, expected)
    assert (abs(expected) > 25.0) == (name == "tilted_30")


def test_fit_has_no_folds_and_the_evaluation_runs(variant):
    name, case, _ = variant
    r = case.reconstruction
    assert not folded(r.aligned_template, r.mesh).any() and r.folds["triangles"] == 0
    m = case.comparison.evaluation.metrics
    assert m["within_2_5mm_pct"] > 5
    estimated = m["face_region"]["estimated"]
    assert (any(e.startswith("supraglabella") for e in estimated)) == (name == "vault_cut")
    if name == "missing_slice":
        assert any("resampled" in w for w in case.volume.meta["warnings"])
