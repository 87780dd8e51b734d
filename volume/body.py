"""The patient's body in a CT, without what lies on it or under it: a thermoplastic mask, the couch, head
holders, a bite block, cables.

Planning CTs show the patient in treatment position: a perforated mask (a few hundred HU above air, a couple of mm
thick) pressed onto the face, the head on a holder on the couch, often a bite block in the mouth. At the skin's
level all of it is one connected piece with the skin. It is taken apart by thickness, in two scales, and then
by what enters it from outside:

1. **Thin things** — what a ball of radius `thin_mm` (2.5 mm, at least the largest voxel step) cannot fit into —
   form the mask, the couch's and holders' shells, cables, and the skin's own thin edges (ear rims, nostrils).
   Thin pieces that reach far (more than `wide_mm`, 120 mm: a mask spans the head, a couch shell the field of
   view), are dense (their 90th percentile above `dense_hu`, 200 HU: plastic and metal; skin, fat and cartilage
   read less) or stand off the body (most of them more than a thin radius from anything thick: where the mask
   lies on the skin it counts as thick and cuts the rest of it into pieces) are not the patient; the others are.
2. **Thick things** — the body's core, eroded by `core_mm` (10 mm) — is one piece per patient; the couch's
   plates and rails (thinner than 20 mm) vanish from it. The body is what lies within `core_mm` of the core,
   together with the features beyond that reach: soft pieces touching it that stay within FEATURE_MM (40 mm) of
   the core's reach (nose, ears, lips, the face's front wherever the core's rounding cut into it; a holder plate
   or couch reaches further), and dense pieces covered by them (nasal bones, the alveolar rim — not a bite
   block's outer part standing in the air).
3. **Objects entering it** — a dense piece left out that stands more than STANDS_OUT_MM out of the body and
   touches it (a bite block, a pin) is followed in through its own material and the skin closed over where it
   entered (:func:`_entering_objects`): between lips held apart by a block, the lips stay and the block does not.

Where the mask lies on the skin it cannot be told from skin by density; the voxels of its free parts
(:attr:`Body.mask_points`) tell where it is, and :func:`facerecon.volume.mask.skin_under_mask` takes its lattice
off the skin's surface there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy import ndimage as ndi

from .model import Volume

THIN_MM = 2.5
CORE_MM = 10.0
WIDE_MM = 120.0
DENSE_HU = 200.0
MASK_GAP_MM = 15.0
MASK_MIN_ML = 20.0  # a head mask 2 mm thick over 300 cm2 is 60 ml
COARSE_MM = 2.0  # the core is found on a grid about this fine (its scale is 10 mm)
FEATURE_MM = 40.0  # a nose stands 20-35 mm out from the cheeks; a plate or couch reaching further is not the body
WORK_MM = 2.0  # the whole body step works on a grid no finer than about this
STANDS_OUT_MM = 10.0  # a bite block, pin or plug stands this far out of the body; its own dense bits lie under skin
ENTERING_MM = 20.0  # such an object is followed this deep into the body: lips are 10-15 mm thick
MIN_OBJECT_ML = 0.02  # 20 voxels of 1 mm3; a pin 2 mm thick standing 10 mm out is 0.03 ml


def _edt(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    import edt

    return edt.edt(np.ascontiguousarray(mask), anisotropy=tuple(float(s) for s in spacing), parallel=2)


def _extents_mm(labels: np.ndarray, n: int, spacing: np.ndarray) -> np.ndarray:
    """Largest bounding-box side of each labelled piece, in mm (index 0 unused)."""
    out = np.zeros(n + 1)
    for i, sl in enumerate(ndi.find_objects(labels), start=1):
        if sl is not None:
            out[i] = max((s.stop - s.start) * q for s, q in zip(sl, spacing, strict=True))
    return out


def _fine(coarse: np.ndarray, step: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """A coarse-grid mask on the full grid (each coarse voxel covering its `step` block)."""
    out = coarse
    for axis, s in enumerate(step):
        if s > 1:
            out = np.repeat(out, s, axis=axis)
    out = out[: shape[0], : shape[1], : shape[2]]
    pad = [(0, n - m) for n, m in zip(shape, out.shape, strict=True)]  # a last partial block: its edge repeated
    return np.pad(out, pad, mode="edge") if any(p[1] for p in pad) else out


@dataclass(frozen=True)
class Body:
    """The patient's body in a CT (see :func:`find_body`)."""

    voxels: np.ndarray  # bool, shaped like ``volume.hu``
    info: dict[str, Any]
    mask_points: np.ndarray  # (N, 3) LPS mm: the centres of the mask's voxels standing off the body (may be empty)


def find_body(volume: Volume, level: float, *, thin_mm: float = THIN_MM, core_mm: float = CORE_MM,
              wide_mm: float = WIDE_MM, dense_hu: float = DENSE_HU) -> Body:  # fmt: skip
    """The patient's body at iso-level `level`, a summary of what was left out (see the module's notes), and
    where a thermoplastic mask was found standing off it.

    On grids finer than WORK_MM the body is found on every n-th voxel (n = WORK_MM // step; a 2 mm thick mask is
    still two samples thick on a 1 mm grid taken every second voxel) and carried back to the full grid; the skin's
    own voxels are never changed by that (only what lies outside the body is)."""
    spacing = np.asarray(volume.spacing, float)[::-1]
    step = np.maximum(1, np.floor(WORK_MM / spacing + 1e-6)).astype(int)
    if (step == 1).all():
        voxels, info, mask = _body_mask(volume, level, thin_mm, core_mm, wide_mm, dense_hu)
        return Body(voxels, info, volume.index_to_lps(np.argwhere(mask)[:, ::-1].astype(float)))
    sub = replace(volume, hu=volume.hu[:: step[0], :: step[1], :: step[2]],
                  spacing=np.asarray(volume.spacing, float) * step[::-1])  # fmt: skip
    coarse, info, mask = _body_mask(sub, level, thin_mm, core_mm, wide_mm, dense_hu)
    info["grid_step_voxels"] = step[::-1].tolist()
    # Grown by one coarse voxel before it is carried back: a fine voxel of the skin whose coarse sample fell just
    # outside must stay (else the skin would shrink by up to a coarse voxel, and every distance to it with it).
    grown = ndi.maximum_filter(coarse.view(np.uint8), size=3).view(bool)
    return Body(_fine(grown, step, volume.hu.shape) & (volume.hu > level), info,
                volume.index_to_lps((np.argwhere(mask) * step)[:, ::-1].astype(float)))


def _body_mask(volume: Volume, level: float, thin_mm: float, core_mm: float, wide_mm: float,
               dense_hu: float) -> tuple[np.ndarray, dict[str, Any], np.ndarray]:  # fmt: skip
    """Body voxels, summary, and the voxels of the mask's pieces that stand off the body."""
    t0 = time.perf_counter()
    hu = volume.hu
    spacing = np.asarray(volume.spacing, float)[::-1]  # array axes (k, j, i)
    inside = hu > level
    thin_r = max(thin_mm, float(spacing.max()))
    core = _edt(inside, spacing) > thin_r
    # Back out to the surface by the same radius (a box of that half-size, separable and quick: its corners reach
    # a little further, so a thin piece within about 1.7 radii of a thick one counts as thick).
    half = np.floor(thin_r / spacing + 1e-6).astype(int)
    thick = ndi.maximum_filter(core.view(np.uint8), size=tuple(2 * half + 1)).view(bool) & inside
    thin = inside & ~thick
    labels, n = ndi.label(thin, structure=np.ones((3, 3, 3), bool))
    wide = _extents_mm(labels, n, spacing) > wide_mm
    # Dense: more than a tenth of the piece above `dense_hu` (its 90th percentile is).
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    dense = np.bincount(labels[hu > dense_hu], minlength=n + 1) > 0.1 * sizes
    wide[0] = dense[0] = False
    # Where the mask is pressed on the skin it counts as thick and cuts the rest of it into pieces; those standing
    # off the body (most of their voxels more than a thin radius from anything thick) are the mask's too. The
    # body's own thin parts (an ear's or a nostril's rim) grow out of it.
    off = _edt(~thick, spacing) > thin_r
    standing_off = np.bincount(labels[off], minlength=n + 1) > 0.5 * sizes
    equipment = wide | dense | standing_off
    equipment[0] = False
    kept = inside & ~equipment[labels]
    # The core, on a coarser grid: one piece per patient.
    step = np.maximum(1, np.floor(COARSE_MM / spacing)).astype(int)
    coarse = kept[:: step[0], :: step[1], :: step[2]]
    cspacing = spacing * step
    deep = _edt(coarse, cspacing) > core_mm
    clabels, cn = ndi.label(deep)
    if cn == 0:
        return kept, {"found": False, "reason": f"nothing {2 * core_mm:g} mm thick at {level:.0f} HU",
                      "seconds": round(time.perf_counter() - t0, 2)}, np.zeros_like(kept)  # fmt: skip
    csizes = np.bincount(clabels.ravel())
    csizes[0] = 0
    from_core = _edt(clabels != int(np.argmax(csizes)), cspacing)
    reach = core_mm + float(cspacing.max())  # the body: within the core's depth of it (one coarse voxel's slack)
    near, around = _fine(from_core <= reach, step, hu.shape), _fine(from_core <= reach + 2 * cspacing.max(), step,
                                                                    hu.shape)  # fmt: skip
    body = kept & near
    beyond = _fine(from_core, step, hu.shape) - reach
    attach, features = _features(hu, inside, body, kept & ~near, around, beyond, dense_hu)
    body |= attach
    body, entering = _entering_objects(hu, body, inside & ~body & (hu > dense_hu), beyond, spacing, dense_hu)
    for obj in entering["objects"]:
        obj["centre_lps_mm"] = volume.index_to_lps(np.asarray(obj.pop("centre_kji"))[::-1]).round(1).tolist()
    vox = float(np.prod(spacing)) / 1000.0  # ml per voxel
    # A mask: wide thin pieces lying on the body (most of them within MASK_GAP_MM of its surface); couch and
    # holder shells lie further off.
    on_body = _fine(from_core <= core_mm + MASK_GAP_MM, step, hu.shape)
    lying_on = ~dense & (np.bincount(labels[on_body], minlength=n + 1) > 0.5 * sizes)
    mask_like = wide & lying_on
    mask_like[0] = False
    # Where the mask lies: its wide pieces, and the smaller ones standing off the body that its pressed parts cut
    # it into (over the eyes, beside the nose, under the chin).
    mask_parts = mask_like | (standing_off & lying_on)
    mask_parts[0] = False
    info = {
        "found": True,
        "level_hu": round(float(level), 1),
        "thin_mm": thin_r,
        "core_mm": core_mm,
        "mask": {"found": bool(sizes[mask_like].sum() * vox > MASK_MIN_ML), "pieces": int(mask_like.sum()),
                 "ml": round(float(sizes[mask_like].sum()) * vox, 1)},
        "other_wide_thin_pieces": int((wide & ~mask_like)[1:].sum()),
        "other_wide_thin_ml": round(float(sizes[1:][(wide & ~mask_like)[1:]].sum()) * vox, 1),
        "dense_thin_pieces": int(dense[1:].sum()),
        "dense_thin_ml": round(float(sizes[dense].sum()) * vox, 1),
        "features_ml": round((features["soft_voxels"] + features["dense_voxels"]) * vox, 1),
        "detached_ml": round((features["far_soft_voxels"] + features["exposed_dense_voxels"]) * vox, 1),
        "exposed_dense_ml": round(features["exposed_dense_voxels"] * vox, 1),
        "entering_objects": entering,
        "body_ml": round(float(body.sum()) * vox, 1),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    found = bool(info["mask"]["found"])
    info["mask"]["with_small_pieces_ml"] = round(float(sizes[mask_parts].sum()) * vox, 1)
    return body, info, (mask_parts[labels] if found else np.zeros_like(body))


def _features(hu: np.ndarray, inside: np.ndarray, body: np.ndarray, rest: np.ndarray, around: np.ndarray,
              beyond: np.ndarray, dense_hu: float) -> tuple[np.ndarray, dict[str, int]]:  # fmt: skip
    """Of what lies beyond the core's reach (`rest`; `beyond`: how far past it, mm), the body's own features: nose,
    ears, lips, the face's front wherever the core's rounding cut into it.

    Soft pieces touching the body's rim (`around`) are kept unless they reach more than FEATURE_MM beyond the core
    (a holder plate or the couch does; a nose, 20-35 mm out from the cheeks, does not). Dense voxels (above
    `dense_hu`) are judged apart: bone under the skin (nasal bones, the alveolar rim) is covered, less than half
    of what borders it is air; a bite block's outer part or a pin stands in the air."""
    structure = np.ones((3, 3, 3), bool)
    dense = rest & (hu > dense_hu)
    soft = rest & ~dense
    labels, n = ndi.label(soft, structure=structure)
    touching = np.bincount(labels[around & soft], minlength=n + 1) > 0
    far = np.zeros(n + 1, bool)
    far[np.unique(labels[soft & (beyond > FEATURE_MM)])] = True
    keep = touching & ~far
    keep[0] = False
    out = keep[labels]
    counts = {"soft_voxels": int(out.sum()), "far_soft_voxels": int((soft & ~out).sum())}
    kept_dense = np.zeros_like(dense)
    box = ndi.find_objects(dense.view(np.uint8))
    if box:
        # Within the dense voxels' bounding box, a voxel wider (the shell around them).
        sl = tuple(slice(max(b.start - 1, 0), b.stop + 1) for b in box[0])
        d_ = dense[sl]
        dlabels, dn = ndi.label(d_, structure=structure)
        shell = ndi.binary_dilation(d_, structure=structure) & ~d_
        owner = ndi.maximum_filter(dlabels, size=3)[shell]  # the dense piece a shell voxel borders (one of them)
        total = np.bincount(owner, minlength=dn + 1)
        air = np.bincount(owner[~inside[sl][shell]], minlength=dn + 1)
        on_body = np.bincount(owner[(body[sl] | out[sl])[shell]], minlength=dn + 1)
        covered = (on_body > 0) & (air < 0.5 * np.maximum(total, 1))
        covered[0] = False
        kept_dense[sl] = covered[dlabels]
    counts |= {"dense_voxels": int(kept_dense.sum()), "exposed_dense_voxels": int((dense & ~kept_dense).sum())}
    return out | kept_dense, counts


def _entering_objects(hu: np.ndarray, body: np.ndarray, left_out: np.ndarray, beyond: np.ndarray,
                      spacing: np.ndarray, dense_hu: float) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """The body without the inner parts of dense objects entering it from outside (a bite block between the
    lips, a pin, an ear plug), and a summary (`objects`: each one's centre, array index (k, j, i)).

    A dense piece left out of the body (`left_out`) that touches it and stands more than STANDS_OUT_MM out of
    the body's reach (a bite block's outer part; the body's own dense bits lie under its skin) is followed into
    the body through voxels of its own material (denser than `dense_hu`, no denser than the piece itself), at
    most ENTERING_MM from it. What it leaves is closed again wherever a ball wider than the object's thickness
    cannot enter from outside (Slicer's "closing (fill holes)"): between lips held apart by a block the skin is
    capped where the lips curve apart, and nothing of the block stands out of it."""
    structure = np.ones((3, 3, 3), bool)
    labels, n = ndi.label(left_out, structure=structure)
    summary: dict[str, Any] = {"method": f"dense pieces touching the body and standing over {STANDS_OUT_MM:g} mm "
                                         f"out of it, followed {ENTERING_MM:g} mm in through their own material; "
                                         "the gap closed by a ball wider than the object",
                               "objects": []}  # fmt: skip
    if n == 0:
        return body, summary
    boxes = ndi.find_objects(labels)
    vox = float(np.prod(spacing)) / 1000.0
    out_body = body
    for i, box in enumerate(boxes, start=1):
        grown_box = tuple(slice(max(b.start - 1, 0), b.stop + 1) for b in box)
        piece = labels[grown_box] == i
        if piece.sum() * vox < MIN_OBJECT_ML or beyond[grown_box][piece].max() <= STANDS_OUT_MM or \
                not (ndi.binary_dilation(piece, structure=structure) & body[grown_box]).any():  # fmt: skip
            continue
        top = float(np.percentile(hu[grown_box][piece], 99.5))
        thickness = 2.0 * float(_edt(np.pad(piece, 1), spacing).max())
        radius = 0.5 * thickness + float(spacing.max())
        pad = np.ceil((ENTERING_MM + radius) / spacing).astype(int) + 2
        sl = tuple(slice(max(b.start - p, 0), min(b.stop + p, n_)) for b, p, n_ in zip(box, pad, hu.shape,
                                                                                       strict=True))  # fmt: skip
        seeds, h, here = labels[sl] == i, hu[sl], out_body[sl]
        material = (here & (h > dense_hu) & (h <= top) & (_edt(~seeds, spacing) <= ENTERING_MM)) | seeds
        mlabels, _ = ndi.label(material, structure=structure)
        ids = np.unique(mlabels[seeds])
        inner = np.isin(mlabels, ids[ids > 0]) & here
        if not inner.any():
            continue
        without = here & ~inner
        cap = (_edt(_edt(~without, spacing) <= radius, spacing) > radius) & inner
        if out_body is body:
            out_body = body.copy()
        out_body[sl] = without | cap
        centre = np.argwhere(labels[box] == i).mean(0) + [s.start for s in box]
        summary["objects"].append({"centre_kji": centre.round(1).tolist(),
                                   "outside_ml": round(float(piece.sum()) * vox, 2),
                                   "stands_out_mm": round(float(beyond[grown_box][piece].max()), 1),
                                   "material_hu_up_to": round(top, 1), "thickness_mm": round(thickness, 1),
                                   "inside_removed_ml": round(float((inner & ~cap).sum()) * vox, 2),
                                   "inside_capped_ml": round(float(cap.sum()) * vox, 2),
                                   "cap_radius_mm": round(radius, 1)})  # fmt: skip
    return out_body, summary


SHOULDER_RATIO = 1.6  # a slice this much wider than the head is below the neck (shoulders)
ABOVE_SHOULDERS_MM = 20.0
HEAD_HEIGHT_MM = 240.0  # vertex to menton is 200-260 mm in adults: no cut nearer the top than this


def neck_cut(volume: Volume, body: np.ndarray) -> tuple[int | None, dict[str, Any]]:
    """The first slice index (along the array axis nearest the patient's head-foot axis) that lies below the neck,
    or None when the scan does not reach the shoulders: the body's cross-section, from the top of the head down,
    grows to the head's largest, narrows at the neck and widens at the shoulders (more than `SHOULDER_RATIO` times
    the head's); the cut lies `ABOVE_SHOULDERS_MM` above that level, which is below the mandible on an adult (the
    shoulders lie at C7-T1, the mandible's lowest point at C2-C3, 60-100 mm higher), and never nearer the top of
    the head than `HEAD_HEIGHT_MM`."""
    axis = int(np.argmax(np.abs(volume.direction[2])))  # index axis (i, j, k) nearest patient S
    cos = float(volume.direction[2, axis])
    if abs(cos) < 0.7:
        return None, {"cut": False, "reason": "no index axis within 45 degrees of the head-foot axis"}
    arr_axis = 2 - axis  # hu is indexed (k, j, i)
    spacing = float(volume.spacing[axis])
    others = [float(volume.spacing[a]) for a in range(3) if a != axis]
    area = body.sum(axis=tuple(a for a in range(3) if a != arr_axis)) * others[0] * others[1] / 100.0  # cm2
    order = np.arange(len(area)) if cos < 0 else np.arange(len(area))[::-1]  # from the top of the head down
    width = max(1, int(round(10.0 / spacing)))
    smooth = np.convolve(area, np.ones(width) / width, mode="same")[order]
    present = np.flatnonzero(smooth > 20.0)
    if present.size == 0:
        return None, {"cut": False, "reason": "no body cross-section over 20 cm2"}
    top, head_len = int(present[0]), int(round(150.0 / spacing))  # the head: its first 150 mm from the top
    head_max = float(smooth[top : top + head_len].max())
    wider = np.flatnonzero(smooth[top + head_len :] > SHOULDER_RATIO * head_max)
    if wider.size:
        n = top + head_len + int(wider[0])
        # Never higher than HEAD_HEIGHT_MM below the top: with the head bent forward (or a short neck) the body
        # widens at the level of the jaw, and the cut would take the chin.
        level = max(n - int(round(ABOVE_SHOULDERS_MM / spacing)), top + int(round(HEAD_HEIGHT_MM / spacing)))
        if level >= len(smooth):
            return None, {"cut": False, "reason": f"the body widens within {HEAD_HEIGHT_MM:g} mm of the top of the "
                                                  "head and the scan ends before that depth"}  # fmt: skip
        cut = int(order[level])
        return cut, {"cut": True, "head_cross_section_cm2": round(head_max, 1),
                     "shoulder_cross_section_cm2": round(float(smooth[n]), 1), "cut_index": cut,
                     "cut_axis": "ijk"[axis], "cut_mm_below_top": round(float((level - top) * spacing), 1)}  # fmt: skip
    return None, {"cut": False, "reason": "the body does not widen into shoulders"}


def below(volume: Volume, cut: int, info: dict[str, Any]) -> tuple[slice, ...]:
    """The array region below a :func:`neck_cut` (towards the feet)."""
    axis = "ijk".index(info["cut_axis"])
    arr_axis = 2 - axis
    towards_feet = slice(0, cut) if volume.direction[2, axis] > 0 else slice(cut + 1, None)
    return tuple(towards_feet if a == arr_axis else slice(None) for a in range(3))
