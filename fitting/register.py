"""Surface registration for the automatic landmarks: symmetry plane, similarity ICP and a smooth non-rigid fit.

Everything works on point samples of two surfaces (with unit normals) and k-d trees; no mesh topology is needed, so
partial skulls (a CT that stops above the vertex, a missing mandible) and extra bone (the cervical spine) are handled
by trimming the correspondences, not by cleaning the meshes.

* :func:`symmetry_plane` — the midsagittal plane as the fixed plane of the best reflection-plus-rigid-motion that
  maps the points onto themselves (mirror ICP, trimmed).
* :func:`similarity_icp` — scale, rotation and translation, trimmed symmetric point-to-point ICP.
* :func:`nonrigid` — a displacement field carried by Gaussian radial basis nodes on the moving surface, fitted
  coarse to fine to two-way closest-point correspondences that agree in normal direction (a smoothed ICP in the
  spirit of coherent point drift / Amberg's optimal-step ICP, without their solvers).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from facerecon.volume.affine import Similarity, fit_similarity
from facerecon.volume.progress import Progress, tick


def rotation_about(axis: np.ndarray, degrees: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


#: A start's plane replaces the first start's only if its mirror residual is lower by more than this fraction.
RESTART_GAIN = 0.01


def symmetry_plane(points: np.ndarray, *, guess_normal=(1.0, 0.0, 0.0), iterations: int = 200,
                   trim_pct: float = 85.0, restarts_deg: float = 0.0, progress: Progress | None = None) -> dict:
    """Symmetry plane ``n . x = d`` of a point cloud by mirror ICP.

    Mirror ICP can settle in a local optimum (measured on a planning CT: from the scanner's x axis a plane rolled
    2 degrees from the one with the lowest residual). With `restarts_deg`, four more starts tilt the guess by that
    angle about two axes across it; the plane with the lowest residual is taken if it is RESTART_GAIN lower than the
    first start's (so a well-posed cloud keeps the first start's plane exactly).
    """
    first = _symmetry_plane(points, guess_normal, iterations, trim_pct, progress)
    if restarts_deg <= 0:
        return first
    n0 = np.asarray(guess_normal, float) / np.linalg.norm(guess_normal)
    across = np.linalg.svd(n0[None])[2][1:]  # two unit axes perpendicular to the guess
    others = [_symmetry_plane(points, rotation_about(axis, sign * restarts_deg) @ n0, iterations, trim_pct, None)
              for axis in across for sign in (1.0, -1.0)]  # fmt: skip
    best = min(others, key=lambda p: p["residual_mm"])
    if best["residual_mm"] < (1.0 - RESTART_GAIN) * first["residual_mm"]:
        return {**best, "first_start_residual_mm": first["residual_mm"]}
    return first


def _symmetry_plane(points, guess_normal, iterations: int, trim_pct: float, progress: Progress | None) -> dict:
    """One start of :func:`symmetry_plane`.

    The points are reflected in the plane through their median with normal `guess_normal`, then a rigid motion is
    fitted, trimmed to the best `trim_pct` % of closest pairs each step, until it stops changing. The composite is a
    reflection; its fixed plane (the eigenvector of its linear part with eigenvalue -1) is the symmetry plane. The
    residual (mean distance of the kept pairs) says how symmetric the shape is.
    """
    tree = cKDTree(points)
    n0 = np.asarray(guess_normal, float) / np.linalg.norm(guess_normal)
    reflect = np.eye(3) - 2.0 * np.outer(n0, n0)
    A, b = reflect, 2.0 * float(np.median(points @ n0)) * n0
    dist = keep = None
    it = 0
    for it in range(iterations):  # noqa: B007 - reported
        tick(progress, it / iterations, "symmetry plane")
        moved = points @ A.T + b
        dist, idx = tree.query(moved)
        keep = dist <= np.percentile(dist, trim_pct)
        step = fit_similarity(moved[keep], points[idx[keep]], scale=False)
        A, b = step.rotation @ A, step.rotation @ b + step.translation
        if np.abs(step.rotation - np.eye(3)).max() < 1e-7 and np.abs(step.translation).max() < 1e-5:
            break
    w, vec = np.linalg.eigh(0.5 * (A + A.T))
    n = vec[:, 0] * (1.0 if vec[:, 0] @ n0 >= 0 else -1.0)
    mid = 0.5 * (points + points @ A.T + b)
    return {"normal": n, "d": float(np.mean(mid @ n)), "iterations": it + 1,
            "residual_mm": float(dist[keep].mean()), "eigenvalue": float(w[0])}  # fmt: skip


def _pairs(src, src_n, tree, dst, dst_n, max_dist, min_cos):
    dist, idx = tree.query(src, distance_upper_bound=max_dist, workers=-1)
    ok = np.isfinite(dist)
    idx = np.where(ok, idx, 0)
    if src_n is not None and dst_n is not None:
        ok &= np.einsum("ij,ij->i", src_n, dst_n[idx]) >= min_cos
    return ok, idx, dist


def similarity_icp(src: np.ndarray, src_n: np.ndarray, dst: np.ndarray, dst_n: np.ndarray, *,
                   init: Similarity, iterations: int = 60, max_dist: float = 20.0, trim_pct: float = 80.0,
                   min_cos: float = 0.3, scale: bool | float = True, weights: np.ndarray | None = None,
                   dst_tree: cKDTree | None = None,
                   progress: Progress | None = None) -> tuple[Similarity, dict]:  # fmt: skip
    """Trimmed two-way similarity ICP of `src` onto `dst`, starting from `init`.

    Each step pairs every source point with its closest target point and every target point with its closest source
    point, keeps pairs within `max_dist` whose normals agree (cos >= `min_cos`) and, of those, the best `trim_pct` %;
    then solves the weighted Procrustes problem. Returns the transform and ``{"residual_mm", "overlap", ...}``:
    `overlap` is the fraction of source points with a target within `max_dist` / 4; `residual_mm` is None when
    too few pairs were found. `scale`: True fits it, False keeps 1, a number keeps that. `weights` (one per source
    point; a target point's pair takes its partner's) lets a small region count as much as a large one.
    `progress` is called once per iteration (and may raise to stop the fit: the session's cancel does).
    """
    dst_tree = dst_tree or cKDTree(dst)
    w_src = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    T = init
    res = np.inf
    for it in range(iterations):
        tick(progress, it / iterations, "similarity ICP")
        moved, moved_n = T.apply(src), T.apply_vectors(src_n)
        ok_f, idx_f, d_f = _pairs(moved, moved_n, dst_tree, dst, dst_n, max_dist, min_cos)
        src_tree = cKDTree(moved)
        ok_b, idx_b, d_b = _pairs(dst, dst_n, src_tree, moved, moved_n, max_dist, min_cos)
        a = np.vstack([src[ok_f], src[idx_b[ok_b]]])
        b = np.vstack([dst[idx_f[ok_f]], dst[ok_b]])
        d = np.concatenate([d_f[ok_f], d_b[ok_b]])
        w = np.concatenate([w_src[ok_f], w_src[idx_b[ok_b]]])
        if len(d) < 20:
            break
        keep = d <= np.percentile(d, trim_pct)
        new = fit_similarity(a[keep], b[keep], w[keep], scale=scale)
        change = np.abs(new.apply(src[:200]) - T.apply(src[:200])).max()
        T = new
        res = float(d[keep].mean())
        if change < 0.01:
            break
    moved = T.apply(src)
    d_f, _ = dst_tree.query(moved)
    return T, {"residual_mm": None if not np.isfinite(res) else res, "overlap": float((d_f < max_dist / 4).mean())}


def nonrigid(src: np.ndarray, src_n: np.ndarray, dst: np.ndarray, dst_n: np.ndarray, *,
             sigmas=(30.0, 18.0, 10.0), iterations: int = 15, max_dist=(16.0, 10.0, 6.0),
             min_cos: float = 0.5, parts: np.ndarray | None = None, part_targets: dict[int, np.ndarray] | None = None,
             dst_tree: cKDTree | None = None, progress: Progress | None = None) -> tuple[np.ndarray, dict]:  # fmt: skip
    """Smoothly deform the points `src` (unit normals `src_n`) onto the surface sampled by `dst`.

    Coarse to fine over Gaussian widths `sigmas` (mm): each iteration pairs source and target points both ways
    (within that level's `max_dist`, normals agreeing by cos >= `min_cos`), gives each paired source point the mean
    residual of its pairs and moves every source point by the Gaussian-weighted mean of those residuals
    (normalised convolution). A point without partners nearby (anatomy the target lacks, bone the source lacks) is
    carried by its paired neighbours or, with none within a few sigma, stays. Returns ``(moved, info)`` with the
    per-point distance to the closest target point after the fit (`residual_mm`) and the per-level iterations.
    `parts` (one integer label per source point) keeps the field of each part to itself: the mandible's
    displacement is not averaged with the maxilla's across the teeth. `part_targets` (part label -> mask over
    `dst`) restricts a part's pairs to its own bone (the mandible's teeth to what the cranium does not cover).
    `progress` is called once per iteration.
    """
    parts = np.zeros(len(src), dtype=int) if parts is None else np.asarray(parts)
    dst_tree = dst_tree or cKDTree(dst)
    own = {k: (np.flatnonzero(m), cKDTree(dst[m])) for k, m in (part_targets or {}).items() if m.sum() >= 10}

    def residuals(cur, normals, md):
        if not own:
            return _residuals(cur, normals, dst, dst_n, dst_tree, md, min_cos)
        disp, has = np.zeros_like(cur), np.zeros(len(cur), bool)
        for k in np.unique(parts):
            mine = np.flatnonzero(parts == k)
            idx, tree = own.get(k, (None, dst_tree))
            d_, n_ = (dst, dst_n) if idx is None else (dst[idx], dst_n[idx])
            t_, h_ = _residuals(cur[mine], normals[mine], d_, n_, tree, md, min_cos)
            disp[mine[h_]], has[mine[h_]] = t_, True
        return disp[has], has
    cur = src.copy()
    normals = src_n.copy()
    levels = []
    for level, (sigma, md) in enumerate(zip(sigmas, max_dist, strict=True)):
        it = 0
        for it in range(iterations):  # noqa: B007 - reported
            tick(progress, (level + it / iterations) / len(sigmas), f"non-rigid fit, {sigma:g} mm")
            target, has = residuals(cur, normals, md)
            if has.sum() < 10:
                break
            step = np.zeros_like(cur)
            for k in np.unique(parts):
                mine, anchors = parts == k, has & (parts == k)
                if anchors.any():
                    step[mine] = smooth_displacement(cur[mine], cur[anchors], target[parts[has] == k], sigma)
            cur = cur + step
            if np.abs(step).max() < 0.05:
                break
        levels.append({"sigma_mm": sigma, "max_dist_mm": md, "iterations": it + 1})
        normals = moved_normals(src, src_n, cur)
    dist, _ = dst_tree.query(cur)
    _, paired = residuals(cur, normals, max_dist[-1] / 2.0)
    return cur, {"residual_mm": dist, "paired": paired, "levels": levels, "normals": normals}


def _residuals(cur, normals, dst, dst_n, dst_tree, max_dist, min_cos):
    ok_f, idx_f, _ = _pairs(cur, normals, dst_tree, dst, dst_n, max_dist, min_cos)
    ok_b, idx_b, _ = _pairs(dst, dst_n, cKDTree(cur), cur, normals, max_dist, min_cos)
    disp = np.zeros_like(cur)
    count = np.zeros(len(cur))
    disp[ok_f] += dst[idx_f[ok_f]] - cur[ok_f]
    count[ok_f] += 1
    np.add.at(disp, idx_b[ok_b], dst[ok_b] - cur[idx_b[ok_b]])
    np.add.at(count, idx_b[ok_b], 1)
    has = count > 0
    return disp[has] / count[has, None], has


def smooth_displacement(points: np.ndarray, anchors: np.ndarray, disp: np.ndarray, sigma: float, *,
                        min_weight: float = 1.0) -> np.ndarray:  # fmt: skip
    """Gaussian-weighted mean of the displacements `disp` known at `anchors`, evaluated at `points`.

    Weights are cut at 2 sigma; the denominator is at least `min_weight` (one coincident anchor), so a point far
    from every anchor moves less, not by a noisy average of a few distant ones.
    """
    # Anchors are pooled into cells of sigma / 2 first (mean position and displacement, weight = count): the field
    # is smooth at that scale, and the sums stay cheap for the coarse levels.
    cells = np.floor(anchors / (sigma / 2.0)).astype(np.int64)
    _, inv, count = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    pos = np.zeros((len(count), 3))
    vec = np.zeros((len(count), 3))
    for c in range(3):
        pos[:, c] = np.bincount(inv, anchors[:, c]) / count
        vec[:, c] = np.bincount(inv, disp[:, c]) / count
    a = cKDTree(points).sparse_distance_matrix(cKDTree(pos), 2.0 * sigma, output_type="coo_matrix")
    w = count[a.col] * np.exp(-(a.data**2) / (2.0 * sigma * sigma))
    num = np.stack([np.bincount(a.row, w * vec[a.col, c], minlength=len(points)) for c in range(3)], axis=1)
    den = np.bincount(a.row, w, minlength=len(points))
    return num / np.maximum(den, min_weight)[:, None]


def moved_normals(src: np.ndarray, src_n: np.ndarray, cur: np.ndarray, k: int = 12) -> np.ndarray:
    """Normals after a deformation: each point's local linear map (from its `k` neighbours) applied to its normal."""
    _, nb = cKDTree(src).query(src, k=k)
    a = src[nb] - src[:, None, :]
    b = cur[nb] - cur[:, None, :]
    ata = np.einsum("nki,nkj->nij", a, a) + 1e-6 * np.eye(3)
    m_t = np.linalg.solve(ata, np.einsum("nki,nkj->nij", a, b))  # rows: b ~ a @ M^T, so this is M^T
    n = np.linalg.solve(m_t, src_n[:, :, None])[:, :, 0]  # normals transform by M^-T
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    flip = np.einsum("ij,ij->i", n, src_n) < 0
    n[flip] *= -1
    return n


def subsample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of a roughly even subset of `points`, about `spacing` apart (first point of each grid cell)."""
    cells = np.floor(points / spacing).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return np.sort(first)
