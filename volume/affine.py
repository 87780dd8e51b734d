"""The one similarity transform of facerecon and its one least-squares solver (Umeyama 1991).

References
----------
Umeyama S. Least-squares estimation of transformation parameters between two point patterns. IEEE TPAMI 13(4),
1991. doi:10.1109/34.88573
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """x ↦ scale · R x + t, in LPS mm."""

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points mapped (a single (3,) point comes back as (1, 3))."""
        return self.scale * np.atleast_2d(np.asarray(points, float)) @ self.rotation.T + self.translation

    __call__ = apply

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        """(N, 3) directions turned (not scaled, not moved)."""
        return np.atleast_2d(vectors) @ self.rotation.T

    def then(self, other: Similarity) -> Similarity:
        """`other` after `self`."""
        return Similarity(other.scale * self.scale, other.rotation @ self.rotation,
                          other.scale * other.rotation @ self.translation + other.translation)  # fmt: skip


def fit_similarity(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None, *,
                   scale: bool | float = True) -> Similarity:  # fmt: skip
    """Weighted least-squares similarity taking (N, 3) `source` onto `target` (Umeyama 1991).

    `scale`: True fits the scale, False keeps 1, a number keeps that scale (a rigid motion of an already scaled
    part). `weights` (N,) default to equal weights.
    """
    a, b = np.asarray(source, float), np.asarray(target, float)
    w = np.ones(len(a)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    da, db = a - ca, b - cb
    u, s, vt = np.linalg.svd((da * w[:, None]).T @ db)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T)) or 1.0])
    rot = vt.T @ d @ u.T
    if scale is True:
        k = float(np.trace(np.diag(s) @ d) / (w @ (da**2).sum(1)))
    else:
        k = 1.0 if scale is False else float(scale)
    return Similarity(k, rot, cb - k * rot @ ca)
