"""No folds: where two targets disagree (close template points sent far apart), the interpolating warp turns
triangles over; the fit lets the pairs nearest the folds go, a little, and names them."""

from __future__ import annotations

import numpy as np

from facerecon.fitting.reconstruct import NOT_HONOURED_MM, folded, unfold
from facerecon.fitting.warp import ThinPlateWarp
from facerecon.volume.mesh import Mesh


def _sheet(n: int = 41, size: float = 100.0) -> Mesh:
    """A gently domed square sheet of triangles over the x-y plane, `size` mm across."""
    xs = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), _dome(x.ravel(), y.ravel())])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return Mesh(v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])]))


def _dome(x, y):
    return (np.asarray(x) ** 2 + np.asarray(y) ** 2) / 400.0


def _conflict():
    """Corners held, a ring of points held slightly off the plane, and two points 6 mm apart sent past each other
    (as a misplaced landmark next to a right one would be)."""
    xy = [(x, y) for x in (-50, 50) for y in (-50, 50)]
    xy += [(30 * np.cos(t), 30 * np.sin(t)) for t in np.linspace(0, 2 * np.pi, 9)[:-1]] + [(-3.0, 0.0), (3.0, 0.0)]
    src = np.array([[x, y, _dome(x, y)] for x, y in xy])
    dst = src.copy()
    dst[4:12, 2] += 2.0
    dst[-2, 0], dst[-1, 0] = 9.0, -9.0
    names = [f"c{i}" for i in range(4)] + [f"r{i}" for i in range(8)] + ["wrong", "right"]
    return src, dst, names


def test_a_conflict_folds_the_interpolating_warp_and_unfold_removes_it():
    base = _sheet()
    src, dst, names = _conflict()
    warp = ThinPlateWarp(src, dst, names=names)
    skin = Mesh(warp(base.vertices), base.faces)
    assert folded(base, skin).sum() > 20  # the two crossing targets turn the sheet over between them
    warp2, skin2, report = unfold(base, src, dst, names, warp, skin)
    assert not folded(base, skin2).any() and report["triangles"] == 0
    assert report["interpolating"] > 20 and report["smoothing_mm"] > 0
    # It says which pairs it could not honour: the crossing ones, and no far one.
    assert set(report["not_honoured"]) <= {"wrong", "right"} and report["not_honoured"]
    off = np.linalg.norm(warp2(src) - dst, axis=1)
    far = [i for i, n in enumerate(names) if n.startswith("c")]
    assert off[far].max() < NOT_HONOURED_MM


def test_a_fold_free_warp_is_left_as_it_is():
    base = _sheet()
    src, dst, names = _conflict()
    dst[-2], dst[-1] = src[-2] + [0, 0, 1.0], src[-1] + [0, 0, 1.0]
    warp = ThinPlateWarp(src, dst, names=names)
    skin = Mesh(warp(base.vertices), base.faces)
    warp2, skin2, report = unfold(base, src, dst, names, warp, skin)
    assert warp2 is warp and report == {"limit_deg": 60.0, "interpolating": 0, "triangles": 0, "smoothing_mm": 0.0,
                                        "approximated": [], "not_honoured": {}}


def test_a_live_refit_reuses_the_smoothing_without_searching():
    base = _sheet()
    src, dst, names = _conflict()
    warp = ThinPlateWarp(src, dst, names=names)
    skin = Mesh(warp(base.vertices), base.faces)
    _, skin_full, report = unfold(base, src, dst, names, warp, skin)
    _, skin_again, again = unfold(base, src, dst, names, warp, skin, reuse=report)
    assert again["reused"] and again["triangles"] == 0
    assert np.allclose(skin_again.vertices, skin_full.vertices, atol=1e-9)
