"""Tissue-depth directions: the skull normal, and the reference skull's direction where the two disagree."""

from __future__ import annotations

import numpy as np
import pytest
from skimage.measure import marching_cubes

from facerecon.fitting.reconstruct import ReconstructionError, ReconstructOptions, SkullContext, depth_directions
from facerecon.volume.mesh import Mesh


@pytest.fixture(scope="module")
def bar():
    """A closed bar 200 x 40 x 40 mm (1 mm grid) centred on the origin, normals outward."""
    grid = np.zeros((220, 60, 60), np.float32)
    grid[10:210, 10:50, 10:50] = 1.0
    verts, faces, _, _ = marching_cubes(grid, 0.5)
    mesh = Mesh(verts - np.array([110.0, 30.0, 30.0]), faces.astype(np.int64))
    n = mesh.face_normals()
    if ((mesh.vertices[mesh.faces].mean(1) * n).sum(1) < 0).mean() > 0.5:
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1].copy())
    return SkullContext(mesh)


POINT = np.array([[90.0, 20.0, 0.0]])  # on the +y face, near the bar's end: its normal is +y


def test_the_skull_normal_is_the_direction_without_a_reference(bar):
    (n,) = depth_directions(bar, ReconstructOptions(), ["g"], POINT)
    assert n @ [0.0, 1.0, 0.0] > 0.99


def test_a_reference_direction_pointing_further_out_replaces_a_normal_far_from_it(bar):
    """The reference's direction 77° from the normal and more away from the centre (the point's radial direction):
    taken, and the note says so. One as far off but pointing less away from the centre (into the bar's side) is
    not; nor is one within REFERENCE_MAX_DEG of the normal."""
    radial = POINT[0] / np.linalg.norm(POINT[0])
    notes: list[str] = []
    (n,) = depth_directions(bar, ReconstructOptions(reference_directions={"g": tuple(radial)}), ["g"], POINT, notes)
    assert n @ radial > 0.999 and notes and notes[0].startswith("g: the skull normal is 77°")
    inward = (0.0, 0.6, -0.8)  # 53° from the normal, radial component 0.13 < the normal's 0.22
    (n,) = depth_directions(bar, ReconstructOptions(reference_directions={"g": inward}), ["g"], POINT)
    assert n @ [0.0, 1.0, 0.0] > 0.99
    near = (0.5, 0.866, 0.0)  # 30° from the normal
    (n,) = depth_directions(bar, ReconstructOptions(reference_directions={"g": near}), ["g"], POINT)
    assert n @ [0.0, 1.0, 0.0] > 0.99


def test_an_override_wins_over_the_reference(bar):
    radial = tuple(POINT[0] / np.linalg.norm(POINT[0]))
    opts = ReconstructOptions(reference_directions={"g": radial}, direction_overrides={"g": (0.0, 0.0, 1.0)})
    (n,) = depth_directions(bar, opts, ["g"], POINT)
    assert n @ [0.0, 0.0, 1.0] > 0.999


def test_a_reference_direction_must_be_a_vector():
    from facerecon.fitting.reconstruct import check_options

    with pytest.raises(ReconstructionError, match="reference_directions"):
        check_options(ReconstructOptions(reference_directions={"g": (0.0, 0.0, 0.0)}))


def test_depth_inside_the_skull_s_convex_hull(bar):
    """The bar is its own hull: a point's depth inside is its distance to the nearest face, outside it is negative
    (the surface lies on the 0.5 level, half a voxel out from the filled voxels: 19.5 mm from the centre to the +y
    and +z faces, 20.5 mm to the -y and -z ones)."""
    depth = bar.inside_hull(np.array([[0.0, 0.0, 0.0], [90.0, 10.0, 0.0], [0.0, 25.0, 0.0]]))
    np.testing.assert_allclose(depth, [19.5, 9.5, -5.5], atol=0.05)
