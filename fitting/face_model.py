"""A statistical face prior: the ICT Face Model's identity modes fitted to the skin targets before the warp.

One generic template bent by some ninety landmarks keeps the template's shape between them; the identity modes of
the template's own source model (100 PCA modes from light-stage scans, weights ~ N(0, 1)) give that shape a
population's variation instead. After the similarity alignment of the template's named landmarks to the skin
targets, the fit (:func:`fit_face_model`) finds where each target's depth ray crosses the template and takes the
maximum a-posteriori mode weights

    w = argmin  sum_i (A w - r)_i^2 / sigma_i^2 + |w|^2     (r: the gaps along the rays to the targets)

where A holds each mode's displacement along each ray; the crossings are found again on the morphed template and
the weights refitted, a few rounds. The noise sigma (how far the targets scatter about any face of the model: the
tables' error, the landmarks' and the model's own limits; one value for the named landmarks, one for the arcs'
interpolated depths) is not tuned: it maximises the evidence (type-II likelihood) of the targets under the model,
r ~ N(0, A A^T + diag(sigma_i^2)) (MacKay 1992). The
thin-plate warp then bends the morphed template through the targets as before (Kähler et al. 2003 §4), so only
what the model cannot explain is left to the warp. Leave-one-target-out gaps predicted with and without the modes
go into the record: the figure that says whether the prior helps on this head.

References
----------
Blanz V, Vetter T (1999). A morphable model for the synthesis of 3D faces. SIGGRAPH 1999, 187-194.
https://doi.org/10.1145/311535.311556
MacKay DJC (1992). Bayesian interpolation. Neural Computation 4(3):415-447. https://doi.org/10.1162/neco.1992.4.3.415
Li R, Bladin K, Zhao Y, et al. (2020). Learning formation of physically-based face attributes. CVPR 2020 (the ICT
Face Model). https://doi.org/10.1109/CVPR42600.2020.00347
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from facerecon.resources import resource_path
from facerecon.volume.affine import Similarity
from facerecon.volume.errors import FaceReconError
from facerecon.volume.mesh import Mesh

from .geometry import ClosestPoint, RayCaster
from .template import lps_document, require_files

__all__ = ["FACE_MODELS", "FaceFit", "FaceModel", "FaceModelError", "fit_face_model", "load_face_model",
           "moved_points", "shipped_face_model", "surface_points"]  # fmt: skip

FACE_MODELS = ("ict", "none")
#: The noise SD (mm) the evidence may choose from: below the landmarks' own placement error, above a head's size.
SIGMA_RANGE_MM = (0.2, 50.0)
ALTERNATIONS = 20  # rounds of crossings and weights at most
MAX_CROSSINGS = 6  # surface crossings looked at along one depth ray
WEIGHT_TOL = 0.01  # converged when no weight moves more (mode 0 at 0.01 moves the face by 0.04 mm on average)
#: Rounds after which the rays' template points are kept (a ray grazing the surface or at the max_mm edge jumps
#: between rounds, and the alternation would never settle).
FREEZE_RAYS_AFTER = 3


class FaceModelError(FaceReconError, ValueError):
    """A face model file that is missing, inconsistent with the template, or of another frame."""


@dataclass(eq=False)
class FaceModel:
    """Identity modes on the template's vertices: ``modes[k]`` is the (V, 3) displacement (LPS mm) of weight 1."""

    modes: np.ndarray  # (K, V, 3) float64
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def version(self) -> str:
        return str(self.info.get("version", ""))

    def shape(self, weights: np.ndarray) -> np.ndarray:
        """(V, 3) displacement of the weights (the first ``len(weights)`` modes)."""
        w = np.asarray(weights, float)
        return np.tensordot(w, self.modes[: len(w)], axes=1)


def load_face_model(n_vertices: int, *, path: str | Path | None = None) -> FaceModel:
    """The identity modes shipped in ``resources/template`` (``ict_identity.npz`` and ``face_model.json``).

    Raises
    ------
    FaceModelError
        A missing file, modes of another vertex count than the template's (`n_vertices`), another frame.
    """
    npz = Path(path) if path is not None else resource_path("template", "ict_identity.npz")
    meta = npz.with_name("face_model.json")
    require_files((npz, meta), "face model", "scripts/build_face_model.py", FaceModelError)
    info = lps_document(meta, FaceModelError)
    with np.load(npz, allow_pickle=False) as data:
        if "modes" not in data.files:
            raise FaceModelError(f"{npz}: no array 'modes'")
        modes = data["modes"].astype(np.float64)
    if modes.ndim != 3 or modes.shape[1:] != (n_vertices, 3):
        raise FaceModelError(f"{npz}: modes {modes.shape} do not fit a template of {n_vertices} vertices")
    return FaceModel(modes, info)


@lru_cache(maxsize=2)
def shipped_face_model(n_vertices: int) -> FaceModel:
    """The shipped identity modes, loaded once per process (27 MB as float64)."""
    return load_face_model(n_vertices)


def moved_points(mesh: Mesh, points: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """`points` on `mesh` moved with its vertices by `shape` (V, 3): each point keeps its triangle and
    barycentric weights."""
    tri, bary = surface_points(mesh, points)
    return _at(mesh.vertices + shape, mesh.faces, tri, bary)


def surface_points(mesh: Mesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point as a triangle of `mesh` and barycentric weights of its closest point there:
    ``(tri (N,), bary (N, 3))``, so that ``(mesh.vertices[mesh.faces[tri]] * bary[..., None]).sum(1)`` is it."""
    _, closest, tri = ClosestPoint(mesh).query(points)
    a, b, c = (mesh.vertices[mesh.faces[tri, k]] for k in range(3))
    v0, v1, v2 = b - a, c - a, closest - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01**2) > 1e-18, d00 * d11 - d01**2, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return tri, np.clip(np.stack([1.0 - v - w, v, w], axis=1), 0.0, 1.0)


def _at(per_vertex: np.ndarray, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Values per vertex (..., V, 3) interpolated at surface points: (..., N, 3)."""
    corners = per_vertex[..., faces[tri], :]  # (..., N, 3 corners, 3)
    return np.einsum("...nkc,nk->...nc", corners, bary)


@dataclass
class FaceFit:
    """The prior's fit: weights, the similarity to the targets and the chosen noise, and the figures saying
    whether the prior helps (leave-one-landmark-out)."""

    weights: np.ndarray  # (K,)
    similarity: Similarity  # template frame -> CT (LPS mm), for the morphed template
    sigma_mm: dict[str, float]  # noise SD in the CT's mm, per group of targets
    info: dict[str, Any]


def _posterior(jac: np.ndarray, r: np.ndarray, noise_var: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Under weights ~ N(0, I) and independent noise of variance `noise_var` (M,) per gap: the MAP weights, the
    hat matrix (the fitted gaps are ``hat @ r``) and the negative log evidence -log N(r; 0, J J^T + D) (MacKay
    1992) up to a constant, by the determinant lemma on the K x K posterior precision."""
    jd = jac / noise_var[:, None]
    chol = np.linalg.cholesky(np.eye(jac.shape[1]) + jac.T @ jd)
    solve = lambda b: np.linalg.solve(chol.T, np.linalg.solve(chol, b))  # noqa: E731
    jtr = jd.T @ r
    w = solve(jtr)
    hat = jac @ solve(jd.T)
    nle = 0.5 * (r @ (r / noise_var) - jtr @ w + np.sum(np.log(noise_var)) + 2.0 * np.sum(np.log(np.diag(chol))))
    return w, hat, float(nle)


def _noise_by_evidence(jac: np.ndarray, r: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """One noise SD per group of gaps (the named landmarks' depths, the arcs' interpolated ones), each chosen
    within SIGMA_RANGE_MM by maximum evidence; returns the variance per gap."""
    n_groups = int(groups.max()) + 1
    lo, hi = np.log(SIGMA_RANGE_MM[0]), np.log(SIGMA_RANGE_MM[1])

    def nle(log_sigma: np.ndarray) -> float:
        return _posterior(jac, r, np.exp(2.0 * log_sigma)[groups])[2]

    start = [np.clip(np.log(np.sqrt(np.mean(r[groups == g] ** 2)) + 1e-6), lo, hi) for g in range(n_groups)]
    res = minimize(nle, start, method="L-BFGS-B", bounds=[(lo, hi)] * n_groups)
    return np.exp(2.0 * res.x)[groups]


def _loo_rms(r: np.ndarray, hat: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Leave-one-target-out: RMS of each target's gap predicted from the others with the modes (the fit's own
    regularisation), the RMS without them (the gap itself), and the per-target errors with the modes."""
    loo = (r - hat @ r) / np.maximum(1.0 - np.diag(hat), 1e-9)
    return float(np.sqrt(np.mean(loo**2))), float(np.sqrt(np.mean(r**2))), np.abs(loo)


def ray_hits(mesh: Mesh, origins: np.ndarray, directions: np.ndarray, targets: np.ndarray, *,
             behind_mm: float, max_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Where each depth ray (skull point `origins` along unit `directions`, started `behind_mm` inside the bone)
    leaves `mesh` outwards nearest to its target, within `max_mm` of it: ``(ok (N,), tri (N,), corner weights
    (N, 3))``. A ray may cross the template several times (a lip, an eyelid, the nose's wing); every crossing up to
    `max_mm` past the target is looked at."""
    caster, face_normals = RayCaster(mesh), mesh.face_normals()
    n = len(origins)
    start = origins - behind_mm * directions
    along_target = np.einsum("ij,ij->i", targets - start, directions)
    best = np.full(n, np.inf)
    tri, bary = np.zeros(n, np.int64), np.zeros((n, 3))
    travelled = np.zeros(n)
    alive = np.ones(n, bool)
    for _ in range(MAX_CROSSINGS):
        if not alive.any():
            break
        idx = np.flatnonzero(alive)
        hits = caster.first_hit(start[idx] + (travelled[idx] + 1e-3)[:, None] * directions[idx], directions[idx])
        got = hits.hit
        at = travelled[idx] + 1e-3 + np.where(got, hits.distance, np.inf)
        facing = np.einsum("ij,ij->i", face_normals[np.maximum(hits.triangle, 0)], directions[idx]) > 0.3
        off = np.abs(at - along_target[idx])
        better = got & facing & (off <= max_mm) & (off < best[idx])
        k = idx[better]
        best[k] = off[better]
        tri[k] = hits.triangle[better]
        u, v = hits.barycentric[better, 0], hits.barycentric[better, 1]
        bary[k] = np.stack([1.0 - u - v, u, v], axis=1)
        travelled[idx] = np.where(got, at, travelled[idx])
        alive[idx] = got & (at <= along_target[idx] + max_mm)
    return np.isfinite(best), tri, bary


def fit_face_model(model: FaceModel, template: Mesh, skull_points: np.ndarray, directions: np.ndarray,
                   targets: np.ndarray, similarity: Similarity, *, names: list[str] | None = None,
                   groups: list[str] | None = None, behind_mm: float = 20.0,
                   max_mm: float = 30.0) -> FaceFit:  # fmt: skip
    """Fit the identity modes so that the template's surface, placed by `similarity` (the template's named
    landmarks to the targets, as without the prior), passes through the skin `targets` (N, 3, LPS mm), each on its
    depth ray (skull point along its unit direction).

    A depth marker says where the skin is along its ray, not which point of the template it is. Each round finds
    where every ray leaves the current morphed template nearest its target (rays that miss it, or meet it farther
    than `max_mm` from the target, sit the round out; after FREEZE_RAYS_AFTER rounds these template points are
    kept), then the MAP weights for the distances along the rays, the noise re-chosen by the evidence: one noise
    SD per group of targets (`groups`, a name per target, e.g. the named landmarks' table depths and the arcs'
    interpolated ones, which scatter differently; one group when None). The similarity stays: along the rays a
    scale and a mode that widens the face explain the same gaps, and the named landmarks are what fixes where the
    face sits. Stops when no weight moves by WEIGHT_TOL (or after ALTERNATIONS rounds; the record says which).
    """
    v0, faces, sim = template.vertices, template.faces, similarity
    group_names = list(dict.fromkeys(groups)) if groups is not None else ["targets"]
    group = np.array([group_names.index(g) for g in groups]) if groups is not None else np.zeros(len(targets), int)
    w = np.zeros(len(model.modes))
    n_t = directions @ sim.rotation  # the rays' directions in the template frame
    inv = (targets - sim.translation) @ sim.rotation / sim.scale  # the targets in the template frame
    rounds, converged, frozen = 0, False, False
    while rounds < ALTERNATIONS and not converged:
        rounds += 1
        if not frozen:
            current = Mesh(sim(v0 + model.shape(w)), faces)
            ok, tri, bary = ray_hits(current, skull_points, directions, targets, behind_mm=behind_mm, max_mm=max_mm)
            if ok.sum() < 4:
                raise FaceModelError(f"only {int(ok.sum())} depth rays meet the template; the face model needs 4")
            frozen = rounds == FREEZE_RAYS_AFTER
            x0 = _at(v0, faces, tri[ok], bary[ok])  # (M, 3) template frame
            a = np.einsum("kmc,mc->mk", _at(model.modes, faces, tri[ok], bary[ok]), n_t[ok])  # (M, K) along rays
            r = np.einsum("mc,mc->m", n_t[ok], inv[ok] - x0)  # the gaps along the rays
            g = group[ok]
        noise_var = _noise_by_evidence(a, r, g)
        w_new, hat, _ = _posterior(a, r, noise_var)
        converged = float(np.abs(w_new - w).max()) < WEIGHT_TOL
        w = w_new
    loo_model, loo_none, per = _loo_rms(r, hat)
    k = sim.scale  # template mm -> CT mm
    sigma = {name: round(float(np.sqrt(noise_var[g == i][0]) * k), 3) for i, name in enumerate(group_names)
             if np.any(g == i)}  # fmt: skip
    info: dict[str, Any] = {
        "model": "ict", "model_version": model.version, "modes": len(w),
        "model_source_sha256": (model.info.get("source") or {}).get("sha256"),
        "targets": len(targets), "targets_used": int(ok.sum()), "rounds": rounds, "converged": converged,
        "fit": "identity weights for the gaps along the depth rays between the similarity-aligned template and the "
               f"targets (crossings found anew for {FREEZE_RAYS_AFTER} rounds, then kept); the similarity is the "
               "named landmarks'",
        "regularisation": "noise SD per group of targets by maximum evidence (type-II likelihood) under weights "
                          "~ N(0, 1)",
        "sigma_mm": sigma,
        "weights_norm": round(float(np.linalg.norm(w)), 3),
        "along_ray_rms_mm": {"similarity_only": round(loo_none * k, 3),
                             "with_modes": round(float(np.sqrt(np.mean((r - a @ w) ** 2))) * k, 3)},
        "leave_one_out_rms_mm": {"with_modes": round(loo_model * k, 3), "similarity_only": round(loo_none * k, 3)},
    }  # fmt: skip
    if names is not None:
        used = [n for n, good in zip(names, ok, strict=True) if good]
        info["left_out"] = [n for n, good in zip(names, ok, strict=True) if not good]
        info["leave_one_out_worst_mm"] = {used[i]: round(float(per[i] * k), 2) for i in np.argsort(-per)[:5]}
    return FaceFit(w, sim, sigma, info)
