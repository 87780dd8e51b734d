"""Eyeballs placed in the skull's orbits by the published rule (Stephan 2002; Stephan et al. 2009)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from facerecon.fitting.eyes import EYE_RADIUS_MM, PROJECTION_MM, place_eyes
from facerecon.fitting.frame import head_frame
from facerecon.fitting.geometry import ClosestPoint
from facerecon.fitting.landmarks import LandmarkSet, read_markups
from facerecon.resources import resource_path
from facerecon.volume.mesh import Mesh

SAMPLE = resource_path("samples", "vhf")


@pytest.fixture(scope="module")
def sample():
    landmarks = read_markups(SAMPLE / "skull_landmarks.mrk.json")
    return landmarks, head_frame(landmarks.defined())


def test_the_eyes_sit_in_the_orbits_with_the_cornea_16_mm_in_front_of_the_lateral_rim(sample):
    landmarks, frame = sample
    eyes, notes = place_eyes(landmarks, frame.left, frame.anterior, frame.superior)
    assert [e.side for e in eyes] == ["L", "R"] and notes == []
    for e in eyes:
        ex = landmarks[f"ex_{e.side}"]
        assert (e.apex - ex) @ frame.anterior == pytest.approx(PROJECTION_MM, abs=1e-9)
        # Lateral of the midline on its own side, 1.4 mm above the opening's centre.
        side = 1.0 if e.side == "L" else -1.0
        assert side * (e.centre - landmarks["n"]) @ frame.left > 20.0
        # A globe of outward triangles, its radius EYE_RADIUS_MM about its centre.
        r = e.mesh.vertices - e.centre
        np.testing.assert_allclose(np.linalg.norm(r, axis=1), EYE_RADIUS_MM, rtol=1e-9)
        assert np.all(np.einsum("ij,ij->i", e.mesh.vertex_normals(), r) > 0)
        # Iris and pupil on the front only.
        front = r @ frame.anterior > 0
        dark = e.colours.sum(1) < 600
        assert dark.any() and not (dark & ~front).any()


def test_an_eye_without_its_orbit_landmarks_is_left_out_and_said(sample):
    landmarks, frame = sample
    names = [n for n in landmarks.names if n != "ex_R"]
    partial = LandmarkSet(names, np.array([landmarks[n] for n in names]))
    eyes, notes = place_eyes(partial, frame.left, frame.anterior, frame.superior)
    assert [e.side for e in eyes] == ["L"] and notes == ["eye R: not placed (ex_R undefined)"]


def test_the_globes_clear_the_orbit_bone(sample):
    """The globes lie in the orbits, not in the bone: every globe vertex is outside the sample's skull surface
    (measured: 2.8 mm clear on the left, 3.2 mm on the right)."""
    from facerecon.volume.io import load_volume
    from facerecon.volume.surfaces import extract_surfaces

    landmarks, frame = sample
    surfaces = extract_surfaces(load_volume(SAMPLE / "vhf_head_1mm.mha"))
    eyes, _ = place_eyes(landmarks, frame.left, frame.anterior, frame.superior)
    closest = ClosestPoint(surfaces.skull)
    for e in eyes:
        signed, _, _ = closest.signed(e.mesh.vertices)
        assert signed.min() > 0.0, (e.side, signed.min())


def test_the_template_s_eye_openings_and_their_sockets(sample, template):
    """The template's lids end at two open edges, one per eye; each socket starts on its edge, ends just inside
    the globe and is pink only at the inner corner (the caruncle), the conjunctiva's near-white elsewhere."""
    from facerecon.fitting.eyes import CARUNCLE_RGB, CONJUNCTIVA_RGB, SOCKET_INSIDE_MM, lid_edges, with_sockets

    landmarks, frame = sample
    lids = template.region_mask("eyelids")
    edges = lid_edges(template.mesh.faces, lids)
    assert len(edges) == 2 and all(len(e) >= 20 and lids[e].mean() > 0.5 for e in edges)
    # On the template itself (its axes as the sample's: left, anterior, superior), the sample's eyes moved to 8 mm
    # behind the middle of the template's openings on their sides.
    eyes, _ = place_eyes(landmarks, frame.left, frame.anterior, frame.superior)
    middles = [template.mesh.vertices[e].mean(0) for e in edges]
    moved = []
    for eye in eyes:
        side = 1.0 if eye.side == "L" else -1.0
        d = max(middles, key=lambda c: side * float(c @ frame.left)) - 8.0 * frame.anterior - eye.centre
        moved.append(dataclasses.replace(eye, centre=eye.centre + d, apex=eye.apex + d,
                                         mesh=Mesh(eye.mesh.vertices + d, eye.mesh.faces)))  # fmt: skip
    for bare, eye in zip(moved, with_sockets(moved, template.mesh.vertices, edges, frame.left), strict=True):
        n = len(bare.mesh.vertices)
        edge = min(edges, key=lambda e: float(np.linalg.norm(template.mesh.vertices[e].mean(0) - bare.centre)))
        k = len(edge)
        np.testing.assert_array_equal(eye.mesh.vertices[n:n + k], template.mesh.vertices[edge])
        inner = np.linalg.norm(eye.mesh.vertices[n + k:n + 2 * k] - bare.centre, axis=1)
        np.testing.assert_allclose(inner, EYE_RADIUS_MM - SOCKET_INSIDE_MM, atol=1e-9)
        rim = eye.colours[n:n + k].astype(float) / 255
        towards = template.mesh.vertices[edge] @ (-frame.left if bare.side == "L" else frame.left)
        np.testing.assert_allclose(rim[np.argmax(towards)], CARUNCLE_RGB, atol=1 / 255)
        np.testing.assert_allclose(rim[np.argmin(towards)], CONJUNCTIVA_RGB, atol=1 / 255)
