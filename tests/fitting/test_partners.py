"""Skin partners on the depth rays: a tissue depth says how far out along its ray the skin is; where the warp has
laid a fold of skin over the ray, the template point the ray first leaves through becomes the landmark's partner,
instead of the template landmark lying under the fold."""

from __future__ import annotations

import numpy as np

from facerecon.fitting.reconstruct import folded, partners_on_rays
from facerecon.fitting.warp import ThinPlateWarp
from facerecon.volume.mesh import Mesh

from .test_folds import _conflict, _dome, _sheet


def _rays(dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skull points 10 mm under the sheet, straight below each target, their rays up."""
    s = dst.copy()
    s[:, 2] = _dome(dst[:, 0], dst[:, 1]) - 10.0
    return s, np.tile([0.0, 0.0, 1.0], (len(s), 1))


def test_partners_where_the_rays_first_leave_the_skin_undo_the_fold():
    base = _sheet()
    src, dst, names = _conflict()  # two points 6 mm apart sent past each other (9 mm each way)
    s, normals = _rays(dst)
    warp = ThinPlateWarp(src, dst, names=names)
    skin = Mesh(warp(base.vertices), base.faces)
    assert folded(base, skin).sum() > 20
    movable = np.array([not n.startswith("c") for n in names])  # the corners stand for feature landmarks
    p, warp2, skin2, record = partners_on_rays(base, skin, warp, names, movable, s, normals, src, dst)
    assert not folded(base, skin2).any()
    # The crossing pair took the template points their rays first leave through, outside the fold (beyond 9 mm);
    # the ring, never folded over, stays within half a millimetre; the corners are not moved at all.
    assert set(record["moved_mm"]) >= {"wrong", "right"} and min(abs(p[-2:, 0])) > 9.0
    assert max(v for k, v in record["moved_mm"].items() if k[1:].isdigit() and k[0] == "r") < 0.5
    np.testing.assert_array_equal(p[:4], src[:4])
    np.testing.assert_allclose(warp2(p), dst, atol=1e-6)  # and the warp still reaches every target


def test_without_folds_the_partners_stay():
    """The warp sends each template landmark to its target on its ray, so the ray leaves the skin there: nothing
    to change."""
    base = _sheet()
    src, dst, names = _conflict()
    dst[-2], dst[-1] = src[-2] + [0, 0, 1.0], src[-1] + [0, 0, 1.0]
    s, normals = _rays(dst)
    warp = ThinPlateWarp(src, dst, names=names)
    skin = Mesh(warp(base.vertices), base.faces)
    p, _, _, record = partners_on_rays(base, skin, warp, names, np.ones(len(names), bool), s, normals, src, dst)
    np.testing.assert_allclose(p, src, atol=0.05)
    assert max(record["moved_mm"].values(), default=0.0) < 0.05
