"""The session layer: one case, its steps (reuse, staleness, cancel), and the case folder (save, load, crash)."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from facerecon import jobs
from facerecon.fitting.hints import load_guides
from facerecon.fitting.landmarks import read_markups
from facerecon.resources import resource_path
from facerecon.session import (
    Cancelled,
    CancelToken,
    Case,
    FaceReconError,
    TableChoice,
    load_case,
    save_case,
    steps,
)
from facerecon.session import folder as case_folder
from facerecon.session.case import Landmark

SAMPLE = resource_path("samples", "vhf")


# --- the case's own logic (no CT) ----------------------------------------------------------------------------
def test_edits_make_exactly_their_dependants_stale():
    case = Case()
    for product in ("surfaces", "detection", "reconstruction", "evaluation"):
        case.mark_made(product)
    case.surfaces = case.detection = case.reconstruction = case.comparison = object()  # stand-ins
    assert case.stale() == []
    case.place_landmark("g", [0.0, -90.0, 40.0])
    assert case.stale() == ["reconstruction", "evaluation"]
    assert case.landmarks["g"].status == "placed" and case.landmarks["g"].confidence is None
    case.mark_made("reconstruction")
    case.mark_made("evaluation")
    case.set_table_choice(TableChoice(build="obese"))
    assert case.stale() == ["reconstruction", "evaluation"]
    case.set_table_choice(TableChoice())  # chosen back before a refit: the fit is current again
    assert case.stale() == []
    case.set_truth("/elsewhere/other.mha")
    assert case.stale() == ["evaluation"]
    case.set_extract_choice(case.extract_choice.__class__(bone_hu=300.0))
    assert case.stale() == ["surfaces", "detection", "reconstruction", "evaluation"]


def test_landmark_fields_and_bad_edits():
    case = Case()
    assert list(case.landmarks)[:3] == ["tr", "g", "n"] and len(case.landmarks) == 38
    assert all(lm.status == "pending" for lm in case.landmarks.values())
    case.landmarks["pog"] = Landmark("pog", [1.0, 2.0, 3.0], "automatic", 0.2, "registration")
    assert case.low_confidence_landmarks() == ["pog"]
    with pytest.raises(FaceReconError, match="'zz' is not a skull landmark"):
        case.place_landmark("zz", [0, 0, 0])
    with pytest.raises(FaceReconError, match="position must be 3 finite numbers"):
        case.place_landmark("g", [0, np.nan, 0])
    with pytest.raises(FaceReconError, match="`exclude` names unknown landmarks: qq"):
        TableChoice(exclude=("qq",))
    case.clear_landmark("pog", undefined=True)
    assert case.landmarks["pog"].status == "undefined" and "pog" not in case.landmark_set()


def test_a_step_without_input_says_so():
    with pytest.raises(FaceReconError, match="no input CT"):
        steps.extract(Case())
    with pytest.raises(FaceReconError, match="no reconstruction"):
        steps.evaluate(Case(SAMPLE / "vhf_head_1mm.mha"))


# --- the steps on the bundled sample -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fitted() -> Case:
    """The sample with its reference landmarks and guides, fitted (extraction and fit once per module)."""
    case = Case.open(SAMPLE / "vhf_head_1mm.mha")
    case.set_landmark_set(read_markups(SAMPLE / "skull_landmarks.mrk.json"), {"kind": "file"})
    case.set_guides(load_guides(SAMPLE / "guides.json"), {"kind": "file", "path": "guides.json", "sha256": ""})
    steps.fit(case)
    return case


def test_the_chain_extracts_the_ct_once(fitted, monkeypatch):
    """fit and evaluate reuse the extraction: the true skin is the one the skull came with."""
    from facerecon.session import steps as steps_module

    calls = []
    real = steps_module.extract_surfaces
    monkeypatch.setattr(steps_module, "extract_surfaces", lambda *a, **k: calls.append(1) or real(*a, **k))
    comparison = steps.evaluate(fitted)
    assert calls == []
    assert comparison.truth_skin is fitted.surfaces.skin
    assert fitted.stale() == []
    # A bone level edit outdates everything; the next step extracts again (once).
    # A bone level edit outdates everything; chosen back, nothing is outdated.
    fitted.set_extract_choice(fitted.extract_choice.__class__(bone_hu=fitted.surfaces.thresholds.bone + 1.0))
    assert fitted.stale() == ["surfaces", "reconstruction", "evaluation"]  # no detection: the landmarks are a file
    fitted.set_extract_choice(fitted.extract_choice.__class__())
    assert fitted.stale() == []


def test_refit_after_a_landmark_moves_follows_it(fitted):
    before = fitted.reconstruction
    name = "pog"
    old = fitted.landmarks[name].point_lps.copy()
    moved = old + np.array([0.0, -3.0, 0.0])  # 3 mm forward (LPS: -P is anterior)
    result = steps.refit(fitted, name, moved)
    try:
        assert fitted.landmarks[name].status == "placed"
        assert "reconstruction" not in fitted.stale()  # the refit is the current fit (the comparison is not)
        k = before.pair_names.index(name)
        shift = result.pairs_target[k] - before.pairs_target[k]
        # The skin target moves with its skull point (along a normal averaged over 5 mm, so not exactly by it).
        assert np.linalg.norm(shift - (moved - old)) < 1.0
        assert result.mesh.vertices.shape == before.mesh.vertices.shape
        # The face follows: the vertex nearest the old target moves about as much; the back of the head stays.
        near = np.argmin(np.linalg.norm(before.mesh.vertices - before.pairs_target[k], axis=1))
        assert np.linalg.norm(result.mesh.vertices[near] - before.mesh.vertices[near]) > 1.5
        far = np.argmax(np.linalg.norm(before.mesh.vertices - before.pairs_target[k], axis=1))
        assert np.linalg.norm(result.mesh.vertices[far] - before.mesh.vertices[far]) < 0.2
        assert "refitted after: skull landmark pog moved" in result.notes[-1]
    finally:
        steps.refit(fitted, name, old)
    # Moved back: the refit returns the full fit's face (the same pairs, the same warp) to rounding.
    np.testing.assert_allclose(fitted.reconstruction.mesh.vertices, before.mesh.vertices, atol=1e-6)


def test_refit_after_a_guide_moves(fitted):
    before = fitted.reconstruction
    g = fitted.guides.points["nasal_aperture_L"].copy()
    steps.refit(fitted, guide="nasal_aperture_L", guide_point_lps=g + np.array([4.0, 0.0, 0.0]))
    try:
        al = fitted.reconstruction.skin_targets["al_L"]
        # The nose-width rule puts the wing 5 mm outside the aperture edge: it follows the 4 mm move outwards.
        assert 2.0 < al[0] - before.skin_targets["al_L"][0] < 6.0
        assert fitted.guides_source.get("edited") is True
    finally:
        steps.refit(fitted, guide="nasal_aperture_L", guide_point_lps=g)


def test_save_and_load_round_trip(fitted, tmp_path):
    steps.evaluate(fitted)
    hashes = save_case(fitted, tmp_path / "case")
    assert {"case.json", "skin.ply", "skull.ply", "skull_landmarks.mrk.json", "guides.json", "reconstruction.ply",
            "fit_state.npz", "metrics.json", "evaluation.npz"} <= {p.name for p in (tmp_path / "case").iterdir()}
    doc = json.loads((tmp_path / "case" / "case.json").read_text())
    assert doc["input"]["sha256"] == fitted.input_hash()["sha256"] and doc["files"] == hashes
    assert doc["table"]["version"]["name"] == "rhine1984" and doc["template"]["version"]
    assert not list((tmp_path / "case").glob(".*"))  # no temporary files left
    loaded = load_case(tmp_path / "case")
    assert loaded.volume is None  # the CT is read again only when a step needs it
    for name, lm in fitted.landmarks.items():
        other = loaded.landmarks[name]
        assert (other.status, other.confidence, other.reason) == (lm.status, lm.confidence, lm.reason)
        if lm.point_lps is not None:
            np.testing.assert_array_equal(other.point_lps, lm.point_lps)  # exact: JSON keeps float64
    r0, r1 = fitted.reconstruction, loaded.reconstruction
    assert np.abs(r1.mesh.vertices - r0.mesh.vertices).max() <= 1e-9
    np.testing.assert_array_equal(r1.mesh.faces, r0.mesh.faces)
    np.testing.assert_array_equal(loaded.surfaces.skull.vertices, fitted.surfaces.skull.vertices)
    np.testing.assert_array_equal(loaded.comparison.evaluation.recon_signed, fitted.comparison.evaluation.recon_signed)
    assert loaded.comparison.evaluation.metrics["within_2_5mm_pct"] == fitted.comparison.evaluation.metrics[
        "within_2_5mm_pct"]
    assert loaded.stale() == [] and loaded.table_choice == fitted.table_choice
    assert loaded.guides.points.keys() == fitted.guides.points.keys()
    # The registration that isolated the skull comes along (the workstation had made it again, ~4 s, on opening).
    assert "registration.npz" in hashes and loaded.registration is not None
    np.testing.assert_array_equal(loaded.registration.moved, fitted.registration.moved)
    assert loaded.registration.forward(loaded.registration.points[:5], 0).tolist() == \
        fitted.registration.forward(fitted.registration.points[:5], 0).tolist()
    # The loaded case refits like the saved one (the warp state came along).
    a = steps.refit(fitted, "g", fitted.landmarks["g"].point_lps + 1.0).mesh.vertices
    b = steps.refit(loaded, "g", loaded.landmarks["g"].point_lps + 1.0).mesh.vertices
    np.testing.assert_allclose(a, b, atol=1e-9)
    assert loaded.stale() == ["evaluation"]


def test_autosave_rewrites_only_what_changed_and_a_crash_keeps_the_last_edit(fitted, tmp_path, monkeypatch):
    folder = tmp_path / "case"
    save_case(fitted, folder)
    skin_mtime = (folder / "skin.ply").stat().st_mtime_ns
    fitted.place_landmark("n", fitted.landmarks["n"].point_lps + np.array([0.0, 0.0, 1.0]))
    registration_mtime = (folder / "registration.npz").stat().st_mtime_ns
    save_case(fitted, folder)
    assert (folder / "skin.ply").stat().st_mtime_ns == skin_mtime  # unchanged files are not rewritten
    assert (folder / "registration.npz").stat().st_mtime_ns == registration_mtime  # the same bytes when unchanged
    # A crash while saving the next edit: every file but case.json was renamed into place.
    edited = fitted.landmarks["n"].point_lps + np.array([0.0, 0.0, 2.0])
    fitted.place_landmark("n", edited)
    real = case_folder.atomic_write_bytes

    def dies_at_case_json(path, chunks):
        if Path(path).name == "case.json":
            raise KeyboardInterrupt  # the process is stopped here
        real(path, chunks)

    monkeypatch.setattr(case_folder, "atomic_write_bytes", dies_at_case_json)
    with pytest.raises(KeyboardInterrupt):
        save_case(fitted, folder)
    monkeypatch.undo()
    assert not list(folder.glob(".*"))
    loaded = load_case(folder)
    # The last edit survives (from the markups file, which Slicer rounds to 1e-5 mm); nothing else is lost.
    np.testing.assert_allclose(loaded.landmarks["n"].point_lps, edited, atol=1e-5)
    assert any("newer than case.json" in n for n in loaded.notes)
    assert loaded.surfaces is not None and loaded.reconstruction is not None


def test_damaged_case_folders_are_one_line(tmp_path):
    (tmp_path / "case.json").write_text("{not json")
    with pytest.raises(FaceReconError, match=r"case.json: not JSON"):
        load_case(tmp_path)
    (tmp_path / "case.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(FaceReconError, match=r"not a facerecon case"):
        load_case(tmp_path)


@pytest.mark.alone
def test_a_cancel_during_the_skull_registration_stops_within_a_second_and_writes_nothing(tmp_path):
    """The reference skull is registered while the skull is told from the other bone (the landmarks reuse it):
    a cancel there stops the `landmarks` job, and the case keeps neither surfaces nor landmarks."""
    case = Case.open(SAMPLE / "vhf_head_1mm.mha")
    token = CancelToken()
    seen: list[str] = []
    registering = threading.Event()

    def progress(fraction: float, message: str) -> None:
        seen.append(message)
        if "ICP" in message or "non-rigid" in message:
            registering.set()

    outcome: dict = {}

    def run() -> None:
        try:
            jobs.landmarks(case, tmp_path / "lm", progress=progress, cancel=token)
        except Cancelled as exc:
            outcome["cancelled"] = exc
        outcome["end"] = time.perf_counter()

    worker = threading.Thread(target=run)
    worker.start()
    assert registering.wait(60), "the registration never reported progress"
    time.sleep(0.3)  # well inside the registration (it takes seconds)
    token.cancel()
    asked = time.perf_counter()
    worker.join(10)
    assert "cancelled" in outcome, "the detection ran to its end"
    # The bound: the step returns within 1 s of the cancel (one ICP iteration is tens of ms here).
    assert outcome["end"] - asked < 1.0
    assert not (tmp_path / "lm").exists() or not any((tmp_path / "lm").iterdir())
    assert case.detection is None and all(lm.status == "pending" for lm in case.landmarks.values())
    assert case.surfaces is None


def test_the_face_model_choice_and_its_fit_survive_the_case_folder(fitted, tmp_path):
    """A case fitted with the face prior reopens with the prior chosen and its record (weights, noise), so the
    workstation shows the same fit without refitting."""
    default = fitted.fit_choice
    try:
        fitted.set_fit_choice(dataclasses.replace(default, face_model="ict"))
        steps.fit(fitted)
        save_case(fitted, tmp_path / "case")
        loaded = load_case(tmp_path / "case")
        assert loaded.fit_choice.face_model == "ict" and "reconstruction" not in loaded.stale()
        assert loaded.reconstruction.face_model == fitted.reconstruction.face_model
        assert len(loaded.reconstruction.face_model["weights"]) == 100
    finally:
        fitted.set_fit_choice(default)
        steps.fit(fitted)


def test_a_case_read_back_fits_along_the_directions_it_was_saved_with(fitted, tmp_path):
    """The reference skull's directions come from its registration, which a case folder keeps; one that has not
    (saved before it did, or the file gone) has the directions the fit had saved, and a fit on the case read back
    lays its depths along the very same ones."""
    saved = fitted.reference_directions()
    assert fitted.registration is not None and len(saved) >= 30
    save_case(fitted, tmp_path / "case")
    assert load_case(tmp_path / "case").reference_directions() == saved  # carried by the registration read back
    (tmp_path / "case" / "registration.npz").unlink()
    loaded = load_case(tmp_path / "case")
    assert loaded.registration is None and loaded.reference_directions() == saved
    again = steps.fit(loaded)
    for name, row in fitted.reconstruction.depths.items():
        np.testing.assert_allclose(again.depths[name]["normal"], row["normal"], atol=1e-5)
