"""Automatic skull landmarks: the registration pieces, accuracy on the sample, robustness, absent anatomy, CLI.

Tolerances. The sample's reference landmarks were placed by explicit rules (``scripts/place_vhf_landmarks.py``); the
reference skull's landmarks were mapped from them (``scripts/build_skull_atlas.py``), so on the sample itself the
registration-only landmarks are in-sample: the issue's bar (mean <= 3 mm, none > 8 mm) is checked, and the
robustness tests carry the weight. There the sample is rotated, resampled or re-calibrated, and the landmarks must
move with it: mean <= 3 mm and every landmark within 8 mm, except that on a 2 mm grid a landmark may miss by more
only if it says so (confidence < 0.3) -- thin bone (the edentulous alveolar ridge) fades at that voxel size.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facerecon.bench import coarser_copy, turned_copy
from facerecon.cli import main
from facerecon.fitting.autolandmarks import DetectOptions, FieldOfView, detect_landmarks, gonial_angle
from facerecon.fitting.landmarks import LandmarkError, read_markups, skull_landmark_ids
from facerecon.fitting.register import (
    Similarity,
    nonrigid,
    rotation_about,
    similarity_icp,
    subsample,
    symmetry_plane,
)
from facerecon.fitting.skull_atlas import CRANIUM, MANDIBLE, MANDIBLE_LANDMARKS, load_atlas
from facerecon.resources import resource_path
from facerecon.volume.io import load_volume
from facerecon.volume.mesh import Mesh
from facerecon.volume.surfaces import extract_surfaces

SAMPLE = resource_path("samples", "vhf")


@pytest.fixture(scope="module")
def atlas():
    return load_atlas()


@pytest.fixture(scope="module")
def cranium_points(atlas):
    v, n = atlas.mesh.vertices, atlas.mesh.vertex_normals()
    idx = subsample(v, 5.0)
    keep = atlas.part[idx] == CRANIUM
    return v[idx][keep], n[idx][keep]


# ---------------------------------------------------------------------------------------------------------------
# Registration pieces on the reference skull itself (known answers)
# ---------------------------------------------------------------------------------------------------------------
def test_symmetry_plane_of_a_turned_skull(cranium_points):
    pts, _ = cranium_points
    R = rotation_about([0.2, 0.3, 1.0], 17.0)
    moved = pts @ R.T + np.array([12.0, -30.0, 5.0])
    plane = symmetry_plane(moved, guess_normal=(1.0, 0.0, 0.0))
    expected = R @ np.array([1.0, 0.0, 0.0])
    # The reference skull is symmetric to ~1-2 mm: its plane comes back within a degree ...
    assert np.degrees(np.arccos(abs(plane["normal"] @ expected))) < 1.0
    # ... and at the right place: mirrored in it, the skull lands on itself (median gap under the 5 mm spacing).
    n, d = plane["normal"], plane["d"]
    mirrored = moved - 2.0 * ((moved @ n) - d)[:, None] * n
    assert np.median(cKDTree(moved).query(mirrored)[0]) < 2.5


def test_similarity_icp_recovers_a_known_pose(cranium_points):
    pts, nrm = cranium_points
    truth = Similarity(1.08, rotation_about([1.0, 0.2, 0.0], 12.0), np.array([5.0, -8.0, 20.0]))
    dst, dst_n = truth.apply(pts), truth.apply_vectors(nrm)
    S, info = similarity_icp(pts, nrm, dst, dst_n, init=Similarity(), max_dist=40.0, iterations=80)
    err = np.linalg.norm(S.apply(pts) - dst, axis=1)
    # Exact copies: the pose comes back to well under the 5 mm sample spacing.
    assert err.max() < 0.5 and S.scale == pytest.approx(1.08, abs=0.005)


def test_nonrigid_follows_a_smooth_bulge(cranium_points):
    pts, nrm = cranium_points
    centre = pts.mean(0) + np.array([0.0, -60.0, 20.0])  # the forehead
    bulge = 6.0 * np.exp(-((pts - centre) ** 2).sum(1) / (2 * 30.0**2))
    dst = pts + bulge[:, None] * nrm
    moved, info = nonrigid(pts, nrm, dst, nrm)
    # Before: up to 6 mm apart; after: the surfaces agree to a fraction of the sample spacing where it bulged.
    near = bulge > 2.0
    assert np.median(info["residual_mm"][near]) < 1.0
    assert np.median(np.linalg.norm(moved - dst, axis=1)[near]) < 2.0


def test_the_gonial_angle_point_follows_the_tangents_smoothly():
    """The constructed gonion of a side view whose angle is a flat stretch between two corners (a chamfer): the
    bisector from the tangents' intersection meets the chamfer's middle, and a 2 degree turn of the view moves it
    by well under a millimetre (the outline point farthest along the bisector's direction would jump from one end
    of the 9 mm chamfer to the other)."""
    ramus = np.stack([np.zeros(40), np.linspace(-10.0, 30.0, 40)], 1)  # posterior border, y = 0, up to the condyle
    border = np.stack([np.linspace(10.0, 70.0, 60), np.linspace(-20.0, -30.0, 60)], 1)  # down to menton
    chamfer = np.stack([np.linspace(0.0, 10.0, 12), np.linspace(-10.0, -20.0, 12)], 1)
    inside = np.stack(np.meshgrid(np.linspace(5, 60, 12), np.linspace(-12, 25, 10)), -1).reshape(-1, 2)
    view = np.vstack([ramus, border, chamfer, inside])
    menton = np.array([70.0, -30.0])
    point, angle = gonial_angle(view, menton)
    # Tangents x = 0 and the border line meet at (0, -18.3); the bisector from there meets the chamfer at
    # (4.5, -14.5), near its middle; the angle between the tangents is 90 + atan(1/6) = 99.5 degrees.
    assert np.linalg.norm(point - [4.51, -14.51]) < 0.3, point
    assert abs(angle - 99.5) < 0.5
    for deg in (-2.0, 2.0):
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        R = np.array([[c, -s], [s, c]])
        turned, _ = gonial_angle(view @ R.T, R @ menton)
        assert np.linalg.norm(turned - R @ point) < 0.8, (deg, turned, R @ point)


def test_field_of_view():
    fov = FieldOfView(np.diag([2.0, 2.0, 3.0, 1.0]), (50, 40, 30))
    pts = np.array([[50.0, 40.0, 45.0], [2.0, 40.0, 45.0], [50.0, 40.0, 86.0]])
    assert fov.inside(pts).tolist() == [True, False, False]


# ---------------------------------------------------------------------------------------------------------------
# The sample: accuracy and robustness
# ---------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample():
    volume = load_volume(SAMPLE / "vhf_head_1mm.mha")
    return volume, read_markups(SAMPLE / "skull_landmarks.mrk.json")


def _errors(volume, reference, mapping=lambda p: p):
    skull = extract_surfaces(volume).skull
    det = detect_landmarks(skull, field_of_view=FieldOfView.of(volume))
    errors = {}
    for name in skull_landmark_ids():
        assert name in det.landmarks, f"{name}: {det.reasons[name]}"
        errors[name] = float(np.linalg.norm(det.landmarks[name] - mapping(reference[name][None])[0]))
    return det, errors


@pytest.fixture(scope="module")
def on_sample(sample):
    volume, reference = sample
    return _errors(volume, reference)


def test_accuracy_against_the_sample_reference(on_sample):
    det, errors = on_sample
    e = np.array(list(errors.values()))
    assert e.mean() <= 3.0, errors
    assert e.max() <= 8.0, {k: round(v, 1) for k, v in errors.items() if v > 8.0}
    # Every landmark says how it was found; confidences are fractions.
    assert all(det.reasons[n] for n in errors) and all(0.0 <= det.confidence[n] <= 1.0 for n in errors)
    # The sample lies close to the Frankfort horizontal in the scanner (porions and orbitales within a few mm).
    assert abs(det.orientation["pitch_deg"]) < 5 and abs(det.orientation["roll_deg"]) < 3


def test_automatic_guides_on_the_sample(on_sample, sample):
    det, _ = on_sample
    _, reference = sample
    guides = json.loads((SAMPLE / "guides.json").read_text())["points"]
    # The aperture is measured on this skull; its width within 3 mm of the reference's (about 28 mm).
    width = np.linalg.norm(det.guides["nasal_aperture_L"] - det.guides["nasal_aperture_R"])
    ref_width = np.linalg.norm(np.subtract(guides["nasal_aperture_L"], guides["nasal_aperture_R"]))
    assert abs(width - ref_width) < 3.0, (width, ref_width)
    assert "measured" in det.guide_notes["nasal_aperture"] or "piriform" in det.guide_notes["nasal_aperture"]


@pytest.mark.parametrize("turn", [("pitch +20", [1, 0, 0], 20.0), ("pitch -20", [1, 0, 0], -20.0),
                                  ("yaw 15 + roll -15", None, None)], ids=lambda t: t[0])  # fmt: skip
def test_landmarks_move_with_a_turned_head(sample, turn):
    volume, reference = sample
    label, axis, angle = turn
    R = rotation_about(axis, angle) if axis else rotation_about([0, 0, 1], 15.0) @ rotation_about([0, 1, 0], -15.0)
    turned, mapping = turned_copy(volume, R)
    det, errors = _errors(turned, reference, mapping)
    e = np.array(list(errors.values()))
    assert e.mean() <= 3.0 and e.max() <= 8.0, (label, {k: round(v, 1) for k, v in errors.items() if v > 5})
    # The reported orientation is the turn: the head's superior axis is the turned scanner z within 3 degrees.
    superior = np.array(det.orientation["rotation_scanner_to_head"])[2]
    assert np.degrees(np.arccos(np.clip(superior @ (R @ [0.0, 0.0, 1.0]), -1, 1))) < 3.0


def test_landmarks_survive_resampling_and_recalibration(sample):
    volume, reference = sample
    # 2 mm voxels, as a coarser scanner would give them (box-averaged, then resampled).
    coarse = coarser_copy(volume, 2.0)
    det, errors = _errors(coarse, reference)
    e = np.array(list(errors.values()))
    assert e.mean() <= 3.0
    assert all(errors[n] <= 8.0 or det.confidence[n] < 0.3 for n in errors), \
        {n: (round(errors[n], 1), det.confidence[n]) for n in errors if errors[n] > 8.0}
    # Air reading -500 instead of -1000 (soft tissue unchanged, the scale stretched alike): the same landmarks.
    gain = (40.0 + 500.0) / (40.0 + 1000.0)
    recal = volume.with_values((40.0 + (volume.hu.astype(np.float32) - 40.0) * gain).astype(np.float32))
    _, errors = _errors(recal, reference)
    assert np.mean(list(errors.values())) <= 3.0 and max(errors.values()) <= 8.0


# ---------------------------------------------------------------------------------------------------------------
# Absent anatomy and the command line
# ---------------------------------------------------------------------------------------------------------------
def test_a_scan_without_the_vault_leaves_its_landmarks_undefined(shared_data):
    volume = load_volume(shared_data / "headsq-quarter" / "headsq_quarter_approxHU.mha")
    skull = extract_surfaces(volume).skull
    det = detect_landmarks(skull, field_of_view=FieldOfView.of(volume))
    undefined = {n for n, s in zip(det.landmarks.names, det.landmarks.status, strict=True) if s == "undefined"}
    # The scan stops just above the brows: the hairline point and the frontal bosses are cut off, never invented.
    assert {"tr", "fe_L", "fe_R"} <= undefined
    assert "field of view" in det.reasons["tr"]
    # The face is there: the midline and the jaw are placed.
    assert {"g", "a", "sd", "pog", "me", "go_L", "go_R", "zy_L", "zy_R"}.isdisjoint(undefined)


def test_without_orientation_the_half_turns_are_tried(sample):
    """A raw volume whose axes are unknown may be upside down: the detector then tries the half-turns."""
    volume, reference = sample
    flipped, mapping = turned_copy(volume, rotation_about([0.0, 1.0, 0.0], 180.0))
    skull = extract_surfaces(flipped).skull
    det = detect_landmarks(skull, options=DetectOptions(axes_known=False))
    e = [np.linalg.norm(det.landmarks[n] - mapping(reference[n][None])[0]) for n in ("g", "n", "pog", "me")]
    # The turn is 180 degrees about the anterior-posterior axis: x and z flip.
    assert max(e) < 8.0 and det.info["registration"]["start"]["axis_flips"] == [-1.0, 1.0, -1.0]
    # On a whole 1 mm skull the right half-turn wins clearly, so the confidences are not marked down.
    assert "unknown in the file" in det.orientation["axes"] and "ambiguous" not in det.orientation["axes"]


def test_landmarks_command(tmp_path, shared_data, capsys):
    import jsonschema

    ex = tmp_path / "extract"
    assert main(["extract", str(shared_data / "headsq-quarter" / "headsq_quarter_approxHU.mha"), "--out", str(ex),
                 "--no-preview"]) == 0  # fmt: skip
    # The extraction's registration is kept with the skull it isolated, and the landmarks use it (as `landmarks`
    # on the CT itself does) instead of registering again; a file that is not the one extract.json describes is
    # not used, and not an error.
    from facerecon.session.folder import case_from_extract_folder

    kept = case_from_extract_folder(ex)[0].registration
    assert kept is not None and kept.info["made_on"]["skull_sha256"] != kept.info["made_on"]["reference_sha256"]
    out = tmp_path / "lm"
    assert main(["landmarks", str(ex), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert json.loads((out / "landmarks.json").read_text())["registration"]["made_on"] == kept.info["made_on"]
    assert "undefined (not in the scan): tr" in printed
    schema = json.loads((shared_data / "formats" / "markups-schema-v1.0.3.json").read_text())
    doc = json.loads((out / "skull_landmarks.mrk.json").read_text())
    jsonschema.validate(doc, schema)
    points = {p["label"]: p for p in doc["markups"][0]["controlPoints"]}
    assert set(points) == set(skull_landmark_ids())
    assert points["tr"]["positionStatus"] == "undefined" and points["g"]["positionStatus"] == "defined"
    assert "confidence" in points["g"]["description"] and doc["markups"][0]["coordinateSystem"] == "LPS"
    record = json.loads((out / "landmarks.json").read_text())
    assert record["atlas"]["version"].startswith("skull-template") and len(record["input"]["sha256"]) == 64
    assert set(record["landmarks"]) == set(skull_landmark_ids()) and "rotation_scanner_to_head" in record["orientation"]
    assert (out / "landmarks.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (ex / "registration.npz").write_bytes(b"not a registration")
    assert case_from_extract_folder(ex)[0].registration is None
    # A folder that is neither a CT nor an extract folder: one line, nothing written.
    bad = tmp_path / "empty"
    bad.mkdir()
    capsys.readouterr()
    assert main(["landmarks", str(bad), "--out", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("facerecon: error: ") and str(bad) in err[0], err
    assert not (tmp_path / "nothing").exists()


def test_missing_parts_are_undefined_or_refused(atlas):
    """Bone missing inside the scanned box: a skull without its mandible gets no mandible landmarks (the reference
    mandible would otherwise settle on the maxilla and look well fitted); a mandible alone is refused."""
    faces = atlas.mesh.faces
    no_jaw = Mesh(atlas.mesh.vertices, faces[(atlas.part[faces] == CRANIUM).all(1)])
    det = detect_landmarks(no_jaw, atlas=atlas)
    undefined = {n for n, s in zip(det.landmarks.names, det.landmarks.status, strict=True) if s == "undefined"}
    assert undefined == set(MANDIBLE_LANDMARKS) & set(skull_landmark_ids())
    assert "no mandible" in det.reasons["pog"] and "lower_cej" not in det.guides
    # The cranium is all there: the landmarks no rule refines are placed where the reference has them (measured
    # <= 1.9 mm); those the rules construct (orbit margins, porion and what hangs on it, the midline) follow this
    # skull's own anatomy, which is not the sample's: they land up to ~9 mm from where the sample's placements were
    # mapped onto it (measured: sci_L 8.6 mm, mp_R 5.9, zy_L 4.8, g 4.2, sd 2.7), but on the same structure. (On
    # this skull, which has teeth and a bony septum close behind the aperture, the midline maxilla's rules do not
    # apply: their points are far from the registration's, and the registration's are kept.)
    err = [np.linalg.norm(det.landmarks[n] - atlas.landmarks[n])
           for n in ("fe_L", "fe_R", "en_L", "en_R", "spm2_L", "spm2_R")]  # fmt: skip
    assert max(err) < 2.0
    err = [np.linalg.norm(det.landmarks[n] - atlas.landmarks[n])
           for n in ("or_L", "sg_R", "mp_R", "lo_R", "sci_L", "zy_L", "g", "n", "sd", "a", "na", "tr")]  # fmt: skip
    assert max(err) < 10.0
    jaw_only = Mesh(atlas.mesh.vertices, faces[(atlas.part[faces] == MANDIBLE).all(1)])
    with pytest.raises(LandmarkError, match="does not fit|no cranium"):
        detect_landmarks(jaw_only, atlas=atlas)


@pytest.mark.parametrize("teeth", [True, False])
def test_infradentale_is_the_enamel_s_lower_end_or_the_crest(teeth):
    """A block of bone 20 mm tall standing for the symphysis, its front face the midline profile: with enamel
    (2300 HU) in its top 8 mm, infradentale is where the enamel ends going up (12 mm above its base, within the
    profile's 0.25 mm step and the CT's 1 mm voxels); without, the crest, its top."""
    import trimesh

    from facerecon.fitting.autolandmarks import _infradentale, _Surface
    from facerecon.fitting.frame import HeadFrame
    from facerecon.fitting.geometry import RayCaster
    from facerecon.volume import Volume
    from facerecon.volume.mesh import Mesh

    frame = HeadFrame(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), np.array([0, 0, 1.0]))
    box = trimesh.creation.box(extents=(20.0, 8.0, 20.0))
    block = Mesh(frame.point(box.vertices + np.array([0.0, -4.0, 10.0])), np.asarray(box.faces))  # front at y_h 0
    ii, jj, kk = np.meshgrid(np.arange(-15, 16), np.arange(-5, 15), np.arange(-5, 26), indexing="ij")
    lps = np.stack([ii, jj, kk], -1).astype(float)
    h = frame.coords(lps.reshape(-1, 3)).reshape(lps.shape)
    inside = (np.abs(h[..., 0]) < 10) & (h[..., 1] < 0) & (h[..., 1] > -8) & (h[..., 2] > 0) & (h[..., 2] < 20)
    hu = np.where(inside, np.where(teeth & (h[..., 2] > 12.0), 2300, 1000), -50).astype(np.int16)
    volume = Volume(hu=np.ascontiguousarray(hu.transpose(2, 1, 0)), spacing=np.ones(3),
                    origin=np.array([-15.0, -5.0, -5.0]), direction=np.eye(3))  # fmt: skip
    p, quality, why = _infradentale(_Surface(block, frame, RayCaster(block)), volume, np.array([0.0, 0.0, -2.0]))
    z = frame.coords(p[None])[0, 2]
    if teeth:
        assert abs(z - 12.0) < 1.0 and "cemento-enamel junction" in why, (z, why)
    else:
        assert abs(z - 20.0) < 0.5 and quality == 1.0 and "crest" in why, (z, why)
