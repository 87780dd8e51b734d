"""The patient's body without what lies on it or under it (a perforated mask, a holder plate, a bite block), and
the neck cut of a scan that reaches the shoulders, on a phantom planning CT; the real planning CT end to end."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from facerecon.volume.body import find_body, neck_cut
from facerecon.volume.surfaces import extract_surfaces
from tests.phantoms import SOFT_HU, Ellipsoid, head_phantom

MASK_HU, PLATE_HU, BLOCK_HU = -250.0, 100.0, 400.0


def _planning_ct(*, nose: bool = False):
    """The head phantom dressed as in radiotherapy: a perforated thermoplastic mask 2 mm thick lying on the face
    (touching it over the front, 3 mm off elsewhere), a 12 mm holder plate pressed against the back of the head,
    and a dense bite block sticking 40 mm out of the front; with `nose`, a nose standing 25 mm out of the face
    above the block, through the mask."""
    ph = head_phantom(spacing=(1.2, 1.2, 1.5), direction=np.eye(3), table=False, debris=False)
    vol = ph.volume
    kk, jj, ii = np.meshgrid(*(np.arange(n) for n in vol.hu.shape), indexing="ij")
    pts = vol.index_to_lps(np.stack([ii, jj, kk], -1).reshape(-1, 3).astype(float)).reshape(*vol.hu.shape, 3)
    hu = vol.hu.astype(float)
    skin = ph.skin
    if nose:
        tip = skin.center + np.array([0.0, -skin.axes[1] - 25.0, -5.0])
        organ = Ellipsoid(tip + np.array([0.0, 27.0, 0.0]), np.array([11.0, 27.0, 20.0]))
        hu = np.where(organ.distance(pts) < 0, np.maximum(hu, SOFT_HU), hu)
    # The mask: a shell around the skin, its centre 3 mm behind the skin's, so it touches the face.
    mask_in = Ellipsoid(skin.center + np.array([0.0, 3.0, 0.0]), skin.axes + 3.0)
    mask_out = Ellipsoid(mask_in.center, mask_in.axes + 2.0)
    holes = (np.sin(pts[..., 0] / 2.0) * np.sin(pts[..., 2] / 2.0)) > 0.6
    shell = (mask_out.distance(pts) < 0) & (mask_in.distance(pts) > 0) & ~holes & (pts[..., 2] > skin.center[2] - 60)
    hu = np.where(shell & (hu < MASK_HU), MASK_HU, hu)
    # The holder: a plate behind the head touching it.
    back = skin.center[1] + skin.axes[1]
    plate = (pts[..., 1] > back - 1.0) & (pts[..., 1] < back + 11.0)
    hu = np.where(plate & (hu < PLATE_HU), PLATE_HU, hu)
    # The bite block: a 4 x 8 mm bar from the mouth 40 mm out to the front.
    mouth = skin.center + np.array([0.0, -skin.axes[1], -35.0])
    bar = (np.abs(pts[..., 0] - mouth[0]) < 4) & (np.abs(pts[..., 2] - mouth[2]) < 2) & \
          (pts[..., 1] > mouth[1] - 40) & (pts[..., 1] < mouth[1] + 15)  # fmt: skip
    hu = np.where(bar, BLOCK_HU, hu)
    return ph, replace(vol, hu=_noisy(hu)), (shell, plate, bar, mask_in) + ((organ,) if nose else ())


def _noisy(hu: np.ndarray) -> np.ndarray:
    """With scanner noise: air in a real CT is not one exact value (the histogram's padding rule relies on it)."""
    return np.round(hu + np.random.default_rng(3).normal(0.0, 10.0, hu.shape)).astype(np.int16)


@pytest.fixture(scope="module")
def planning():
    return _planning_ct()


def test_mask_holder_and_bite_block_are_left_out(planning):
    ph, vol, (shell, plate, bar, _) = planning
    found = find_body(vol, -480.0)
    body, info = found.voxels, found.info
    assert info["mask"]["found"] and info["mask"]["ml"] > 20
    head = ph.volume.hu > -480

    def kept(part):
        extra = body & part & ~head
        return extra.sum() / part.sum(), ph.skin.distance(vol.index_to_lps(np.argwhere(extra)[:, ::-1] * 1.0))

    # Where the plate is pressed into the head (1 mm over a disc ~12 mm across) the two are one solid, so the
    # plate within the core's reach of the head stays (2 % of it, within 12 mm of the skin); the rest goes.
    share, depth = kept(plate)
    assert share < 0.03 and depth.max() < 12.5
    # The bite block is followed into the head and the skin closed over where it entered: of its outer part
    # nothing stands out of the skin by more than a voxel (the partial-volume ramp; measured 1.4 mm, 2 % of the bar;
    # cut at the core's reach alone it was 2.5 mm, 6 %), and the report says what was taken.
    share, depth = kept(bar)
    assert share < 0.04 and depth.max() < vol.spacing.max() + 0.1
    (block,) = info["entering_objects"]["objects"]
    assert block["stands_out_mm"] > 30 and block["inside_removed_ml"] + block["inside_capped_ml"] > 0.05
    assert abs(block["centre_lps_mm"][2] - (ph.skin.center[2] - 35.0)) < 3.0  # at the mouth
    # Of the mask what lies on the skin (the front) or in the plate stays, about a tenth.
    share, _ = kept(shell)
    assert share < 0.15


def test_the_face_under_a_mask_keeps_its_nose():
    """The nose lies beyond the core's reach (it is narrower than the core's rounding): it is kept as the body's
    feature, while the mask standing off the head and the bite block's outer part are not. (The case this rule was
    made for, a face whose front the mask's pressed parts join to itself all round the head, is the real planning
    CT's: `tests/app/test_clinical.py` checks its nose.)"""
    ph, vol, (shell, _, bar, _, organ) = _planning_ct(nose=True)
    body = find_body(vol, -480.0).voxels
    pts = vol.index_to_lps(np.argwhere(vol.hu > -480)[:, ::-1] * 1.0)
    in_nose = (organ.distance(pts) < -1.0) & (ph.skin.distance(pts) > 0)  # its voxels outside the head
    kept = body[tuple(np.argwhere(vol.hu > -480)[in_nose].T)]
    assert in_nose.sum() > 2000 and kept.mean() > 0.99
    head = ph.volume.hu > -480
    standing_off = shell & ~(organ.distance(
        vol.index_to_lps(np.argwhere(np.ones(vol.hu.shape, bool))[:, ::-1] * 1.0)).reshape(vol.hu.shape) < 3.0)
    assert (body & standing_off & ~head).sum() < 0.15 * standing_off.sum()
    assert (body & bar & ~head).sum() < 0.1 * bar.sum()  # the bar's outer part: the nose does not carry it in


def test_the_skin_under_a_mask_lies_on_the_skin(planning):
    """Where the mask stands off the skin, the skin is where it was; where it lies on it (the front), the lattice
    is taken off: the surface lies on the skin but where the mask's bars run solid for more than the opening's
    width (6 mm: the phantom's perforations leave such stretches on the head's sides), never more than its
    thickness out; nothing of the bar sticks out."""
    ph, vol, (_, _, _, mask_in) = planning
    surf = extract_surfaces(vol, target_triangles=60_000)
    v = surf.skin.vertices
    d = ph.skin.distance(v)
    gap = -mask_in.distance(v)  # how far the mask's inner surface lies out from this point
    behind = v[:, 1] > ph.skin.center[1] + ph.skin.axes[1] - 15.0  # where the plate is pressed in
    free = (gap > 3.0) & ~behind
    assert free.sum() > 0.3 * len(v)
    assert np.percentile(np.abs(d[free]), 99) < 0.5 * vol.spacing.min() + 0.1  # the phantom's own accuracy
    # Measured: median 0.10 mm, 90th percentile 1.05 mm (the mask's outer side, as extracted: 0.94 / 1.70 mm).
    on = (gap < 0.5) & ~behind
    assert on.sum() > 0.1 * len(v)
    assert np.median(d[on]) < 0.3 and np.percentile(d[on], 90) < 1.3
    assert d[~behind].max() < 2.0 + 2 * vol.spacing.max()  # the mask's thickness and a ramp
    assert surf.info["body"]["mask"]["found"]
    under = surf.info["skin"]["under_mask"]
    assert under["applied"] and 0.5 < under["lowered_mm"]["p90_in_zone"] < 2.0


def test_no_neck_cut_on_a_head_only_scan(planning):
    ph, vol, _ = planning
    body = find_body(ph.volume, -480.0).voxels
    cut, info = neck_cut(ph.volume, body)
    assert cut is None and not info["cut"]


def test_a_scan_down_to_the_shoulders_is_cut_below_the_jaw():
    """Shoulders (a wide block of soft tissue with a clavicle bar) under the head: the bone surface stops above
    them and below the jaw."""
    ph = head_phantom(spacing=(2.0, 2.0, 2.0), direction=np.eye(3), table=False, debris=False)
    vol = ph.volume
    kk, jj, ii = np.meshgrid(*(np.arange(n) for n in vol.hu.shape), indexing="ij")
    pts = vol.index_to_lps(np.stack([ii, jj, kk], -1).reshape(-1, 3).astype(float)).reshape(*vol.hu.shape, 3)
    # Extend the field of view downwards by stacking a neck and shoulders under the head.
    z0 = pts[..., 2].min()
    extra_n = 90
    lower = np.full((extra_n, *vol.hu.shape[1:]), -1000.0)
    zs = z0 - 2.0 * (extra_n - np.arange(extra_n))
    x, y = pts[0, ..., 0], pts[0, ..., 1]
    cx, cy = ph.skin.center[:2]
    for n, z in enumerate(zs):
        neck = ((x - cx) / 40) ** 2 + ((y - cy) / 45) ** 2 < 1
        shoulders = (np.abs(x - cx) < 180) & (np.abs(y - cy) < 110) & (z < z0 - 60)  # cut by the field of view
        lower[n] = np.where(neck | shoulders, SOFT_HU, -1000.0)
        if z0 - 100 < z < z0 - 90:
            lower[n][(np.abs(x - cx) < 150) & (np.abs(y - cy + 30) < 6)] = 1200.0  # a clavicle
    upper = vol.hu.astype(float)  # the neck goes on up into the head
    neck_up = (((pts[..., 0] - cx) / 40) ** 2 + ((pts[..., 1] - cy) / 45) ** 2 < 1) & (pts[..., 2] < ph.skin.center[2])
    upper[neck_up & (upper < SOFT_HU)] = SOFT_HU
    hu = np.concatenate([lower, upper], axis=0)
    tall = replace(vol, hu=_noisy(hu), origin=vol.origin - np.array([0.0, 0.0, 2.0 * extra_n]))
    surf = extract_surfaces(tall, target_triangles=60_000)
    neck = surf.info["body"]["neck"]
    assert neck["cut"] and neck["bone_below_ml"] > 10  # the clavicle
    # The cut: 20 mm above the shoulders, but never nearer the top of the head than 240 mm (z0 - 60 here).
    assert surf.skull.vertices[:, 2].min() > z0 - 85  # nothing of the clavicle (z0 - 100 .. z0 - 90)
    jaw_bottom = ph.jaw_outer.center[2] - ph.jaw_outer.axes[2]
    assert surf.skull.vertices[:, 2].min() < jaw_bottom + 2  # the jaw is whole
