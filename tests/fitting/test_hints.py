"""The hint rules of paper §4.3 move the right skin targets by the right amounts, in the head frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facerecon.fitting.frame import HeadFrame, head_frame
from facerecon.fitting.hints import GuideError, Guides, HintOptions, apply_hints, load_guides
from facerecon.fitting.landmarks import LandmarkSet

# A head frame equal to LPS axes: left = +x, anterior = -y, superior = +z, origin at nasion.
FRAME = HeadFrame(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), np.array([0, 0, 1.0]))


def lps(left: float, anterior: float, superior: float) -> np.ndarray:
    return np.array([left, -anterior, superior])


GUIDES = Guides({
    "nasal_aperture_L": lps(12.0, 60, -45), "nasal_aperture_R": lps(-12.0, 60, -45),
    "nasal_spine_base": lps(0, 58, -55), "nasal_spine_tip": lps(0, 66, -56),
    "canine_premolar_L": lps(18.0, 55, -70), "canine_premolar_R": lps(-18.0, 55, -70),
    "canine_lateral_L": lps(17.0, 58, -70), "canine_lateral_R": lps(-17.0, 58, -70),
    "upper_cej": lps(0, 66, -66), "lower_cej": lps(0, 64, -80),
    "upper_incisor_edge": lps(0, 67, -76), "lower_incisor_edge": lps(0, 65, -75),
})  # fmt: skip
TARGETS = {"al_L": lps(16, 70, -50), "al_R": lps(-16, 70, -50), "prn": lps(0, 85, -48), "a": lps(0, 68, -60),
           "ch_L": lps(24, 60, -74), "ch_R": lps(-24, 60, -74), "sd": lps(0, 75, -64),
           "id": lps(0, 74, -84)}  # fmt: skip


def _moved(options: HintOptions) -> tuple[dict, list]:
    return apply_hints(TARGETS, {"n": lps(0, 0, 0), "na": lps(0, 18, -20), "a": lps(0, 60, -58)}, GUIDES, FRAME,
                       options)  # fmt: skip


def test_paper_rules():
    # The paper's rules (the defaults, but for the nose tip: Rynn et al.'s by default since it measured better).
    moved, report = _moved(HintOptions(nose_tip="krogman"))
    # nose wings: aperture edge + 5 mm laterally, nothing else changes
    np.testing.assert_allclose(moved["al_L"], lps(17.0, 70, -50))
    np.testing.assert_allclose(moved["al_R"], lps(-17.0, 70, -50))
    # nose tip (Krogman): 3 x spine length (8.06 mm) beyond the mid-philtrum marker's depth, on the spine line
    spine = np.hypot(8.0, 1.0)
    anterior = 68 + 3 * spine
    superior = -56 + (anterior - 66) * (-1.0 / 8.0)
    np.testing.assert_allclose(moved["prn"], lps(0, anterior, superior), atol=1e-9)
    # mouth corners at the canine/premolar junctions, 1 mm above the incisor edge; lip margins at the CEJs
    np.testing.assert_allclose(moved["ch_L"], lps(18.0, 60, -75.0))
    np.testing.assert_allclose(moved["ch_R"], lps(-18.0, 60, -75.0))
    np.testing.assert_allclose(moved["sd"], lps(0, 75, -66))
    np.testing.assert_allclose(moved["id"], lps(0, 74, -80))
    assert all(r["applied"] for r in report)


def test_alternative_rules():
    moved, _ = _moved(HintOptions(mouth="stephan2003", nose_tip="rynn2010"))
    width = 1.32 * 34.0
    assert moved["ch_L"][0] - moved["ch_R"][0] == pytest.approx(width)
    # Rynn: X = nasion-acanthion, vertical = 0.9 X - 2 below nasion
    x = np.linalg.norm(lps(0, 66, -56))
    assert moved["prn"][2] == pytest.approx(-(0.9 * x - 2.0))
    assert moved["prn"][0] == pytest.approx(0.0)


def test_missing_guides_are_reported_not_invented():
    partial = Guides({k: v for k, v in GUIDES.points.items() if not k.startswith("canine")})
    moved, report = apply_hints(TARGETS, {}, partial, FRAME, HintOptions())
    assert "ch_L" in moved  # still moved vertically by the parting line rule
    assert moved["ch_L"][0] == TARGETS["ch_L"][0]  # but not sideways
    assert any(not r["applied"] and "canine_premolar_L" in r["reason"] for r in report)


def test_bad_options_and_files(tmp_path):
    with pytest.raises(GuideError, match="nose_tip='magic'"):
        HintOptions(nose_tip="magic")
    bad = tmp_path / "g.json"
    bad.write_text(json.dumps({"frame": "LPS", "units": "mm", "points": {"nose_top": [0, 0, 0]}}))
    with pytest.raises(GuideError, match="unknown guide point 'nose_top'"):
        load_guides(bad)
    bad.write_text(json.dumps({"frame": "RAS", "points": {}}))
    with pytest.raises(GuideError, match="LPS mm"):
        load_guides(bad)
    bad.write_text("{")
    with pytest.raises(GuideError, match="not a readable guides JSON"):
        load_guides(bad)


def test_head_frame_from_landmarks():
    names = ["n", "zy_L", "zy_R", "sg_L", "sg_R"]
    pts = np.array([lps(0, 90, 0), lps(65, 40, -30), lps(-65, 40, -30), lps(60, 5, -20), lps(-60, 5, -20)])
    frame = head_frame(LandmarkSet(names, pts))
    np.testing.assert_allclose(frame.left, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(frame.anterior, [0, -1, 0], atol=0.35)  # tilted by the sg height difference
    assert frame.superior[2] > 0.9
    # (left, anterior, superior) is a left-handed triple, as L, A, S are: left x anterior = -superior.
    assert np.dot(np.cross(frame.left, frame.anterior), frame.superior) == pytest.approx(-1.0)


def test_guides_file_that_is_not_an_object(tmp_path):
    bad = tmp_path / "g.json"
    bad.write_text("[1, 2, 3]")
    with pytest.raises(GuideError, match="holds a JSON list, not an object"):
        load_guides(bad)
