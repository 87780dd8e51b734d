"""Evaluation distances and regions against analytic answers: the true skin offset by a known distance."""

from __future__ import annotations

import numpy as np
import pytest

from facerecon.fitting.evaluate import REGIONS, evaluate, summary
from facerecon.fitting.frame import head_frame
from facerecon.fitting.landmarks import read_markups
from facerecon.resources import resource_path
from facerecon.volume.io import load_volume
from facerecon.volume.mesh import Mesh
from facerecon.volume.surfaces import extract_surfaces

SAMPLE = resource_path("samples", "vhf")


@pytest.fixture(scope="module")
def truth():
    surfaces = extract_surfaces(load_volume(SAMPLE / "vhf_head_1mm.mha"), target_triangles=80_000, smooth_iterations=10)
    return surfaces.skin, read_markups(SAMPLE / "skull_landmarks.mrk.json")


@pytest.mark.parametrize("offset", [2.0, -2.0])
def test_offset_surface_reads_its_offset(truth, offset):
    skin, landmarks = truth
    moved = Mesh(skin.vertices + offset * skin.vertex_normals(), skin.faces)
    ev = evaluate(moved, skin, landmarks)
    m = ev.metrics
    # Along the normals the offset is exact; in concave places the closest point is nearer, never farther, so the
    # median sits at |offset| (to 0.1 mm) and the sign is the offset's (outside = positive).
    assert m["median_abs_mm"] == pytest.approx(abs(offset), abs=0.1)
    assert np.sign(m["mean_signed_mm"]) == np.sign(offset)
    assert m["within_2_5mm_pct"] > 95.0 and m["hausdorff_mm"] < abs(offset) + 0.5
    back = m["truth_to_reconstruction"]
    assert np.sign(back["mean_signed_mm"]) == np.sign(offset), "both directions use the same sign convention"
    assert back["median_abs_mm"] == pytest.approx(abs(offset), abs=0.15)


def test_face_regions_partition_the_face(truth):
    skin, landmarks = truth
    ev = evaluate(skin, skin, landmarks)
    counts = {name: int((ev.recon_region == i).sum()) for i, name in enumerate(REGIONS)}
    assert all(c > 50 for c in counts.values()), counts
    assert ev.metrics["mean_abs_mm"] == pytest.approx(0.0, abs=1e-6)
    frame = head_frame(landmarks)
    height = frame.coords(skin.vertices)[:, 2]
    # nothing above supraglabella (heights in the head frame, along its superior axis)
    assert height[ev.recon_region >= 0].max() <= frame.coords(landmarks["tr"][None])[0, 2] + 1e-9
    # the back of the head and the neck are not face
    assert (ev.recon_region < 0).sum() > 0.5 * len(height)


def test_summary_is_area_weighted():
    d = np.array([1.0, 3.0])
    assert summary(d, np.array([3.0, 1.0]))["mean_abs_mm"] == pytest.approx(1.5)
    assert summary(d, np.array([3.0, 1.0]))["within_2_5mm_pct"] == pytest.approx(75.0)
    assert summary(np.zeros(0))["n"] == 0
