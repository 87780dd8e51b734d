"""The landmark warp of Kähler et al. 2003 §4.2: a similarity pre-alignment, then a thin-plate RBF.

f(p) = Σ c_i ‖p − p_i‖ + R p + t with Σ c_i = 0 and Σ c_i p_iᵀ = 0 (the 3-D biharmonic kernel φ(r) = r),
solved for all three coordinates at once by LU decomposition with partial pivoting.

References
----------
Kähler K, Haber J, Seidel H-P. Reanimating the dead: reconstruction of expressive faces from skull data.
ACM Trans Graph 22(3):554-561, 2003. doi:10.1145/882262.882307
Bookstein FL. Principal warps: thin-plate splines and the decomposition of deformations. IEEE TPAMI 11(6), 1989.
doi:10.1109/34.24792
Wahba G. Spline models for observational data. SIAM, 1990 (smoothing splines: the λI term). doi:10.1137/1.9781611970128
Umeyama S. Least-squares estimation of transformation parameters between two point patterns. IEEE TPAMI 13(4),
1991. doi:10.1109/34.88573
"""

from __future__ import annotations

import numpy as np
from scipy import linalg
from scipy.spatial.distance import cdist

from facerecon.volume.affine import Similarity, fit_similarity  # noqa: F401 - the warp's pre-alignment
from facerecon.volume.errors import FaceReconError


class WarpError(FaceReconError, ValueError):
    """Landmarks that cannot define a warp (too few, coplanar, coincident, non-finite)."""


def _check_pairs(source: np.ndarray, target: np.ndarray, names: list[str] | None) -> tuple[np.ndarray, np.ndarray]:
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if source.ndim != 2 or source.shape[1] != 3:
        raise WarpError(f"`source` must have shape (N, 3), got {source.shape}")
    if target.shape != source.shape:
        raise WarpError(f"`target` must have the shape of `source` {source.shape}, got {target.shape}")
    if not (np.all(np.isfinite(source)) and np.all(np.isfinite(target))):
        raise WarpError("landmark positions must be finite (undefined landmarks must be left out)")
    n = len(source)
    if n < 4:
        raise WarpError(f"At least 4 non-coplanar landmarks are needed for the warp; got {n}")
    centred = source - source.mean(0)
    scale = float(np.linalg.norm(centred, axis=1).max())
    if np.linalg.matrix_rank(centred, tol=1e-6 * max(scale, 1e-12)) < 3:
        raise WarpError(f"the {n} source landmarks are coplanar or collinear; the affine part is undetermined")
    d = np.linalg.norm(source[:, None, :] - source[None, :, :], axis=-1)
    d[np.diag_indices(n)] = np.inf
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if d[i, j] <= 1e-6 * max(scale, 1.0):
        label = (f"{names[i]!r} and {names[j]!r}" if names else f"#{i} and #{j}")
        raise WarpError(f"source landmarks {label} coincide ({d[i, j]:.2e} mm apart); the RBF system is singular")
    return source, target


class ThinPlateWarp:
    """The interpolating RBF warp taking `source` landmarks exactly onto `target` landmarks (or, with
    `smoothing`, near them: a pair with smoothing λ > 0 is approximated, the more loosely the larger λ).

    Parameters
    ----------
    source, target : (N, 3) ndarray
        Corresponding points in mm (N ≥ 4, not coplanar, no two source points coincident).
    names : list of str, optional
        Landmark names, used in error messages.
    smoothing : float or (N,) ndarray, optional
        Added to the kernel matrix's diagonal (mm): 0 interpolates a pair, more lets it go.

    Raises
    ------
    WarpError
        For degenerate landmark configurations.
    """

    def __init__(self, source: np.ndarray, target: np.ndarray, *, names: list[str] | None = None,
                 smoothing: np.ndarray | None = None):  # fmt: skip
        self.source, self.target = _check_pairs(source, target, names)
        self.smoothing = None if smoothing is None else np.broadcast_to(np.asarray(smoothing, float),
                                                                        (len(self.source),)).copy()  # fmt: skip
        # Work about the landmarks' centroid: CT coordinates run to ~2000 mm, which costs digits in the solve.
        self.centre = self.source.mean(0)
        src = self.source - self.centre
        n = len(src)
        a = np.zeros((n + 4, n + 4))
        a[:n, :n] = cdist(src, src)
        if smoothing is not None:  # per pair (mm): that pair is approximated, not interpolated (Wahba 1990)
            a[np.diag_indices(n)] += self.smoothing
        a[:n, n] = 1.0
        a[:n, n + 1 :] = src
        a[n, :n] = 1.0
        a[n + 1 :, :n] = src.T
        rhs = np.zeros((n + 4, 3))
        rhs[:n] = self.target
        lu = linalg.lu_factor(a, check_finite=False)  # LU with partial pivoting (LAPACK getrf)
        sol = linalg.lu_solve(lu, rhs, check_finite=False)
        self._src = src
        self.weights = sol[:n]  # c_i, (N, 3)
        self.linear = sol[n + 1 :].T  # R, (3, 3): f(p) includes R @ p
        self.translation = sol[n] - self.linear @ self.centre  # t in the original frame
        residual = np.abs(self(self.source) - self.target).max()
        exact = smoothing is None or not np.any(smoothing)
        if not np.isfinite(residual) or (exact and residual > 1e-6 * max(1.0, float(np.abs(self.target).max()))):
            raise WarpError(f"the RBF system is ill-conditioned (residual {residual:.2e} mm at the landmarks)")

    def jacobian(self, points: np.ndarray, *, chunk: int = 5000) -> np.ndarray:
        """The warp's derivative at (M, 3) `points`: (M, 3, 3), ``J[m, a, b] = d f_a / d p_b`` =
        sum_i c_ia (p - p_i)_b / |p - p_i| + R_ab (the kernel |r| has no derivative at a landmark itself; there
        the term is taken as 0)."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.empty((len(points), 3, 3))
        for a in range(0, len(points), chunk):
            d = (points[a : a + chunk] - self.centre)[:, None, :] - self._src[None]  # (m, N, 3)
            r = np.linalg.norm(d, axis=2, keepdims=True)
            u = np.divide(d, r, out=np.zeros_like(d), where=r > 1e-12)
            out[a : a + chunk] = np.einsum("mnb,na->mab", u, self.weights) + self.linear
        return out

    def __call__(self, points: np.ndarray, *, chunk: int = 20000) -> np.ndarray:
        """Warp (M, 3) points (mm)."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.empty_like(points)
        for a in range(0, len(points), chunk):
            p = points[a : a + chunk]
            out[a : a + chunk] = cdist(p - self.centre, self._src) @ self.weights + p @ self.linear.T + self.translation
        return out
