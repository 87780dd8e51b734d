"""The bundled sample's skull landmarks and hint guides (resources/samples/vhf/, made by
scripts/place_vhf_landmarks.py): complete, valid Slicer markups, on the skull, anatomically ordered."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facerecon.fitting.landmarks import load_catalogue, read_markups, skull_landmark_ids
from facerecon.resources import resource_path

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
SCHEMA = SHARED_DATA / "formats" / "markups-schema-v1.0.3.json"
GUIDE_POINTS = ["nasal_aperture_L", "nasal_aperture_R", "nasal_spine_base", "nasal_spine_tip", "canine_premolar_L",
                "canine_premolar_R", "canine_lateral_L", "canine_lateral_R", "upper_cej", "lower_cej",
                "upper_incisor_edge", "lower_incisor_edge"]  # fmt: skip
GUIDE_VALUES = ["nasal_aperture_width", "nasal_spine_length", "intercanine_width", "canine_premolar_width",
                "upper_crown_height", "lower_crown_height"]  # fmt: skip


@pytest.fixture(scope="module")
def markups_path() -> Path:
    return resource_path("samples", "vhf", "skull_landmarks.mrk.json")


@pytest.fixture(scope="module")
def doc(markups_path) -> dict:
    return json.loads(markups_path.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def lms(markups_path):
    return read_markups(markups_path)


@pytest.fixture(scope="module")
def pts(lms) -> dict[str, np.ndarray]:
    return {n: lms[n] for n in lms.names}


@pytest.fixture(scope="module")
def guides() -> dict:
    return json.loads(resource_path("samples", "vhf", "guides.json").read_text(encoding="utf-8"))


def test_every_catalogue_skull_landmark_once_defined_lps(doc, lms):
    ids = skull_landmark_ids()
    assert len(ids) == 38
    labels = [cp["label"] for cp in doc["markups"][0]["controlPoints"]]
    assert sorted(labels) == sorted(ids) and len(labels) == len(set(labels))
    assert doc["markups"][0]["coordinateSystem"] == "LPS"
    assert doc["markups"][0]["coordinateUnits"] == "mm"
    assert all(cp["positionStatus"] == "defined" for cp in doc["markups"][0]["controlPoints"])
    assert all(cp["description"] for cp in doc["markups"][0]["controlPoints"])  # the rule used
    assert np.all(np.isfinite(lms.points_lps))
    assert set(lms.names) <= set(load_catalogue())


def test_provenance(doc):
    prov = doc["facerecon"]
    assert prov["script"] == "scripts/place_vhf_landmarks.py"
    assert len(prov["ct_sha256"]) == 64
    assert 300.0 < prov["bone_level_hu"] < 500.0


def test_valid_against_slicer_schema(doc):
    if not SCHEMA.is_file():
        pytest.skip(f"schema not found at {SCHEMA}")
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(doc, json.loads(SCHEMA.read_text(encoding="utf-8")))


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact distances from point `p` (3,) to triangles (a, b, c) (each (T, 3)), by Ericson's region test."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    den = np.where(va + vb + vc == 0, 1.0, va + vb + vc)
    v, w = vb / den, vc / den
    q = a + ab * v[:, None] + ac * w[:, None]  # inside the face
    rules = [
        ((d1 <= 0) & (d2 <= 0), lambda: a),
        ((d3 >= 0) & (d4 <= d3), lambda: b),
        ((d6 >= 0) & (d5 <= d6), lambda: c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), lambda: a + ab * (d1 / np.where(d1 - d3 == 0, 1, d1 - d3))[:, None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), lambda: a + ac * (d2 / np.where(d2 - d6 == 0, 1, d2 - d6))[:, None]),
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
         lambda: b + (c - b) * ((d4 - d3) / np.where((d4 - d3) + (d5 - d6) == 0, 1, (d4 - d3) + (d5 - d6)))[:, None]),
    ]  # fmt: skip
    done = np.zeros(len(a), bool)
    for mask, closest in rules:
        m = mask & ~done
        q[m] = closest()[m]
        done |= m
    return np.linalg.norm(q - p, axis=1)


def test_point_triangle_distance():
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[2.0, 0, 0]]), np.array([[0.0, 2, 0]])
    cases = (((0.5, 0.5, 1.0), 1.0), ((-1.0, -1.0, 0.0), 2**0.5), ((3.0, 0.0, 0.0), 1.0), ((2.0, 2.0, 0.0), 2**0.5))
    for p, want in cases:
        assert point_triangle_distance(np.array(p), a, b, c)[0] == pytest.approx(want)


def test_landmarks_lie_on_the_sample_skull(pts, doc):
    """Within 1.0 mm of the full-resolution bone isosurface of the bundled CT.

    The landmarks were snapped onto the decimated skull that extract_surfaces gives by default (200k triangles);
    that mesh departs from the full-resolution isosurface by 0.2 mm on average and < 0.65 mm at the 99th
    percentile (mean 0.20, p99 0.62 on this skull, see surfaces.decimate). 1.0 mm adds headroom for the decimator's
    largest deviations at thin edges (orbital margins, teeth) while still catching any point off the bone by a
    voxel or more. The level is recomputed from the CT's histogram, as extract_surfaces does.
    """
    from facerecon.volume.io import load_volume
    from facerecon.volume.surfaces import choose_thresholds, isosurface

    volume = load_volume(resource_path("samples", "vhf", "vhf_head_1mm.mha"))
    level = choose_thresholds(volume).bone
    assert level == pytest.approx(doc["facerecon"]["bone_level_hu"], abs=0.5), "bone level moved: re-run the script"
    mesh = isosurface(volume, level)
    tri = mesh.vertices[mesh.faces]
    tree = cKDTree(tri.mean(axis=1))
    worst = {}
    for name, p in pts.items():
        _, idx = tree.query(p, k=64)
        worst[name] = float(point_triangle_distance(p, tri[idx, 0], tri[idx, 1], tri[idx, 2]).min())
    far = {k: round(v, 3) for k, v in worst.items() if v > 1.0}
    assert not far, f"landmarks off the skull surface (mm): {far}"


def bilateral_pairs() -> list[tuple[str, str]]:
    ids = skull_landmark_ids()
    return [(k, k[:-2] + "_R") for k in ids if k.endswith("_L")]


def test_left_landmarks_have_larger_x(pts):
    pairs = bilateral_pairs()
    assert len(pairs) == 14
    for left, right in pairs:
        assert pts[left][0] > pts[right][0], (left, right)


def midsagittal_from_pairs(pts) -> tuple[np.ndarray, float]:
    diffs = np.array([pts[a] - pts[b] for a, b in bilateral_pairs()])
    n = np.mean(diffs / np.linalg.norm(diffs, axis=1, keepdims=True), axis=0)
    n /= np.linalg.norm(n)
    mids = np.array([0.5 * (pts[a] + pts[b]) for a, b in bilateral_pairs()])
    return n, float(np.mean(mids @ n))


def test_midline_landmarks_on_the_midsagittal_plane(pts, doc):
    midline = [k for k, e in load_catalogue().items() if e.kind == "skull_skin" and e.side == "midline"]
    assert len(midline) == 10
    plane = doc["facerecon"]["midsagittal_plane"]
    n_icp, d_icp = np.array(plane["normal_lps"]), plane["d_mm"]
    n_pairs, d_pairs = midsagittal_from_pairs(pts)
    # The two estimates (mirror ICP of the cranium; bisector of the 14 pairs) agree.
    assert np.degrees(np.arccos(abs(n_icp @ n_pairs))) < 3.0
    for n, d in ((n_icp, d_icp), (n_pairs, d_pairs)):
        off = {k: round(float(pts[k] @ n - d), 2) for k in midline}
        assert all(abs(v) < 3.0 for v in off.values()), off


def test_anatomical_order(pts):
    z = {k: p[2] for k, p in pts.items()}
    for upper, lower in (("tr", "g"), ("g", "n"), ("n", "na"), ("na", "a"), ("a", "sd"), ("sd", "id"), ("id", "b"),
                         ("b", "pog"), ("pog", "me")):  # fmt: skip
        assert z[upper] > z[lower], (upper, lower)
    assert pts["pog"][1] < pts["b"][1]  # the chin projects in front of the chin-lip fold (LPS: -y is anterior)
    assert pts["na"][1] < pts["n"][1]  # the nasal bones project in front of the nasal root
    for side in ("L", "R"):
        assert z[f"sci_{side}"] > z[f"or_{side}"] > z[f"im_{side}"]
        assert z[f"fe_{side}"] > z[f"sci_{side}"]
        assert abs(pts[f"ex_{side}"][0] - pts["g"][0]) > abs(pts[f"en_{side}"][0] - pts["g"][0])
        assert z[f"go_{side}"] < z[f"zy_{side}"] and z[f"mp_{side}"] < z[f"sg_{side}"]
    bizygomatic = pts["zy_L"][0] - pts["zy_R"][0]
    bigonial = pts["go_L"][0] - pts["go_R"][0]
    assert 110.0 < bizygomatic < 145.0, bizygomatic
    assert 85.0 < bigonial < 115.0, bigonial


def test_guides_complete_and_consistent(guides):
    assert guides["frame"] == "LPS" and guides["units"] == "mm"
    assert sorted(guides["points"]) == sorted(GUIDE_POINTS)
    assert sorted(guides["values_mm"]) == sorted(GUIDE_VALUES)
    p = {k: np.asarray(v, float) for k, v in guides["points"].items()}
    assert all(v.shape == (3,) and np.all(np.isfinite(v)) for v in p.values())
    axis = np.asarray(guides["transverse_axis_lps"], float)
    assert np.linalg.norm(axis) == pytest.approx(1.0, abs=1e-5)

    def width(a, b):
        return abs(float((p[a] - p[b]) @ axis))

    def dist(a, b):
        return float(np.linalg.norm(p[a] - p[b]))

    want = {
        "nasal_aperture_width": width("nasal_aperture_L", "nasal_aperture_R"),
        "nasal_spine_length": dist("nasal_spine_base", "nasal_spine_tip"),
        "intercanine_width": width("canine_lateral_L", "canine_lateral_R"),
        "canine_premolar_width": width("canine_premolar_L", "canine_premolar_R"),
        "upper_crown_height": dist("upper_cej", "upper_incisor_edge"),
        "lower_crown_height": dist("lower_cej", "lower_incisor_edge"),
    }
    for k, v in want.items():
        assert guides["values_mm"][k] == pytest.approx(v, abs=0.01), k
    for side, s in (("L", 1.0), ("R", -1.0)):
        assert s * (p[f"nasal_aperture_{side}"][0] - p["nasal_spine_tip"][0]) > 0
        assert s * (p[f"canine_premolar_{side}"][0] - p["lower_cej"][0]) > 0
    assert p["upper_cej"][2] > p["upper_incisor_edge"][2]  # crowns point down (upper) and up (lower)
    assert p["lower_cej"][2] < p["lower_incisor_edge"][2]
    assert p["nasal_spine_tip"][1] < p["nasal_spine_base"][1]  # the spine points forwards
    # plausible adult sizes (mm)
    assert 18 < want["nasal_aperture_width"] < 35
    assert 25 < want["intercanine_width"] < 50 and 25 < want["canine_premolar_width"] < 55
    assert 3 < want["lower_crown_height"] < 12 and 3 < want["upper_crown_height"] < 14
    assert guides["notes"], "missing or ambiguous teeth must be explained"
    assert guides["provenance"]["ct_sha256"]


def test_guides_and_landmarks_agree(guides, pts):
    # The lip-margin guides sit on the same points as the sd / id landmarks (the CEJ levels).
    assert np.allclose(guides["points"]["lower_cej"], pts["id"], atol=0.01)
    assert np.allclose(guides["points"]["upper_cej"], pts["sd"], atol=0.01)
