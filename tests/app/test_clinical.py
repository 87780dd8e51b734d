"""A real radiotherapy planning CT (`rt-head-chus082`: mask, head holder, couch, bite block, 3 mm slices, scanned
down to the chest), fully automatic: the skull is cranium and mandible, the skin the patient's, the fit has no
folds for any build, and the evaluation works."""

from __future__ import annotations

import numpy as np
import pytest

from facerecon.fitting.reconstruct import folded
from facerecon.session import Case, TableChoice, steps


@pytest.fixture(scope="module")
def planning_case(shared_data):
    folder = shared_data / "rt-head-chus082" / "dicom"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    case = Case.open(folder, table=TableChoice(sex="F"))
    steps.detect(case)
    return case


def test_what_is_not_the_patient_is_left_out(planning_case):
    info = planning_case.surfaces.info
    body = info["body"]
    assert body["mask"]["found"] and body["mask"]["ml"] > 20  # the thermoplastic mask (~90 ml)
    assert body["other_wide_thin_ml"] > 500  # couch and holder shells
    assert body["neck"]["cut"] and body["neck"]["bone_below_ml"] > 200  # clavicles, shoulders, ribs, spine below
    # The skin of the head: no holder behind it (its base plate lies at y ~ 160-175 mm, the back of the head at
    # 127 mm) and nothing of the holder's side clamps (~220 mm apart) beside it; the head is 166 mm across.
    skin = planning_case.surfaces.skin.vertices
    head = skin[:, 2] > 0
    assert skin[head, 1].max() < 140 and np.ptp(skin[head, 0]) < 180
    # The mask's lattice taken off the skin where it is pressed on (forehead, nose, temples, chin; measured: 812 cm2
    # lowered by more than 0.5 mm, 90th percentile 1.1 mm in reach of the mask, at most its 3 mm).
    under = info["skin"]["under_mask"]
    assert under["applied"] and under["lowered_more_than_0.5mm_cm2"] > 300
    # The bite block (6 mm thick, 32 mm out of the lips) followed in between the lips and the skin closed over it:
    # the skin over it stands no further out than the lower lip's front (measured 1.1 mm in front of it: the cap
    # rounds over the 3 mm slices the block's edge lies in).
    (block,) = body["entering_objects"]["objects"]
    assert block["stands_out_mm"] > 20 and block["outside_ml"] > 0.5
    c = np.asarray(block["centre_lps_mm"])
    ahead = (np.abs(skin[:, 0] - c[0]) < 10) & (skin[:, 1] < c[1] + 40)

    def front(low: float, high: float) -> float:
        return float(skin[ahead & (skin[:, 2] > c[2] + low) & (skin[:, 2] < c[2] + high), 1].min())

    assert front(-15, -3) - front(-3, 3) < 1.5
    from facerecon.session.records import left_out

    told = left_out(info)  # what `extract` prints and the workstation shows after extracting
    assert "lattice taken off the skin" in told[0] and any("couch" in t for t in told)
    assert any("bite block" in t for t in told)
    assert 0.5 < under["lowered_mm"]["p90_in_zone"] < 2.0 and under["lowered_mm"]["max"] <= 3.0


def test_the_face_keeps_its_nose_under_the_mask(planning_case):
    """The mask pressed on the forehead, cheeks and chin joins the face's front to itself all round the head; the
    front (nose, lips) must still be the body's. The nose tip stands 34.5 mm in front of the reference nasion
    (measured; a nose projects 25-40 mm from nasion in adults); with the front lost it was the chin at 19.6 mm."""
    from facerecon.fitting.landmarks import read_markups
    from facerecon.resources import resource_path

    ref = read_markups(resource_path("references", "rt-head-chus082", "skull_landmarks.mrk.json"))
    n = ref.points_lps[ref.names.index("n")]
    skin = planning_case.surfaces.skin.vertices
    below = (np.abs(skin[:, 0] - n[0]) < 15) & (skin[:, 2] < n[2]) & (skin[:, 2] > n[2] - 60)
    tip = skin[below][np.argmin(skin[below, 1])]  # the most anterior point (LPS: -y is anterior)
    assert n[1] - tip[1] > 28 and 25 < n[2] - tip[2] < 50, tip
    assert planning_case.surfaces.info["body"]["features_ml"] > 50  # the front beyond the core's reach


def test_the_skull_is_cranium_and_mandible(planning_case):
    s = planning_case.surfaces
    skull, other = s.skull.vertices, s.other_bone.vertices
    extent = np.ptp(skull, axis=0)
    # An adult skull: ~140 mm wide, ~190 mm long, ~220 mm from vertex to menton. With the spine it was 383 mm tall
    # and, with the shoulders, 258 mm wide.
    assert extent[0] < 160 and extent[2] < 240, extent
    iso = s.info["skull"]["isolation"]
    assert 0.85 < iso["registration_scale"] < 1.15
    # The cervical spine went to the other bone: below the skull base, behind the mandible, in the midline.
    assert len(other) > 1000
    assert np.median(other[:, 2]) < np.percentile(skull[:, 2], 25)
    assert abs(np.median(other[:, 0]) - np.median(skull[:, 0])) < 15
    # The bone level comes from the head's soft tissue (+31 HU), not the scan's fat-and-couch mode (-110 HU).
    assert 300 < s.thresholds.bone < 500


def test_landmarks_are_placed_and_the_fit_has_no_folds_for_any_build(planning_case):
    undefined = [n for n, lm in planning_case.landmarks.items() if lm.status == "undefined"]
    assert len(undefined) <= 8, undefined  # the bite block opens the mouth: a, sd, id, spm2 may go
    for name in ("n", "g", "pog", "me", "go_L", "go_R", "zy_L", "zy_R", "or_L", "or_R"):
        assert planning_case.landmarks[name].status == "automatic", name
    for build in ("slender", "normal", "obese"):
        planning_case.set_table_choice(TableChoice(sex="F", build=build))
        result = steps.fit(planning_case)
        assert not folded(result.aligned_template, result.mesh).any(), build
        assert result.folds["triangles"] == 0


def test_the_fitted_face_keeps_its_nose_on_a_resorbed_maxilla(planning_case):
    """The edentulous maxilla is thin and folded at the A point: the skull normal averaged there pointed back into
    the head (115° from outward), the A point's skin target went behind the bone, and the nose tip built on it
    stood 5 mm behind the skin nasion. The depth ray now leaves the bone, and the fitted nose stands out of the
    face as the true one does (34.5 mm in front of the reference nasion; measured 32 mm with Rynn's rule)."""
    from facerecon.fitting.landmarks import read_markups
    from facerecon.resources import resource_path

    planning_case.set_table_choice(TableChoice(sex="F"))
    result = steps.fit(planning_case)
    frame = {k: np.asarray(v) for k, v in result.extra["head_frame"].items()}
    assert np.asarray(result.depths["a"]["normal"]) @ frame["anterior"] > 0.5, result.depths["a"]
    assert any(n.startswith("a: the skull normal ran back into bone") for n in result.notes), result.notes
    ref = read_markups(resource_path("references", "rt-head-chus082", "skull_landmarks.mrk.json"))
    n = ref.points_lps[ref.names.index("n")]
    tip = result.skin_targets.points_lps[result.skin_targets.names.index("prn")]
    assert (tip - n) @ frame["anterior"] > 25.0, tip


def test_depth_rays_look_out_of_the_face_where_the_skull_normal_does_not(planning_case):
    """On this skull the normal at the supramentale (its 5 mm take in the alveolar crest of a jaw held open)
    points up into the mouth, at both inferior malar points it faces the mouth, at the right suborbital point up
    into the orbit; the reference skull's directions, carried by the registration, are taken there and point out
    of the face. With perfect depths along them 80.6 % of the true face lies within 2.5 mm (65.0 % along the
    normals; the issue's goal is 75 %), with the normal-build table 56.1 % (53.1 %; goal 55 %), 0 folds."""
    import dataclasses

    planning_case.set_table_choice(TableChoice(sex="F"))
    fit0 = planning_case.fit_choice
    try:
        result = steps.fit(planning_case)
        replaced = {n.split(":")[0] for n in result.notes if "the reference's direction used" in n}
        assert {"b", "im_L", "im_R", "or_R"} <= replaced, result.notes
        frame = {k: np.asarray(v) for k, v in result.extra["head_frame"].items()}
        for name in ("b", "im_L", "im_R", "or_R"):
            assert np.asarray(result.depths[name]["normal"]) @ frame["anterior"] > 0.5, (name, result.depths[name])
        steps.evaluate(planning_case)
        assert planning_case.comparison.evaluation.metrics["truth_to_reconstruction"]["within_2_5mm_pct"] >= 55.0
        planning_case.set_fit_choice(dataclasses.replace(fit0, depths_from_ct=True))
        assert steps.fit(planning_case).folds["triangles"] == 0
        steps.evaluate(planning_case)
        assert planning_case.comparison.evaluation.metrics["truth_to_reconstruction"]["within_2_5mm_pct"] >= 75.0
    finally:
        planning_case.set_fit_choice(fit0)


def test_no_expression_drives_the_skin_into_this_skull(planning_case):
    """Every preset on the automatic fit keeps the skin out of the bone. The captures' mouth corners, carried onto
    a face whose lips a bite block holds forward, drove the upper lip's inner side up to 7 mm into the maxilla in
    the smile and disgust (22 and 37 vertices); that motion is now held back where the bone stops it (measured:
    43 and 41 vertices held back, none left inside), and both mouth corners still move (the smile: 17 mm)."""
    from facerecon.fitting.expressions import PRESETS, jacobians, shipped_expressions
    from facerecon.fitting.reconstruct import fitted_map
    from facerecon.session.records import case_globes, case_hinge, head_poser

    planning_case.set_table_choice(TableChoice(sex="F"))
    result = steps.fit(planning_case)
    warp, linear = fitted_map(result)
    poser = head_poser(planning_case, result.mesh, jacobians(warp, linear, result.aligned_template.vertices,
                                                             result.mesh.faces),
                       case_hinge(planning_case), case_globes(planning_case))  # fmt: skip
    assert poser.guard is not None
    ex = shipped_expressions(len(result.mesh.vertices))
    for name in PRESETS:
        bone = poser.pose(ex.shape_weights(name)).info.get("bone")
        assert bone is not None and bone["vertices_inside_bone"] == 0, (name, bone)
    smile = poser.pose(ex.shape_weights("smile")).vertices
    template_corners = [int(np.argmin(np.linalg.norm(result.mesh.vertices - result.skin_targets[n], axis=1)))
                        for n in ("ch_L", "ch_R")]  # fmt: skip
    moved = np.linalg.norm(smile[template_corners] - result.mesh.vertices[template_corners], axis=1)
    assert (moved >= 3.0).all(), moved


def test_the_evaluation_against_the_true_skin(planning_case):
    """The face region is built from this head's own landmarks (none estimated now that the front of the face is
    kept) and the reconstruction is compared with the skin the extraction found."""
    planning_case.set_table_choice(TableChoice(sex="F"))
    steps.fit(planning_case)
    steps.evaluate(planning_case)
    m = planning_case.comparison.evaluation.metrics
    assert m["face_region"]["estimated"] == [], m["face_region"]["estimated"]
    # Measured 58.6 % within 2.5 mm (the true skin to the reconstruction: 50.8 %); where the mask lies on the face
    # the true skin still carries it (up to its 2 mm thickness), which this figure includes.
    assert m["within_2_5mm_pct"] > 50


def test_the_held_out_reference_lies_on_this_skull_and_validates(planning_case, shared_data):
    """The reference landmarks placed by definition on this CT (`docs/references/rt-head-chus082`) are on the
    skull the extraction gives (the placement script snapped them to it: a changed extraction shows here first),
    and the file is a valid 3D Slicer markups file."""
    import json

    import jsonschema

    from facerecon.fitting.geometry import ClosestPoint
    from facerecon.fitting.landmarks import read_markups
    from facerecon.resources import resource_path

    path = resource_path("references", "rt-head-chus082", "skull_landmarks.mrk.json")
    schema = json.loads((shared_data / "formats" / "markups-schema-v1.0.3.json").read_text())
    jsonschema.validate(json.loads(path.read_text()), schema)
    ref = read_markups(path).defined()
    assert len(ref) >= 36  # 38 + 2 porions; the upper alveolar ridge (spm2) is lost, fe_L's rule finds no boss
    d, _, _ = ClosestPoint(planning_case.surfaces.skull).query(ref.points_lps)
    assert d.max() < 1.0, dict(zip(ref.names, d.round(2), strict=True))  # snapped to the same surface


def test_automatic_landmarks_on_a_head_the_reference_skull_was_not_built_from(planning_case):
    """The held-out figure: the shipped reference skull carries only the sample's landmarks. Measured 1.92 mm mean,
    1.38 median, 5.3 max over 34 landmarks (`facerecon bench`; 1.83, written here earlier, is no longer what the
    code gives: the A point is now 5.1 mm off, then not among the worst three): the issue's target (mean <= 2,
    max <= 6 mm) is met; the worst are both endocanthions (5.3, 5.1 mm), which keep the registration's point
    (their rule's point folds the fit) and say so with confidence 0.26-0.28, below the level that lists them for
    checking. The detector's rules and the reference follow the same written definitions, so this measures how well
    registration and rules find those constructions on an unseen head, not agreement with a human's placement. The
    bound on the mean leaves 0.08 mm: a regression of the midline or orbit rules fails it."""
    from facerecon.bench import landmark_errors
    from facerecon.fitting.autolandmarks import LOW_CONFIDENCE
    from facerecon.fitting.landmarks import read_markups
    from facerecon.resources import resource_path

    ref = read_markups(resource_path("references", "rt-head-chus082", "skull_landmarks.mrk.json"))
    det = planning_case.detection
    e = landmark_errors(det, ref)  # what `facerecon bench` reports
    assert e["compared"] >= 33
    assert e["mean_mm"] <= 2.0 and e["max_mm"] <= 6.0, e["errors_mm"]
    far = {n: x for n, x in e["errors_mm"].items() if x > 6.0}
    assert all(det.confidence[n] < LOW_CONFIDENCE for n in far), {n: det.confidence[n] for n in far}
    assert e["mean_mm_confidence_ge_0_5"] < e["mean_mm_confidence_lt_0_5"]  # confidence tells the worse ones


def test_the_other_way_round_the_incisors_are_found_in_the_ct(planning_case):
    """A reference skull built from this edentulous CT alone, tested on the dentate sample (the bench's
    `sample_held_out`): its infradentale, the resorbed crest, mapped behind the sample's lower incisors (15.4 mm
    from the sample's reference at their cemento-enamel junction, b 9.9 mm with it). The rule finds the enamel in
    the CT: id 3.7 mm, b 0.6 mm, mean 1.22 mm, max 5.2 mm (tr) over 35 landmarks, measured; the issue's target
    (mean <= 2, max <= 6 mm) now holds this way round too. Without the CT the registration's point stays."""
    from facerecon.bench import landmark_errors
    from facerecon.fitting.autolandmarks import atlas_from_reference, detect_landmarks
    from facerecon.fitting.landmarks import read_markups
    from facerecon.fitting.skull_atlas import load_atlas
    from facerecon.resources import resource_path

    sample = Case.open(resource_path("samples", "vhf", "vhf_head_1mm.mha"))
    skull = steps.extract(sample).skull
    ref = read_markups(resource_path("references", "rt-head-chus082", "skull_landmarks.mrk.json"))
    atlas = atlas_from_reference(load_atlas(), planning_case.surfaces.skull, ref,
                                 registration=planning_case.registration)  # fmt: skip
    sample_ref = read_markups(resource_path("samples", "vhf", "skull_landmarks.mrk.json"))
    det = detect_landmarks(skull, field_of_view=sample.field_of_view, atlas=atlas, volume=sample.volume)
    e = landmark_errors(det, sample_ref)
    assert e["errors_mm"]["id"] < 5.0 and e["errors_mm"]["b"] < 2.0, e["errors_mm"]
    assert e["mean_mm"] <= 2.0 and e["max_mm"] <= 6.0, e["worst"]
    assert "cemento-enamel junction" in det.reasons["id"]
    blind = landmark_errors(detect_landmarks(skull, field_of_view=sample.field_of_view, atlas=atlas), sample_ref)
    assert blind["errors_mm"]["id"] > 10.0  # the registration alone: behind the incisors
