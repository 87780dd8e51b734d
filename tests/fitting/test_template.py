"""The shipped template head: skin only, triangles, regions, one skin landmark per catalogue id, reproducible build."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facerecon.fitting.geometry import ClosestPoint
from facerecon.fitting.landmarks import load_catalogue
from facerecon.fitting.template import Template, TemplateError, load_template
from facerecon.resources import resource_path
from facerecon.volume.mesh import Mesh

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / ".." / "shared" / "data"
ICT = SHARED / "template-ict-head"
SCHEMA = SHARED / "formats" / "markups-schema-v1.0.3.json"
SCRIPT = REPO / "scripts" / "build_template.py"
SKIN_VERTEX_END = 11248  # ICT: vertices >= 11248 are mouth socket, eye sockets, gums, teeth, eyeballs, lashes
SIX_REGIONS = ("face", "lips", "eyebrows", "nose", "scalp", "neck")


@pytest.fixture(scope="module")
def template() -> Template:
    return load_template()


@pytest.fixture(scope="module")
def lm(template) -> dict[str, np.ndarray]:
    return {n: p for n, p in zip(template.landmarks.names, template.landmarks.points_lps, strict=True)}


def test_template_loads_in_lps_mm(template):
    assert template.info["frame"] == "LPS" and template.info["units"] == "mm"
    assert template.version == template.info["version"] and template.version.startswith("ict-skin-")
    assert isinstance(template.mesh, Mesh)
    v, f = template.mesh.vertices, template.mesh.faces
    assert v.shape == (template.info["counts"]["vertices"], 3) and f.shape == (template.info["counts"]["faces"], 3)
    # a human head in mm: 150-260 mm wide (ears, shoulders), the ICT head with shoulders is about 34 cm tall
    extent = v.max(axis=0) - v.min(axis=0)
    assert 150 < extent[0] < 260 and 150 < extent[1] < 260 and 300 < extent[2] < 360
    assert set(template.info["source"]["sha256"]) >= {"generic_neutral_mesh.obj", "LICENSE"}
    assert all(len(h) == 64 for h in template.info["source"]["sha256"].values())


def test_resources_ship_license_and_credit():
    folder = resource_path("template")
    assert "MIT License" in (folder / "LICENSE").read_text()
    assert "USC Institute for Creative Technologies" in (folder / "LICENSE").read_text()
    credit = (folder / "CREDIT.md").read_text()
    assert "MIT" in credit and "2020" in credit and "changed" in credit
    # The template itself is 0.7 MB; the face prior's 100 identity modes 5.8 MB and the 55 expression shapes
    # 1.7 MB (float16, compressed).
    size = sum(p.stat().st_size for p in folder.iterdir())
    assert size < 9e6, f"resources/template is {size / 1e6:.1f} MB; keep it under 9 MB"


def test_mesh_is_triangles_with_no_unused_vertices(template):
    v, f = template.mesh.vertices, template.mesh.faces
    assert f.min() >= 0 and f.max() < len(v)
    assert np.array_equal(np.unique(f), np.arange(len(v))), "every vertex must be used by a triangle"
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])), "degenerate triangle"
    assert np.all(np.linalg.norm(template.mesh.face_normals(unit=False), axis=1) > 0)
    # consistent winding: every directed edge occurs once (interior edges once in each direction)
    directed = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)


def test_normals_point_outwards(template):
    m = template.mesh
    nose_tip = np.argmin(m.vertices[:, 1])  # most anterior vertex
    crown = np.argmax(m.vertices[:, 2])
    n = m.vertex_normals()
    assert n[nose_tip, 1] < -0.8 and n[crown, 2] > 0.8


def test_skin_only_no_eyes_teeth_gums(template):
    idx = template.ict_index
    assert idx.dtype == np.int32 and idx.min() >= 0 and idx.max() < SKIN_VERTEX_END
    assert len(np.unique(idx)) == len(idx)


def test_uv_table_and_corner_indices(template):
    assert template.uv.dtype == np.float32 and template.uv.shape[1] == 2
    assert template.face_uv.shape == template.mesh.faces.shape and template.face_uv.dtype == np.int32
    assert template.face_uv.min() >= 0 and template.face_uv.max() < len(template.uv)
    assert len(np.unique(template.face_uv)) == len(template.uv), "every UV row is used"
    # the ICT layout has the face in U 0..1 and scalp/neck in 1..2; V in 0..1
    u, v = template.uv[:, 0], template.uv[:, 1]
    assert u.min() >= 0 and u.max() < 2 and v.min() >= 0 and v.max() <= 1
    # seams survive: there are more UV rows than vertices
    assert len(template.uv) > len(template.mesh.vertices)


def test_every_catalogue_id_has_a_defined_landmark_on_the_surface(template):
    catalogue = load_catalogue()
    assert template.landmarks.names == list(catalogue)
    assert len(template.landmarks) == 47
    assert all(s == "defined" for s in template.landmarks.status)
    dist = ClosestPoint(template.mesh).query(template.landmarks.points_lps)[0]
    # points are vertices, ray hits or points on mesh edges, so they lie on the surface up to rounding (write_markups
    # keeps 5 decimals); 0.5 mm is the bound
    worst = template.landmarks.names[int(np.argmax(dist))]
    assert dist.max() < 0.5, f"{worst} is {dist.max():.3f} mm off the skin"
    for name, rule in template.info["landmarks"]["rules"].items():
        assert rule["rule"] and rule["method"], name


def test_bilateral_landmarks_mirror(lm):
    # the ICT mesh is mirror-symmetric to 0.05 mm and each side uses the same rule: 0.1 mm allows for the asymmetric
    # triangulation of mirrored quads under ray hits
    mirrored = {k: p * [-1, 1, 1] for k, p in lm.items()}
    errors = {k[:-2]: float(np.linalg.norm(p - mirrored[k[:-2] + "_R"])) for k, p in lm.items() if k.endswith("_L")}
    assert len(errors) == 16
    worst = max(errors, key=errors.get)
    assert errors[worst] < 0.1, f"{worst}: left and mirrored right differ by {errors[worst]:.3f} mm"


def test_left_ids_have_larger_L_than_right_ids(lm):
    for k, p in lm.items():
        if k.endswith("_L"):
            assert p[0] > lm[k[:-2] + "_R"][0], k
            assert p[0] > 5.0, f"{k} should lie on the patient's left (+L), got L = {p[0]:.1f}"


def test_midline_landmarks_on_the_symmetry_plane(lm):
    catalogue = load_catalogue()
    midline = [k for k, e in catalogue.items() if e.side == "midline"]
    assert len(midline) == 15
    for k in midline:
        assert abs(lm[k][0]) < 1.0, f"{k} is {lm[k][0]:.2f} mm off the midsagittal plane"


def test_landmarks_in_anatomical_order(lm):
    # top to bottom along the profile
    order = ["tr", "g", "n", "na", "prn", "sn", "a", "ls", "sd", "sto", "id", "li", "b", "pog", "me"]
    heights = [lm[k][2] for k in order]
    assert all(a > b for a, b in zip(heights, heights[1:], strict=False)), dict(
        zip(order, np.round(heights, 1), strict=True)
    )
    assert lm["prn"][1] == min(lm[k][1] for k in order), "pronasale is the most anterior midline point"
    for side in "LR":
        assert abs(lm[f"en_{side}"][0]) < abs(lm[f"ex_{side}"][0])
        assert abs(lm[f"al_{side}"][0]) < abs(lm[f"ch_{side}"][0]) < abs(lm[f"go_{side}"][0])
        assert lm[f"sci_{side}"][2] > lm[f"ex_{side}"][2] > lm[f"or_{side}"][2]
        assert lm[f"spm2_{side}"][2] > lm[f"ol_{side}"][2] > lm[f"sbm2_{side}"][2]
        assert lm[f"mp_{side}"][1] > lm[f"sg_{side}"][1] > lm[f"zy_{side}"][1], "mastoid behind the ear, zy in front"
    # no two landmarks coincide (the warp's system would be singular)
    pts = np.array(list(lm.values()))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() > 2.0


def test_region_labels_cover_all_vertices(template, lm):
    r = template.region
    assert r.dtype == np.int8 and r.shape == (len(template.mesh.vertices),)
    assert set(np.unique(r).tolist()) <= set(template.region_names)
    for name in SIX_REGIONS:
        assert template.region_mask(name).sum() > 50, f"region {name} is (nearly) empty"
    sizes = template.info["regions"]["sizes"]
    assert sum(sizes.values()) == len(r)
    v = template.mesh.vertices
    lips = v[template.region_mask("lips")]
    assert lips[:, 2].min() > lm["me"][2] and lips[:, 2].max() < lm["sn"][2], "lips must lie between sn and me"
    nearest = lambda p: int(np.argmin(np.linalg.norm(v - p, axis=1)))  # noqa: E731
    # tr is "identified with the hairline": it sits where the face region meets the scalp.
    expect = {"prn": {"nose"}, "ls": {"lips"}, "li": {"lips"}, "tr": {"face", "scalp"}, "g": {"face"},
              "me": {"face"}}  # fmt: skip
    for k, regions in expect.items():
        assert template.region_names[int(r[nearest(lm[k])])] in regions, k
    neck = v[template.region_mask("neck")]
    assert neck[:, 2].max() < lm["ch_L"][2], "the neck stays below the mouth"
    scalp = v[template.region_mask("scalp")]
    assert scalp[:, 2].max() == v[:, 2].max(), "the crown is scalp"
    ears = v[template.region_mask("ears")]
    assert np.all(np.abs(ears[:, 0]) > 55.0)


def test_regions_are_mirror_symmetric(template):
    # same rules on both sides of a symmetric mesh; a few boundary vertices may flip (quads triangulated asymmetrically)
    r = template.region
    assert np.mean(r != r[template.mirror_index]) < 0.005


def test_region_mask_rejects_unknown_names(template):
    with pytest.raises(ValueError, match="unknown region 'hair'"):
        template.region_mask("hair")


def test_expressions(template, lm):
    assert set(template.expressions) == {"jawOpen", "mouthSmile_L", "mouthSmile_R", "eyeBlink_L", "eyeBlink_R"}
    v = template.mesh.vertices
    nearest = lambda p: int(np.argmin(np.linalg.norm(v - p, axis=1)))  # noqa: E731
    for d in template.expressions.values():
        assert d.shape == v.shape and np.all(np.isfinite(d))
    # jawOpen drops the chin by centimetres (ICT: up to 3.5 cm) and leaves the crown alone
    assert template.expressions["jawOpen"][nearest(lm["me"]), 2] < -10.0
    assert np.abs(template.expressions["jawOpen"][np.argmax(v[:, 2])]).max() < 0.5
    # ARKit "_L" is the subject's left: it moves the +L mouth corner / eyelid more
    smile = template.expressions["mouthSmile_L"]
    assert np.linalg.norm(smile[nearest(lm["ch_L"])]) > 3 * np.linalg.norm(smile[nearest(lm["ch_R"])])
    blink = np.linalg.norm(template.expressions["eyeBlink_L"], axis=1)
    assert v[blink > 1.0, 0].min() > 0
    moved = template.expression_vertices({"jawOpen": 0.5})
    assert np.allclose(moved, v + 0.5 * template.expressions["jawOpen"])
    with pytest.raises(ValueError, match="unknown expression 'frown'"):
        template.expression_vertices({"frown": 1.0})


def test_left_right_check_recorded(template):
    check = template.info["conversion"]["left_right_check"]
    assert check["mean_L_left_eye_mm"] > 0 > check["mean_L_right_eye_mm"] and check["expressions_agree"]


def test_mirror_index(template):
    v, m = template.mesh.vertices, template.mirror_index
    assert np.abs(v[m] - v * [-1, 1, 1]).max() < 0.1  # the ICT mesh is symmetric to 0.05 mm
    assert np.array_equal(m[m], np.arange(len(v)))


def test_load_template_reports_missing_or_broken_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="ict_head_skin.npz is missing"):
        load_template(folder=tmp_path)
    src = resource_path("template")
    for name in ("template.json", "skin_landmarks.mrk.json"):
        (tmp_path / name).write_bytes((src / name).read_bytes())
    with np.load(src / "ict_head_skin.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    np.savez(tmp_path / "ict_head_skin.npz", **{k: a for k, a in arrays.items() if k != "region"})
    with pytest.raises(TemplateError, match="missing arrays region"):
        load_template(folder=tmp_path)
    arrays["face_uv"] = arrays["face_uv"][:10]
    np.savez(tmp_path / "ict_head_skin.npz", **arrays)
    with pytest.raises(TemplateError, match=r"face_uv \(10, 3\)"):
        load_template(folder=tmp_path)


def test_template_module_loads_no_rendering():
    banned = ("PyQt6", "pyvista", "pyvistaqt", "vtkmodules.vtkRendering", "vtkmodules.qt")
    code = (
        "import sys; import facerecon.fitting.template as t; t.load_template(); "
        f"print(','.join(sorted(m for m in sys.modules if m.startswith({banned!r}))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""


@pytest.mark.real_data
def test_markups_file_validates_against_slicer_schema():
    jsonschema = pytest.importorskip("jsonschema")
    if not SCHEMA.is_file():
        pytest.skip(f"Slicer markups schema not found at {SCHEMA}")
    schema = json.loads(SCHEMA.read_text())
    doc = json.loads(resource_path("template", "skin_landmarks.mrk.json").read_text())
    jsonschema.validators.validator_for(schema)(schema).validate(doc)
    markup = doc["markups"][0]
    assert markup["coordinateSystem"] == "LPS" and markup["coordinateUnits"] == "mm"
    assert [p["label"] for p in markup["controlPoints"]] == list(load_catalogue())


@pytest.mark.real_data
def test_build_script_reproduces_the_shipped_template(tmp_path):
    if not (ICT / "generic_neutral_mesh.obj").is_file():
        pytest.skip(f"ICT template data not found at {ICT}")
    subprocess.run([sys.executable, str(SCRIPT), "--source", str(ICT), "--out", str(tmp_path)], check=True,
                   capture_output=True, text=True)  # fmt: skip
    shipped = resource_path("template")
    with np.load(shipped / "ict_head_skin.npz") as a, np.load(tmp_path / "ict_head_skin.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    for name in ("template.json", "skin_landmarks.mrk.json", "LICENSE", "CREDIT.md"):
        assert (shipped / name).read_bytes() == (tmp_path / name).read_bytes(), name
