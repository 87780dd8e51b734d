"""`facerecon reconstruct` end to end on the bundled sample with its reference landmarks and guides."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from facerecon.cli import main
from facerecon.fitting.geometry import ClosestPoint
from facerecon.fitting.hints import load_guides
from facerecon.fitting.landmarks import read_markups
from facerecon.fitting.reconstruct import (
    HULL_INSIDE_MM,
    ReconstructionError,
    ReconstructOptions,
    SkullContext,
    fitted_map,
    reconstruct,
    rewarp,
)
from facerecon.fitting.tables import load_table
from facerecon.fitting.template import load_template
from facerecon.resources import resource_path
from facerecon.volume.io import load_volume
from facerecon.volume.mesh import read_ply
from facerecon.volume.surfaces import extract_surfaces

SAMPLE = resource_path("samples", "vhf")


@pytest.fixture(scope="module")
def sample_fit():
    volume = load_volume(SAMPLE / "vhf_head_1mm.mha")
    surfaces = extract_surfaces(volume)
    ctx = SkullContext(surfaces.skull, volume=volume, bone_level=surfaces.thresholds.bone)
    return {
        "surfaces": surfaces,
        "ctx": ctx,
        "landmarks": read_markups(SAMPLE / "skull_landmarks.mrk.json"),
        "guides": load_guides(SAMPLE / "guides.json"),
        "template": load_template(),
        "table": load_table("rhine1984"),
    }


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("recon")
    rc = main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), "--sex", "F",
               "--landmarks", str(SAMPLE / "skull_landmarks.mrk.json"),
               "--guides", str(SAMPLE / "guides.json"), "--face-model", "ict", "--expression", "smile"])  # fmt: skip
    assert rc == 0
    return out, json.loads((out / "reconstruction.json").read_text())


def test_outputs_and_record(cli_run):
    out, record = cli_run
    names = {p.name for p in out.iterdir()}
    assert {"reconstruction.ply", "reconstruction.obj", "skull_landmarks.mrk.json", "skin_targets.mrk.json",
            "reconstruction.json", "preview.png"} <= names  # fmt: skip
    template = load_template()
    mesh = read_ply(out / "reconstruction.ply")
    np.testing.assert_array_equal(mesh.faces, template.mesh.faces)  # the template's topology and vertex order
    for key in ("input", "landmarks_file", "parameters", "table", "template", "depths", "extra_landmarks",
                "skin_skull", "versus_true_skin", "timings_s", "environment"):  # fmt: skip
        assert key in record, key
    assert len(record["input"]["sha256"]) == 64 and record["landmarks_file"]["automatic"] is False
    assert record["table"]["name"] == "rhine1984" and record["parameters"]["sex"] == "F"
    assert record["extra_landmarks"]["count"] >= 10
    # en, ex and mp have no Rhine value: their explicit fallbacks are reported
    assert any(n.startswith("en_L: fallback") for n in record["notes"])
    # The face prior (`--face-model ict`) records its weights, its noise per group of targets and how that was
    # chosen.
    fm = record["face_model"]
    assert record["parameters"]["face_model"] == "ict" and fm["model"] == "ict" and len(fm["weights"]) == 100
    assert fm["regularisation"].startswith("noise SD per group of targets by maximum evidence")
    assert set(fm["sigma_mm"]) == {"landmarks", "extra"} and min(fm["sigma_mm"].values()) > 0
    assert fm["model_version"] == "ict-identity-1.0" and len(fm["model_source_sha256"]) == 64


def test_the_face_prior_reshapes_the_head_between_the_landmarks_and_can_be_switched_off(sample_fit):
    """`--face-model none` (the default) is the template's own shape bent by the warp; `ict` morphs it by the
    identity modes first: the face between the landmarks differs, and neither folds."""
    f = sample_fit
    assert ReconstructOptions().face_model == "none"
    fits = {m: reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], ReconstructOptions(face_model=m),
                           f["guides"]) for m in ("none", "ict")}  # fmt: skip
    assert fits["none"].face_model == {"model": "none"}
    prior = fits["ict"].face_model
    assert np.linalg.norm(prior["weights"]) > 0.5 and prior["converged"]
    moved = np.linalg.norm(fits["ict"].mesh.vertices - fits["none"].mesh.vertices, axis=1)
    face = f["template"].region_mask("face", "nose", "lips")
    # Millimetres apart between the landmarks (measured: median 1.1, max 9 mm on the face).
    assert np.median(moved[face]) > 0.3 and moved[face].max() > 3.0, (np.median(moved[face]), moved[face].max())
    assert all(r.folds["triangles"] == 0 for r in fits.values())
    with pytest.raises(ReconstructionError, match="`face_model` must be one of ict, none"):
        reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], ReconstructOptions(face_model="bfm"))


def test_expressions_are_written_beside_the_head_and_pose_makes_them_again(cli_run, tmp_path, capsys):
    """`reconstruct --expression smile` writes reconstruction_smile.ply in reconstruction.ply's vertex order;
    `facerecon pose` makes the same head again from the folder alone (no refit) and adds others."""
    import shutil

    from facerecon.volume.mesh import read_ply_vertex_property

    out, record = cli_run
    head, smile = read_ply(out / "reconstruction.ply"), read_ply(out / "reconstruction_smile.ply")
    assert np.array_equal(head.faces, smile.faces) and head.vertices.shape == smile.vertices.shape
    assert np.array_equal(read_ply_vertex_property(out / "reconstruction_smile.ply", "region"),
                          read_ply_vertex_property(out / "reconstruction.ply", "region"))  # fmt: skip
    # The lips move by centimetres (measured median 15 mm), the back of the head stays (scalp median 0; the
    # model's smile does move the skin under the chin, the neck region's median 0.8 mm).
    moved = np.linalg.norm(smile.vertices - head.vertices, axis=1)
    template = load_template()
    assert np.median(moved[template.region_mask("lips")]) > 5.0
    assert np.median(moved[template.region_mask("scalp")]) < 0.05
    made = json.loads((out / "expressions.json").read_text())["expressions"]
    assert made["smile"]["shape_weights"] == {"cheekSquint_L": 1.0, "cheekSquint_R": 1.0, "mouthSmile_L": 1.0,
                                              "mouthSmile_R": 1.0}  # fmt: skip
    assert "reconstruction_smile.ply" in record["outputs"] and "warp_state.npz" in record["outputs"]
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    assert main(["pose", str(copy), "--expression", "smile", "--expression-au", "AU27=0.3"]) == 0
    assert "reconstruction_custom.ply" in capsys.readouterr().out
    again = read_ply(copy / "reconstruction_smile.ply")
    # float32 positions on both sides: the same head to the PLY's rounding (~1e-4 mm at these coordinates).
    assert np.abs(again.vertices - smile.vertices).max() < 1e-3
    assert set(json.loads((copy / "expressions.json").read_text())["expressions"]) == {"smile", "custom"}
    (copy / "warp_state.npz").unlink()
    assert main(["pose", str(copy), "--expression", "sad"]) == 2
    assert "no warp_state.npz" in capsys.readouterr().err
    assert not (copy / "reconstruction_sad.ply").exists()


def test_the_folder_keeps_the_registration_for_the_commands_that_extract_again(cli_run, monkeypatch):
    """`evaluate` and `pose` extract the folder's CT again; the reference skull's registration that isolates the
    skull (~4 s) is read back from registration.npz when the extraction gives the very bone surface it was made on
    (the same SHA-256, reference skull and options): the jaw turns about the same hinge. A surface one vertex
    1 um off is registered again."""
    from dataclasses import replace

    from facerecon.fitting import skull_parts
    from facerecon.fitting.landmarks import LandmarkError
    from facerecon.jobs import open_reconstruction
    from facerecon.session import records, steps
    from facerecon.volume.mesh import Mesh

    out, record = cli_run
    assert "registration.npz" in record["outputs_sha256"]
    case, _ = open_reconstruction(out)
    recorded = case.recorded_registration
    assert recorded is not None
    steps.extract(case)
    assert case.surfaces.info["skull"]["isolation"]["registration"].startswith("read back")
    assert case.registration is recorded
    np.testing.assert_array_equal(records.case_hinge(case).centre, records.read_warp_state(out)[3].centre)

    def registers(*args, **kwargs):
        raise LandmarkError("registered again")

    monkeypatch.setattr(skull_parts, "register_atlas", registers)
    bone = case.surfaces.skull  # a surface as the registration would record it had it been made on it
    case.recorded_registration = replace(recorded, info={**recorded.info, "made_on": {
        **recorded.info["made_on"], "skull_sha256": bone.sha256()}})
    kept = steps._skull_proper(case, replace(case.surfaces, skull=bone))
    assert kept.info["skull"]["isolation"]["registration"].startswith("read back")
    moved = bone.vertices.copy()
    moved[0, 0] += 1e-3
    again = steps._skull_proper(case, replace(case.surfaces, skull=Mesh(moved, bone.faces)))
    assert again.info["skull"]["isolation"] == {"skipped": "registered again"}


def test_the_textured_head_opens_in_other_readers(cli_run):
    """reconstruction.glb (glTF 2.0 binary) holds three meshes — the textured skin with the expression presets as
    named morph targets (the mouth's inside its second primitive, opening with them), and the eyes with their
    sockets, which follow the same targets — and loads in trimesh (which makes each primitive a geometry); the
    OBJ names its material, which names the texture PNG."""
    import pygltflib
    import trimesh

    out, record = cli_run
    scene = trimesh.load(out / "reconstruction.glb")
    assert list(scene.geometry) == ["skin", "skin_1", "eye_L", "eye_R"]  # skin_1: the mouth's inside
    # Sclera, iris and pupil as vertex colours (glTF COLOR_0; trimesh keeps them beside the PBR material).
    colours = scene.geometry["eye_L"].visual.vertex_attributes["color"]
    assert colours.min() < 0.05 and colours.max() > 0.9
    skin = scene.geometry["skin"]
    assert skin.visual.material.baseColorTexture.size == (2048, 1024)  # two UV tiles side by side
    # glTF is +Y up and metres: the head (with its neck) is some 0.25 m tall, taller than it is deep along Z.
    assert 0.15 < np.ptp(skin.vertices[:, 1]) < 0.4 and np.ptp(skin.vertices[:, 2]) < np.ptp(skin.vertices[:, 1])
    gl = pygltflib.GLTF2().load(str(out / "reconstruction.glb"))
    mesh = gl.meshes[0]
    assert mesh.extras["targetNames"] == ["smile", "worried", "sad", "surprise", "anger", "disgust"]
    assert len(mesh.primitives[0].targets) == 6 and mesh.weights == [0.0] * 6
    assert [m.name for m in gl.meshes] == ["skin", "eye_L", "eye_R"] and [n.name for n in gl.nodes] == [
        "skin", "eye_L", "eye_R"]
    # The mouth's inside: dark vertex colours, and its surprise target opens it with the jaw (centimetres).
    assert gl.materials[mesh.primitives[1].material].name == "mouth" and len(mesh.primitives[1].targets) == 6
    assert scene.geometry["skin_1"].visual.vertex_attributes["color"][:, :3].min() < 0.1
    surprise = gl.accessors[mesh.primitives[1].targets[3]["POSITION"]]
    assert max(abs(x) for x in surprise.min + surprise.max) > 5e-3  # metres
    # The eyes carry the same targets: their sockets follow the lids' edges (surprise opens them by mm).
    for eye in gl.meshes[1:]:
        assert eye.extras["targetNames"] == mesh.extras["targetNames"]
        surprise = gl.accessors[eye.primitives[0].targets[3]["POSITION"]]
        assert max(abs(x) for x in surprise.min + surprise.max) > 1e-3  # metres
    assert gl.asset.extras["colours_hsv"]["skin"] == [24.0, 0.38, 0.78]
    obj = (out / "reconstruction.obj").read_text().splitlines()
    assert "mtllib reconstruction.mtl" in obj[:10] and "usemtl skin" in obj[:10]
    assert "map_Kd reconstruction_texture.png" in (out / "reconstruction.mtl").read_text()
    # A reader follows the OBJ to its material and the texture (trimesh, as Blender's and MeshLab's importers do).
    textured = trimesh.load(out / "reconstruction.obj", process=False)
    assert textured.visual.material.image.size == (2048, 1024) and len(textured.visual.uv) == len(textured.vertices)
    assert {"reconstruction.glb", "reconstruction.mtl", "reconstruction_texture.png", "eyes.ply", "mouth.ply"} <= set(
        record["outputs"])


def test_markups_outputs_validate(cli_run, shared_data):
    import jsonschema

    schema = json.loads((shared_data / "formats" / "markups-schema-v1.0.3.json").read_text())
    out, _ = cli_run
    for name in ("skull_landmarks.mrk.json", "skin_targets.mrk.json"):
        jsonschema.validate(json.loads((out / name).read_text()), schema)
    targets = read_markups(out / "skin_targets.mrk.json")
    assert {"ch_L", "ch_R", "al_L", "al_R", "prn", "g", "pog"} <= set(targets.names)


def test_reconstruction_lies_on_the_targets(sample_fit):
    """Every pair the fit did not let go against a fold is met: its template point is carried onto its target
    (the warp interpolates) and the skin passes there, within 1 mm: the carried template point may sit inside a
    triangle, which stays flat between its carried corners where the warp bends across it (0.9 mm at most here,
    at the crown's arc)."""
    f = sample_fit
    result = reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], ReconstructOptions(), f["guides"])
    let_go = set(result.folds.get("approximated", []))
    kept = [k for k, n in enumerate(result.pair_names) if n not in let_go]
    assert len(kept) > 60  # named landmarks, extra landmarks and hinted skin landmarks
    warp, _ = fitted_map(result)
    np.testing.assert_allclose(warp(result.pairs_source[kept]), result.pairs_target[kept], atol=1e-6)
    gap = ClosestPoint(result.mesh).query(result.pairs_target[kept])[0]
    worst = np.argsort(-gap)[:6]
    assert gap.max() < 1.0, {result.pair_names[kept[k]]: round(float(gap[k]), 2) for k in worst}
    assert result.mesh.vertices.shape == f["template"].mesh.vertices.shape


def test_a_target_the_depth_ray_puts_deep_inside_the_skull_is_not_used(sample_fit):
    """The A point's depth ray turned straight back into the head puts its target in the nasal cavity, more than
    HULL_INSIDE_MM inside the skull's convex hull: no skin lies there, the landmark is left out and the notes say
    why; the rest of the fit goes on."""
    f = sample_fit
    back = (0.0, 1.0, 0.0)  # LPS +y: posterior
    result = reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"],
                         ReconstructOptions(direction_overrides={"a": back}), None)  # fmt: skip
    depth = f["table"].depth("a", sex="F", build="normal")[0]
    assert f["ctx"].inside_hull(f["landmarks"]["a"] + depth * np.array(back))[0] > HULL_INSIDE_MM
    assert "a" not in result.pair_names and "a" not in result.depths and "a" not in result.skull_landmarks
    assert any(n.startswith("a: its skin target lies") and "not used" in n for n in result.notes)
    assert {"g", "pog", "sd"} <= set(result.pair_names)
    # The record and the workstation's status bar say it too.
    from facerecon.session.records import fit_left_out

    assert result.extra["targets_inside_skull_mm"]["a"] > HULL_INSIDE_MM
    told = fit_left_out(result)
    assert told.startswith("not used: a (") and "spm2_L (" in told and "inside the skull's hull" in told


@pytest.mark.parametrize("face_model", ["none", "ict"])
def test_extra_landmarks_clear_the_bone(sample_fit, face_model):
    """With either face prior: the prior's morph must not push the scalp into the vault where no named landmark
    holds it (the arcs' depth rays go into its fit)."""
    f = sample_fit
    result = reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], ReconstructOptions(face_model=face_model),
                         f["guides"])  # fmt: skip
    stage = {s["stage"]: s for s in result.stages}
    assert all(s["inside_test"].startswith("CT value") for s in result.stages)
    before, extra, final = stage["landmarks"], stage["extra_landmarks"], stage["hints"]
    # The 38 landmarks alone leave square centimetres of skin inside the bone (paper Fig. 6a); the extra landmarks
    # remove most of it, and the refined fit leaves "near zero": under 1 cm², nowhere deeper than 2.5 mm (measured:
    # 21 / 39 mm², deepest 1.33 / 2.04 mm without / with the prior, both at the lips over the teeth, where no
    # clearance is enforced yet).
    assert before["area_inside_bone_mm2"] > 1000.0, before
    assert extra["area_inside_bone_mm2"] < 0.2 * before["area_inside_bone_mm2"], extra
    assert final["area_inside_bone_mm2"] < 100.0, final
    assert final["max_depth_inside_bone_mm"] < 2.5, final


def test_builds_keep_vertex_order_and_differ(sample_fit):
    f = sample_fit
    meshes = {}
    for build in ("slender", "normal", "obese"):
        opt = ReconstructOptions(sex="F", build=build)
        meshes[build] = reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], opt, f["guides"]).mesh
    assert meshes["slender"].vertices.shape == meshes["obese"].vertices.shape
    # An obese face lies further out than a slender one on average (Rhine: +5..+13 mm at the cheeks).
    centre = f["surfaces"].skull.vertices.mean(0)
    r = {b: np.linalg.norm(m.vertices - centre, axis=1).mean() for b, m in meshes.items()}
    assert r["slender"] < r["normal"] < r["obese"]


def test_the_pooled_ttable_ignores_sex_and_build_and_says_where_each_depth_came_from(sample_fit):
    """`--table ttable2023`: one depth per landmark, the same head whatever sex and build are chosen; every depth
    names the table's pair or the fallback that stood in (tr, fe, en, ex, im, lo, sg, mp have no T-Table pair)."""
    f = sample_fit
    table = load_table("ttable2023")
    results = [reconstruct(f["ctx"], f["landmarks"], f["template"], table, ReconstructOptions(sex=s, build=b),
                           f["guides"]) for s, b in (("F", "slender"), ("M", "obese"))]  # fmt: skip
    assert np.array_equal(results[0].mesh.vertices, results[1].mesh.vertices)
    depths = results[0].depths
    assert depths["g"]["depth_mm"] == 5.5 and depths["g"]["source"] == "ttable2023 g depth_mm"
    assert depths["tr"]["source"].startswith("fallback: ttable2023 g")
    assert depths["mp_L"]["source"].startswith("fallback: ttable2023 zy")


def test_perfect_depths_put_the_targets_on_this_ct_s_skin_and_say_so(sample_fit, cli_run, tmp_path, capsys):
    """`--depths-from-ct` (validation only): each landmark's depth is measured on the CT's own skin along the
    direction the fit uses, so its skin target lies on that skin (the hint rules then move sd and id); the
    record, the metrics and the printout say loudly that this is not casework; `evaluate` sets the table's fit
    with the same choices beside it, region by region (the error decomposition)."""
    from facerecon.fitting.geometry import ClosestPoint
    from facerecon.fitting.tables import VALIDATION_ONLY

    out = tmp_path / "perfect"
    assert main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), "--depths-from-ct",
                 "--landmarks", str(SAMPLE / "skull_landmarks.mrk.json"), "--guides", str(SAMPLE / "guides.json"),
                 "--no-preview", "--face-model", "ict"]) == 0  # fmt: skip
    assert VALIDATION_ONLY in capsys.readouterr().out
    record = json.loads((out / "reconstruction.json").read_text())
    assert record["validation_only"] == VALIDATION_ONLY and record["parameters"]["depths_from_ct"] is True
    measured = [n for n, d in record["depths"].items() if d["source"].startswith("measured on this CT")]
    assert len(measured) >= 34, record["depths"]  # rays that meet no skin keep the table's value, and say so
    names = [n for n in measured if n not in ("sd", "id")]
    d, _, _ = ClosestPoint(sample_fit["surfaces"].skin).query(np.array([record["skin_targets"][n] for n in names]))
    assert d.max() < 0.05, dict(zip(names, d.round(3), strict=True))
    # The extra landmarks' depths too (paper §4.2: interpolated along their arcs otherwise): most rays meet the
    # skin (measured 42 of 52 on the sample, 51 of 51 on rt-head-chus082); the rest keep the interpolated depth.
    points = record["extra_landmarks"]["points"]
    own = [p for p in points if p["depth_source"].startswith("measured on this CT")]
    assert len(own) >= 0.7 * len(points), [p["depth_source"] for p in points]
    assert any("depths measured on this CT (validation only)" in n for n in record["notes"])
    # The table's depths on this obese cadaver are far too thin; its own depths bring the face to the skin.
    # Measured 60.4 % with the face prior (63.5 % without; the table F normal: ~25 %) before the extra landmarks'
    # depths were measured too.
    assert record["versus_true_skin"]["within_2_5mm_pct"] > 50
    assert main(["evaluate", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["validation_only"] == VALIDATION_ONLY
    assert "VALIDATION ONLY" in (out / "report.html").read_text()
    # The report shows the head in the colours and with the eyes the folder keeps.
    assert 'alt="the reconstructed head in its colours' in (out / "report.html").read_text()
    # The decomposition's table side is the ordinary fit with the same landmarks, guides and choices (the
    # `cli_run` folder: Rhine & Moore F normal, the face prior), evaluated the same way; perfect depths beat it on
    # the face (measured 26.4 % -> 52.9 % with the prior; 23.1 -> 61.4 % without) and in every region but the
    # forehead, where the table is already right.
    table_folder, _ = cli_run
    if not (table_folder / "metrics.json").is_file():
        assert main(["evaluate", str(table_folder)]) == 0
    plain = json.loads((table_folder / "metrics.json").read_text())
    dec = metrics["decomposition"]
    assert dec["face"]["table"]["within_2_5mm_pct"] == pytest.approx(plain["within_2_5mm_pct"], abs=0.05)
    assert dec["face"]["perfect_depths"]["within_2_5mm_pct"] == metrics["within_2_5mm_pct"]
    assert dec["face"]["table_share_of_mean_abs_mm"] > 2.0  # measured 3.1 mm with the prior (4.1 without)
    better = [n for n, r in dec["regions"].items()
              if r["perfect_depths"]["within_2_5mm_pct"] > r["table"]["within_2_5mm_pct"]]  # fmt: skip
    assert set(dec["regions"]) - set(better) <= {"forehead"}, dec["regions"]
    assert "Error decomposition" in (out / "report.html").read_text()
    # The landmark rows set the table's depth (Rhine & Moore F normal: glabella 4.75 mm) against the measured one.
    rows = {r["id"]: r for r in metrics["landmarks"]}
    assert rows["g"]["table_mm"] == 4.75 and rows["g"]["measured_mm"] == pytest.approx(record["depths"]["g"]
                                                                                        ["depth_mm"], abs=0.01)


def test_the_uncertainty_map_matches_a_monte_carlo_run_of_the_same_fit(sample_fit, tmp_path):
    """The tables' SDs carried to the surface: per vertex, the SD along the normal that the depth SDs give
    (finite differences of the fit, which is linear in the targets) against the SD of 150 fits whose depths were
    drawn from N(depth, SD) independently. Tolerance: with 150 samples an SD is known to ~6 % per vertex, so
    their median ratio within 5 % and a correlation above 0.98 (measured 0.99 and 0.997 with 200 samples)."""
    import dataclasses

    from facerecon.fitting.reconstruct import _rewarp, depth_uncertainty

    f = sample_fit
    table, opt = load_table("ttable2023"), ReconstructOptions()
    r = reconstruct(f["ctx"], f["landmarks"], f["template"], table, opt, f["guides"])
    sd, info = depth_uncertainty(r, table, opt, f["guides"])
    # Every landmark the fit uses: the 38 less the two supra M2, whose rays run down into the edentulous mouth.
    assert info["available"] and info["landmarks"] == len(r.depths) == 36 and sd.shape == (len(r.mesh.vertices),)
    hb = r.hint_base
    base = _rewarp(r, hb, f["guides"], opt)[4]
    normals = base.vertex_normals()
    rng = np.random.default_rng(7)
    along = []
    for _ in range(150):
        target = hb.target.copy()
        for n in info["sd_sources"]:
            target[hb.pair_names.index(n)] += rng.normal(0.0, table.sd(n)[0]) * np.asarray(r.depths[n]["normal"])
        moved = _rewarp(r, dataclasses.replace(hb, target=target), f["guides"], opt)[4]
        along.append(np.einsum("ij,ij->i", moved.vertices - base.vertices, normals))
    mc = np.std(np.array(along), axis=0)
    face = sd > 0.5
    assert abs(np.median(mc[face] / sd[face]) - 1.0) < 0.05
    assert np.corrcoef(mc, sd)[0, 1] > 0.98
    # Rhine & Moore gives no SDs: no map, and the record says why; the T-Table's goes into reconstruction.ply.
    assert depth_uncertainty(r, load_table("rhine1984"), opt, f["guides"])[0] is None
    out = tmp_path / "tt"
    assert main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), "--table", "ttable2023",
                 "--landmarks", str(SAMPLE / "skull_landmarks.mrk.json"), "--guides", str(SAMPLE / "guides.json"),
                 "--no-preview"]) == 0  # fmt: skip
    assert b"property float depth_sd_mm" in (out / "reconstruction.ply").read_bytes()[:2000]
    assert json.loads((out / "reconstruction.json").read_text())["uncertainty"]["available"] is True
    from facerecon.volume.mesh import read_ply_vertex_property

    written = read_ply_vertex_property(out / "reconstruction.ply", "depth_sd_mm")
    assert written.shape == sd.shape and written.max() > 2.0  # the gonion's SD is 6 mm
    assert main(["evaluate", str(out)]) == 0  # the report draws it
    assert "Uncertainty from the tissue-depth table" in (out / "report.html").read_text()
    assert "From the table&#x27;s depth SDs at 36 landmarks" in (out / "report.html").read_text()


def test_moving_one_landmark_rewarps(sample_fit):
    f = sample_fit
    result = reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], ReconstructOptions(), f["guides"])
    i = result.pair_names.index("pog")
    moved = result.pairs_target[i] + np.array([0.0, -3.0, 0.0])
    skin = rewarp(result, "pog", moved)
    src = result.pairs_source[i]
    # the template vertex nearest the pog source follows the move; far vertices (scalp) barely change
    k = int(np.argmin(np.linalg.norm(result.aligned_template.vertices - src, axis=1)))
    assert skin.vertices[k][1] < result.mesh.vertices[k][1] - 1.0
    far = np.argmax(np.linalg.norm(result.aligned_template.vertices - src, axis=1))
    assert np.linalg.norm(skin.vertices[far] - result.mesh.vertices[far]) < 0.5


def _bad(args: list[str], capsys) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("facerecon: error: "), err
    return err[0]


def test_without_landmarks_runs_automatically(tmp_path, capsys):
    """No --landmarks: the landmarks are placed automatically and the record says so, with confidences."""
    out = tmp_path / "auto"
    assert main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), "--sex", "F",
                 "--no-preview"]) == 0  # fmt: skip
    record = json.loads((out / "reconstruction.json").read_text())
    source = record["landmarks_file"]
    assert source["automatic"] is True and source["atlas"]["version"].startswith("skull-template")
    # Every landmark was placed and has a confidence; the fit used all but those its notes say it did not use.
    unused = set(source["confidence"]) - set(record["skull_landmarks"])
    assert set(record["skull_landmarks"]) <= set(source["confidence"]) and source["undefined"] == []
    assert all(any(n.startswith(f"{u}: ") and "not used" in n for n in record["notes"]) for u in unused), unused
    assert all(0.0 <= c <= 1.0 for c in source["confidence"].values())
    # The automatic guides were measured and used by the hints.
    assert record["guides_file"]["automatic"] is True and "nasal_aperture_L" in record["guides_file"]["points"]
    assert (out / "guides.json").is_file() and "automatic landmarks" in capsys.readouterr().out
    # A bad input still fails in one line, writing nothing.
    bad = tmp_path / "bad"
    line = _bad(["reconstruct", str(tmp_path / "missing.mha"), "--out", str(bad)], capsys)
    assert "missing.mha" in line and not bad.exists()


def test_bad_exclude_and_table(tmp_path, capsys):
    base = ["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(tmp_path / "o"),
            "--landmarks", str(SAMPLE / "skull_landmarks.mrk.json")]  # fmt: skip
    assert "unknown landmarks: zz" in _bad(base + ["--exclude", "spm2,zz"], capsys)
    bad = tmp_path / "t.csv"
    bad.write_text("id,depth_mm\ng,abc\n")
    assert "not a number" in _bad(base + ["--table-csv", str(bad)], capsys)
    lm = tmp_path / "l.mrk.json"
    lm.write_text("{}")
    assert "no 'markups' list" in _bad(base[:-1] + [str(lm)], capsys)


def test_direction_override_changes_only_that_target(sample_fit):
    f = sample_fit
    base = reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], ReconstructOptions(), None)
    opt = ReconstructOptions(direction_overrides={"pog": (0.0, -1.0, 0.0)})
    moved = reconstruct(f["ctx"], f["landmarks"], f["template"], f["table"], opt, None)
    assert moved.depths["pog"]["normal"] == [0.0, -1.0, 0.0] and "overridden" in moved.depths["pog"]["source"]
    s = f["landmarks"]["pog"]
    expected = s + moved.depths["pog"]["depth_mm"] * np.array([0.0, -1.0, 0.0])
    np.testing.assert_allclose(moved.skin_targets["pog"], expected, atol=1e-9)
    np.testing.assert_allclose(moved.skin_targets["g"], base.skin_targets["g"], atol=1e-9)


def test_evaluate_writes_metrics_map_and_csv(cli_run, capsys):
    import csv

    out, _ = cli_run
    assert main(["evaluate", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("mean_abs_mm", "rms_mm", "median_abs_mm", "p90_abs_mm", "p95_abs_mm", "hausdorff_mm",
                "within_2_5mm_pct", "within_5mm_pct", "regions", "landmarks", "direction", "sign"):  # fmt: skip
        assert key in metrics, key
    assert set(metrics["regions"]) == {"forehead", "orbits", "nose", "cheeks", "mouth", "chin", "jaw"}
    assert {r["id"] for r in metrics["landmarks"]} >= {"g", "pog", "zy_L"}
    with (out / "distances.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["x", "y", "z", "signed_mm", "region"]
    assert len(rows) == len(read_ply(out / "reconstruction.ply").vertices)
    face = [float(r["signed_mm"]) for r in rows if r["region"] != "outside"]
    assert np.mean(np.abs(face)) == pytest.approx(metrics["mean_abs_mm"], rel=0.25)  # vertex vs area weighting
    assert b"property uchar red" in (out / "error_map.ply").read_bytes()[:2000]
    assert "within 2.5 mm" in capsys.readouterr().out


def test_evaluate_bad_folder(tmp_path, capsys):
    assert "not a reconstruction folder" in _bad(["evaluate", str(tmp_path)], capsys)


def test_evaluate_without_a_mandible_is_one_line(tmp_path, capsys):
    """A skull whose landmarks leave the mandible out (no menton) cannot bound the face: evaluate says so in one
    line (it was a ValueError traceback) and writes none of its files."""
    import json as json_

    doc = json_.loads((SAMPLE / "skull_landmarks.mrk.json").read_text())
    mandible = {"me", "pog", "b", "id", "go", "ol", "sbm2"}  # the catalogue's landmarks on the mandible
    for cp in doc["markups"][0]["controlPoints"]:
        if cp["label"].split("_")[0] in mandible:
            cp["positionStatus"], cp["position"] = "undefined", [0.0, 0.0, 0.0]
    lm = tmp_path / "no_mandible.mrk.json"
    lm.write_text(json_.dumps(doc))
    out = tmp_path / "recon"
    assert main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), "--landmarks", str(lm),
                 "--no-preview"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["evaluate", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("facerecon: error: the face region needs menton (me)"), err
    assert not (out / "metrics.json").exists() and not (out / "report.html").exists()


@pytest.mark.parametrize(("args", "expected"), [
    (["--normal-radius", "-5"], "--normal-radius must be a number of mm in (0, 50], got -5.0"),
    (["--normal-radius", "nan"], "--normal-radius must be a number of mm in (0, 50], got nan"),
])  # fmt: skip
def test_options_that_mean_nothing_are_one_line_before_the_ct_is_read(tmp_path, capsys, args, expected):
    out = tmp_path / "o"
    rc = main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0] == f"facerecon: error: {expected}", err
    assert not out.exists()


def test_a_nan_direction_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reconstruct", "x.mha", "--out", "o", "--direction", "g=nan,0,1"])
    assert exc.value.code == 2 and "finite non-zero LPS vector" in capsys.readouterr().err


def test_a_landmark_file_with_a_byte_order_mark_is_read(tmp_path):
    data = (SAMPLE / "skull_landmarks.mrk.json").read_bytes()
    (tmp_path / "bom.mrk.json").write_bytes(b"\xef\xbb\xbf" + data)
    assert read_markups(tmp_path / "bom.mrk.json").names == read_markups(SAMPLE / "skull_landmarks.mrk.json").names


def test_evaluate_against_another_persons_ct_is_one_line_and_writes_nothing(cli_run, tmp_path, capsys):
    """A truth CT whose skin does not meet the face the landmarks bound (here a phantom) was a KeyError after the
    report was written."""
    import shutil

    from facerecon.volume.formats import write_metaimage
    from tests.phantoms import head_phantom

    folder = tmp_path / "recon"
    shutil.copytree(cli_run[0], folder)
    for name in ("metrics.json", "error_map.ply", "distances.csv", "report.html", "report.pdf"):
        (folder / name).unlink(missing_ok=True)  # an earlier test may have evaluated this folder
    write_metaimage(head_phantom(scale=0.5, spacing=(1.9, 1.6, 2.4)).volume, tmp_path / "other.mha")
    capsys.readouterr()
    assert main(["evaluate", str(folder), "--truth", str(tmp_path / "other.mha")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the true skin has no point in the face region" in err[0], err
    assert not (folder / "metrics.json").exists() and not (folder / "report.html").exists()


def _shifted_file(tmp_path, change):
    doc = json.loads((SAMPLE / "skull_landmarks.mrk.json").read_text())
    change(doc["markups"][0])
    path = tmp_path / "lm.mrk.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(("change", "expected"), [
    # LPS numbers in a file labelled RAS: read as RAS, they land on the other side of the origin.
    (lambda m: m.update(coordinateSystem="RAS"), r"skull landmarks lie more than 10 mm from the bone .* in LPS"),
    (lambda m: [cp.update(position=[p + 1000.0 for p in cp["position"]]) for cp in m["controlPoints"]],
     r"38 of 38 skull landmarks lie more than 10 mm from the bone \(\w+ 1\d\d\d mm"),
])  # fmt: skip
def test_landmarks_that_cannot_be_on_this_skull_are_one_line(tmp_path, capsys, change, expected):
    out = tmp_path / "o"
    rc = main(["reconstruct", str(SAMPLE / "vhf_head_1mm.mha"), "--out", str(out), "--no-preview",
               "--landmarks", str(_shifted_file(tmp_path, change))])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert re.search(expected, err[0]), err[0]
    assert not out.exists() or not any(out.iterdir())


def test_landmarks_all_at_one_point_are_refused(sample_fit):
    from facerecon.fitting.reconstruct import ReconstructionError, check_on_skull

    ctx = sample_fit["ctx"]
    point = sample_fit["landmarks"]["g"]
    with pytest.raises(ReconstructionError, match=r"the 38 skull landmarks span only 0\.0 mm .* all at one point"):
        check_on_skull(ctx, [f"p{k}" for k in range(38)], np.repeat(point[None], 38, axis=0))
