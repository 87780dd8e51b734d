"""The face prior: the template's identity modes fitted to skin targets on depth rays, regularised by the evidence."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facerecon.fitting.face_model import FaceModelError, fit_face_model, load_face_model, shipped_face_model
from facerecon.fitting.geometry import ClosestPoint
from facerecon.volume.affine import Similarity
from facerecon.volume.mesh import Mesh


@pytest.fixture(scope="module")
def model(template):
    return shipped_face_model(len(template.mesh.vertices))


def _truth(template, model, weights, similarity):
    """A head the model can make: the template with `weights`, moved by `similarity`."""
    return Mesh(similarity(template.mesh.vertices + model.shape(weights)), template.mesh.faces)


def _rays(head: Mesh, vertices: np.ndarray, depth_mm: float, noise_mm: float, rng) -> tuple[np.ndarray, ...]:
    """Skull points `depth_mm` under the head's vertices along its normals; targets on the head, moved along the
    ray by Gaussian noise."""
    normals = head.vertex_normals()[vertices]
    skin = head.vertices[vertices]
    targets = skin + rng.normal(0.0, noise_mm, len(vertices))[:, None] * normals
    return skin - depth_mm * normals, normals, targets


def _face_vertices(template, n: int, rng) -> np.ndarray:
    face = np.flatnonzero(template.region_mask("face", "nose", "lips", "eyebrows"))
    return rng.choice(face, n, replace=False)


def _surface_rms(truth: Mesh, fitted: Mesh, mask: np.ndarray) -> float:
    """RMS (mm) of the distances from the truth's masked vertices to the fitted surface (the evaluation's
    direction; a point sliding along the surface costs nothing)."""
    return float(np.sqrt(np.mean(ClosestPoint(fitted).query(truth.vertices[mask])[0] ** 2)))


def test_the_modes_are_the_template_s_own(template, model):
    info = model.info
    assert model.modes.shape == (100, len(template.mesh.vertices), 3)
    assert info["frame"] == "LPS" and info["units"] == "mm" and info["template_version"] == template.version
    # The build checks the model's neutral against the template; float16 storage rounds by under 0.01 mm.
    assert info["neutral_vs_template_max_mm"] < 1e-3 and info["float16_max_error_mm"] < 0.01
    # Ordered by variance, as upstream says: mode 0 moves the skin ~4 mm on average, mode 9 ~0.5 mm.
    mean = np.linalg.norm(model.modes, axis=2).mean(1)
    assert 3.0 < mean[0] < 5.0 and mean[9] < 1.0 and mean[0] == mean.max()


def test_a_face_of_the_model_is_found_from_its_depth_rays(template, model):
    """Targets on a head the model can make, with 1 mm noise along the rays at 120 face points: the fitted face
    is much closer to that head than the template is, and the evidence finds the noise."""
    rng = np.random.default_rng(7)
    sim = Similarity(1.04, np.eye(3), np.array([3.0, -5.0, 2.0]))
    truth = _truth(template, model, rng.normal(0.0, 1.0, 100), sim)
    skull, normals, targets = _rays(truth, _face_vertices(template, 120, rng), 12.0, 1.0, rng)
    fit = fit_face_model(model, template.mesh, skull, normals, targets, sim)
    face = template.region_mask("face", "nose", "eyebrows")
    before = _surface_rms(truth, Mesh(sim(template.mesh.vertices), template.mesh.faces), face)
    fitted = Mesh(sim(template.mesh.vertices + model.shape(fit.weights)), template.mesh.faces)
    after = _surface_rms(truth, fitted, face)
    # The template alone is 2.2 mm off this face; 120 noisy gaps along rays cannot pin 100 modes, but they
    # recover half of it (measured 1.1 mm). A fit that ignored the modes would stay at 1, one over-fitting the
    # noise would go above it.
    assert after < 0.65 * before, (before, after)
    # The noise SD is chosen by the evidence, not given: 1 mm was put in (measured 0.95 with this seed).
    assert 0.6 < fit.sigma_mm["targets"] < 1.6, fit.sigma_mm
    assert fit.info["converged"] and fit.info["targets_used"] >= 115
    loo = fit.info["leave_one_out_rms_mm"]  # each gap predicted from the others: 1.1 mm with the modes, 2.2 without
    assert loo["with_modes"] < 0.7 * loo["similarity_only"], loo


def test_targets_on_the_template_itself_leave_the_weights_near_zero(template, model):
    """With the neutral template (moved) as the truth, the prior keeps every weight near its mean of zero."""
    rng = np.random.default_rng(3)
    sim = Similarity(0.95, np.eye(3), np.array([-2.0, 4.0, 1.0]))
    truth = _truth(template, model, np.zeros(100), sim)
    skull, normals, targets = _rays(truth, _face_vertices(template, 80, rng), 10.0, 0.3, rng)
    fit = fit_face_model(model, template.mesh, skull, normals, targets, sim)
    face = template.region_mask("face", "nose", "eyebrows")
    moved = np.linalg.norm(model.shape(fit.weights)[face], axis=1)
    random_face = np.linalg.norm(model.shape(rng.normal(0.0, 1.0, 100))[face], axis=1)
    # A random face of the model moves the face's skin by 3 mm RMS; this fit by well under that (measured 0.6 mm:
    # with 80 gaps for 100 modes the evidence lets some of the 0.3 mm noise in).
    assert np.sqrt(np.mean(moved**2)) < 0.35 * np.sqrt(np.mean(random_face**2)), (moved, random_face)


def test_noisier_targets_get_a_larger_noise_and_a_smaller_face(template, model):
    """The regularisation follows the data: the same face seen through 4 mm noise instead of 1 mm gets a
    larger evidence noise and weights pulled further towards the mean."""
    rng = np.random.default_rng(11)
    truth = _truth(template, model, rng.normal(0.0, 1.0, 100), Similarity())
    vertices = _face_vertices(template, 100, rng)
    fits = {}
    for noise in (1.0, 4.0):
        skull, normals, targets = _rays(truth, vertices, 10.0, noise, np.random.default_rng(5))
        fits[noise] = fit_face_model(model, template.mesh, skull, normals, targets, Similarity())
    s1, s4 = fits[1.0].sigma_mm["targets"], fits[4.0].sigma_mm["targets"]
    assert s4 > 2.0 * s1, (s1, s4)
    assert np.linalg.norm(fits[4.0].weights) < np.linalg.norm(fits[1.0].weights)


def test_a_missing_or_foreign_model_file_is_one_clear_error(tmp_path, template):
    with pytest.raises(FaceModelError, match="ict_identity.npz is missing"):
        load_face_model(len(template.mesh.vertices), path=tmp_path / "ict_identity.npz")
    np.savez(tmp_path / "ict_identity.npz", modes=np.zeros((3, 10, 3), np.float16))
    (tmp_path / "face_model.json").write_text(json.dumps({"frame": "LPS", "units": "mm"}))
    with pytest.raises(FaceModelError, match="do not fit a template of 11248 vertices"):
        load_face_model(len(template.mesh.vertices), path=tmp_path / "ict_identity.npz")
