"""The steps of a case: load, extract, detect landmarks, fit, refit, evaluate.

Each step takes the case and (through the case) its options, a `progress` callback ``(fraction, message)`` and a
:class:`~facerecon.volume.progress.CancelToken`, and returns the object it made; it prints nothing and writes no
file. A step computes into local variables and stores its product in the case only when it has finished, so a
cancelled or failed step (:class:`~facerecon.volume.errors.Cancelled`, or any other error) leaves the case as it
was. A step runs what it depends on when that is missing or outdated (fit extracts the surfaces first), and
reuses it when it is current (evaluate takes the true skin the extraction already made).

The command line, the benchmark, ``validate``, the tests and the workstation all call these functions; none of
them repeats the chain.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from facerecon.fitting.autolandmarks import (
    Detection,
    DetectOptions,
    FieldOfView,
    LandmarkError,
    Registration,
    detect_landmarks,
    made_on,
    register_atlas,
)
from facerecon.fitting.evaluate import depths_along, measured_depths, summary, true_depths
from facerecon.fitting.evaluate import evaluate as evaluate_surfaces
from facerecon.fitting.geometry import ClosestPoint
from facerecon.fitting.hints import Guides
from facerecon.fitting.reconstruct import Reconstruction, ReconstructionError, depth_directions, reconstruct
from facerecon.fitting.reconstruct import refit as refit_core
from facerecon.fitting.skull_atlas import load_atlas
from facerecon.fitting.skull_parts import isolate_skull
from facerecon.fitting.tables import DepthTable, MeasuredDepths
from facerecon.volume.errors import FaceReconError
from facerecon.volume.io import load_volume
from facerecon.volume.model import Volume
from facerecon.volume.progress import CancelToken, Progress, monitor, scaled, tick
from facerecon.volume.surfaces import Surfaces, extract_surfaces

from .case import Case, Landmark, TrueSkinComparison

#: Template regions compared with the true skin in the reconstruction's quick figure (evaluate reports by region).
FACE_REGIONS = ("face", "lips", "nose", "eyebrows")


class StepError(FaceReconError, ValueError):
    """A step asked for in a state that cannot give it (no input, no landmarks, ...)."""


def _timed(case: Case, step: str, t0: float, **parts: float) -> None:
    case.timings[step] = {**{k: round(v, 4) for k, v in parts.items()}, "total": round(time.perf_counter() - t0, 4)}


def load(case: Case, *, progress: Progress | None = None, cancel: CancelToken | None = None) -> Volume:
    """The case's CT as a :class:`Volume` (read once per input and series)."""
    if case.input is None:
        raise StepError("the case has no input CT; open a DICOM folder or a volume file first")
    key = (case.input, case.extract_choice.series_uid)
    if case.volume is not None and case.volume_key == key:
        return case.volume
    t0 = time.perf_counter()
    volume = load_volume(case.input, series_uid=case.extract_choice.series_uid, progress=monitor(progress, cancel))
    case.volume, case.volume_key = volume, key
    case.field_of_view = FieldOfView.of(volume)
    case.axes_known = bool(volume.meta.get("orientation_known", True))
    case.input_record = None  # the hash of a detached header lists the data files the volume names
    _timed(case, "load", t0)
    return volume


def extract(case: Case, *, progress: Progress | None = None, cancel: CancelToken | None = None) -> Surfaces:
    """Skin and skull of the case's CT (reused while current)."""
    if case.surfaces is not None and case.is_current("surfaces"):
        return case.surfaces
    mon = monitor(progress, cancel)
    t0 = time.perf_counter()
    volume = load(case, progress=scaled(mon, 0.0, 0.3))
    t = time.perf_counter()
    c = case.extract_choice
    surfaces = extract_surfaces(volume, skin_hu=c.skin_hu, bone_hu=c.bone_hu, target_triangles=c.target_triangles,
                                smooth_iterations=c.smooth_iterations, min_piece_fraction=c.min_piece_fraction,
                                progress=scaled(mon, 0.3, 1.0))  # fmt: skip
    t_iso = time.perf_counter()
    surfaces = _skull_proper(case, surfaces, progress=scaled(mon, 0.9, 1.0))
    case.surfaces = surfaces
    case.mark_made("surfaces")
    _timed(case, "extract", t0, load=t - t0, surfaces=time.perf_counter() - t, skull_proper=time.perf_counter() - t_iso)
    return surfaces


def _skull_proper(case: Case, surfaces: Surfaces, *, progress: Progress | None = None) -> Surfaces:
    """`surfaces` with the skull made cranium and mandible only (:func:`isolate_skull`); the other bone is kept in
    ``surfaces.other_bone`` and the registration for :func:`detect`."""
    atlas, recorded = load_atlas(), case.recorded_registration
    if recorded is not None and recorded.info.get("made_on") != made_on(
            atlas, surfaces.skull, DetectOptions(axes_known=case.axes_known)):
        recorded = None  # made on another bone surface (other levels, another CT, other code): registered again
    try:
        skull, other, reg, info = isolate_skull(surfaces.skull, atlas, axes_known=case.axes_known,
                                                registration=recorded, progress=progress)  # fmt: skip
    except LandmarkError as exc:
        surfaces.info["skull"]["isolation"] = {"skipped": str(exc)}
        return surfaces
    surfaces = replace(surfaces, skull=skull, other_bone=other, info=dict(surfaces.info))
    surfaces.info["skull"] = {**surfaces.info["skull"], "isolation": info, "triangles": skull.n_triangles,
                              "vertices": len(skull.vertices), "area_mm2": round(skull.area(), 1)}  # fmt: skip
    case.skull_registration = (skull, reg)
    return surfaces


def register(case: Case, *, progress: Progress | None = None, cancel: CancelToken | None = None) -> Registration:
    """The reference skull registered to the case's skull (what tells the mandible and its condyles apart): the
    extraction's, one a folder kept with its skull (``registration.npz``), or made again for a skull read back
    without one (~4 s on the sample)."""
    surfaces = extract(case, progress=progress, cancel=cancel)
    if case.registration is not None:
        return case.registration
    t0 = time.perf_counter()
    reg = register_atlas(load_atlas(), surfaces.skull, DetectOptions(axes_known=case.axes_known),
                         progress=monitor(progress, cancel))  # fmt: skip
    case.skull_registration = (surfaces.skull, reg)
    _timed(case, "register", t0)
    return reg


def detect(case: Case, *, progress: Progress | None = None, cancel: CancelToken | None = None,
           keep_placed: bool = True) -> Detection:  # fmt: skip
    """Automatic skull landmarks (reference-skull registration and rules) as the case's landmarks.

    Landmarks the examiner placed stay (`keep_placed`); the others become ``automatic`` with their confidence and
    reason, or ``undefined`` with the reason. The measured guides become the case's guides unless the examiner's
    own are loaded or edited.
    """
    mon = monitor(progress, cancel)
    t0 = time.perf_counter()
    start = 0.0
    if not case.is_current("surfaces") or case.field_of_view is None:
        extract(case, progress=scaled(mon, 0.0, 0.6))
        load(case)  # the field of view (a no-op when extract read the CT)
        start = 0.6
    t = time.perf_counter()
    det = detect_landmarks(case.surfaces.skull, field_of_view=case.field_of_view, atlas=load_atlas(),
                           options=DetectOptions(axes_known=case.axes_known),
                           registration=case.registration, volume=case.volume,
                           progress=scaled(mon, start, 1.0))  # fmt: skip
    mon(1.0, "landmarks placed")
    lm = det.landmarks
    chosen: dict[str, Landmark] = {}
    for i, name in enumerate(lm.names):
        old = case.landmarks.get(name)
        if keep_placed and old is not None and old.status == "placed":
            chosen[name] = old
        elif lm.status[i] == "undefined":
            chosen[name] = Landmark(name, None, "undefined", 0.0, det.reasons[name])
        else:
            chosen[name] = Landmark(name, lm.points_lps[i], "automatic", det.confidence[name], det.reasons[name])
    case.set_landmarks(chosen, {"kind": "automatic", "method": det.summary()["method"]})
    if case.guides_source.get("kind") not in ("file",) and not case.guides_source.get("edited"):
        case.set_guides(Guides(dict(det.guides), source="automatic (facerecon landmarks)",
                               info={"notes": det.guide_notes}), {"kind": "automatic"})  # fmt: skip
    case.detection = det
    case.mark_made("detection")
    _timed(case, "detect", t0, detect=time.perf_counter() - t)
    return det


def fit(case: Case, *, progress: Progress | None = None, cancel: CancelToken | None = None) -> Reconstruction:
    """Fit the template to the skull from the case's landmarks, table and guides (paper §3-4)."""
    mon = monitor(progress, cancel)
    t0 = time.perf_counter()
    if not case.is_current("surfaces"):
        extract(case, progress=scaled(mon, 0.0, 0.6))
    if case.volume is None and case.input is not None and case.input.exists():
        load(case, progress=scaled(mon, 0.6, 0.65))  # the skin-skull check asks the CT itself
    landmarks = case.landmark_set()
    if not case.defined_landmarks():
        raise StepError("no skull landmarks are placed; place them or run the automatic landmarks first")
    mon(0.7, "fitting the template")
    t = time.perf_counter()
    ctx = case.skull_context()
    t_ctx = time.perf_counter() - t
    t = time.perf_counter()
    result = _reconstruct(case, ctx, landmarks)
    t_fit = time.perf_counter() - t
    mon(0.9, "comparing with the true skin")
    t = time.perf_counter()
    quick = versus_true_skin(case, result)
    case.reconstruction, case.versus_true_skin = result, quick
    case.mark_made("reconstruction")
    _timed(case, "fit", t0, skull_context=t_ctx, reconstruct=t_fit, versus_true_skin=time.perf_counter() - t)
    return result


def _reconstruct(case: Case, ctx, landmarks, *, from_ct: bool | None = None) -> Reconstruction:
    return reconstruct(ctx, landmarks, case.template, depth_table(case, ctx, landmarks, from_ct=from_ct),
                       case.reconstruct_options(), case.guides)  # fmt: skip


def depth_table(case: Case, ctx, landmarks, *, from_ct: bool | None = None) -> DepthTable:
    """The depths the fit uses: the case's table, or (`from_ct`, by default the fit choice's `depths_from_ct`)
    each landmark's depth measured on the case's own skin along the direction the fit uses (left and right
    apart), the table standing in where the ray meets no skin. For validation only: it says so wherever it goes."""
    table = case.table
    if not (case.fit_choice.depths_from_ct if from_ct is None else from_ct):
        return table
    options = case.reconstruct_options()
    names = [n for n in landmarks.names if n in landmarks]
    directions = depth_directions(ctx, options, names, np.array([landmarks[n] for n in names]))
    measured = measured_depths(landmarks, dict(zip(names, directions, strict=True)), case.surfaces.skin)
    return MeasuredDepths("ct-measured", {}, {}, measured=measured, base=table, along=depths_along(case.surfaces.skin))


def refit(case: Case, landmark: str | None = None, skull_point_lps: np.ndarray | None = None, *,
          guide: str | None = None, guide_point_lps: np.ndarray | None = None) -> Reconstruction:  # fmt: skip
    """Move one skull landmark (or one guide point) and refit fast (tens of ms): the moved landmark's target is
    recomputed and the hints and the last warp redone (:func:`facerecon.fitting.reconstruct.refit`). Without
    `skull_point_lps` the landmark is taken where the case has it (after an edit made otherwise, e.g. an undo).
    Falls back to a full :func:`fit` when there is no current reconstruction to start from, or the landmark is
    new to it or no longer placed.
    """
    if landmark is not None and skull_point_lps is not None:
        case.place_landmark(landmark, skull_point_lps)
    if guide is not None:
        case.move_guide(guide, guide_point_lps)
    result = case.reconstruction
    others_current = case.is_current("reconstruction", ("input", "table", "fit"))
    lm = case.landmarks.get(landmark) if landmark is not None else None
    if (result is None or result.hint_base is None or not others_current
            or (landmark is not None and (landmark not in result.hint_base.pair_names or not lm.defined))):
        return fit(case)
    t0 = time.perf_counter()
    result = refit_core(result, case.skull_context(), case.reconstruct_options(), case.guides, landmark=landmark,
                        skull_point_lps=None if lm is None else lm.point_lps)  # fmt: skip
    case.reconstruction = result
    case.mark_made("reconstruction")
    _timed(case, "refit", t0)
    return result


def versus_true_skin(case: Case, result: Reconstruction) -> dict:
    """The quick figure of a fit: signed distance of the template's face-region vertices to the true skin of the
    same CT (vertex-weighted, one direction; ``evaluate`` gives the full comparison)."""
    template = case.template
    codes = [c for c, n in template.region_names.items() if n in FACE_REGIONS]
    mask = np.isin(template.region, codes)
    signed, _, _ = ClosestPoint(case.surfaces.skin).signed(result.mesh.vertices[mask])
    s = summary(signed, decimals=None)
    return {
        "regions": [template.region_names[c] for c in codes],
        "vertices": int(mask.sum()),
        **{k: round(s[k], 2) for k in ("mean_abs_mm", "median_abs_mm", "rms_mm", "mean_signed_mm")},
        **{k: round(s[k], 1) for k in ("within_2_5mm_pct", "within_5mm_pct")},
        "max_abs_mm": round(s["hausdorff_mm"], 2),
        "method": "reconstruction vertices -> exact closest point on the true skin (vertex-weighted, one direction)",
        "sign": "positive = reconstruction outside the true skin",
    }


def evaluate(case: Case, *, progress: Progress | None = None, cancel: CancelToken | None = None) -> TrueSkinComparison:
    """Compare the reconstruction with the true skin: exact signed distances both ways over the face region and
    its sub-regions (from the skull landmarks), and the true depth at each landmark. The true skin is the case's own
    extraction unless :meth:`Case.set_truth` named another CT (extracted at the same iso-levels)."""
    mon = monitor(progress, cancel)
    t0 = time.perf_counter()
    if case.reconstruction is None:
        raise StepError("nothing to evaluate: the case has no reconstruction yet (run the fit)")
    if not case.is_current("reconstruction"):
        fit(case, progress=scaled(mon, 0.0, 0.5))
    if not case.is_current("surfaces"):
        extract(case, progress=scaled(mon, 0.0, 0.5))
    result = case.reconstruction
    truth = case.truth if case.truth is not None and _differs(case.truth, case.input) else None
    if truth is None:
        skin, thresholds = case.surfaces.skin, case.surfaces.thresholds
    else:
        mon(0.05, f"true skin from {truth.name}")
        th = case.surfaces.thresholds
        volume = load_volume(truth, progress=scaled(mon, 0.05, 0.2))
        other = extract_surfaces(volume, skin_hu=th.skin, bone_hu=th.bone, progress=scaled(mon, 0.2, 0.6))
        skin, thresholds = other.skin, other.thresholds
    mon(0.6, "exact distances")
    landmarks = case.landmark_set()
    evaluation = evaluate_surfaces(result.mesh, skin, landmarks)
    mon(0.9, "true depths")
    depths = {k: v["depth_mm"] for k, v in result.depths.items()}
    normals = {k: v["normal"] for k, v in result.depths.items()}
    rows = true_depths(landmarks, normals, depths, skin)
    if case.fit_choice.depths_from_ct:
        mon(0.95, "the table's fit beside the perfect depths")
        if case.volume is None and case.input is not None and case.input.exists():
            load(case)  # the skin-skull check asks the CT itself
        with_table = _reconstruct(case, case.skull_context(), landmarks, from_ct=False)
        evaluation.metrics["decomposition"] = decomposition(
            evaluate_surfaces(with_table.mesh, skin, landmarks).metrics, evaluation.metrics)
        # The landmark rows: the table's depth (the fit beside) against the one measured (this fit's).
        rows = true_depths(landmarks, normals, {k: v["depth_mm"] for k, v in with_table.depths.items()}, skin)
    comparison = TrueSkinComparison(evaluation, rows, truth, thresholds.as_dict(), skin)
    case.comparison = comparison
    case.mark_made("evaluation")
    _timed(case, "evaluate", t0)
    tick(progress, 1.0, "evaluation done")
    return comparison


DECOMPOSITION_NOTE = ("the same landmarks, directions and fit with the table's depths and with the depths measured "
                      "on this CT (at the named landmarks and at the extra ones on the arcs): the perfect-depth "
                      "error is the method's (the shape between the landmarks), the difference is the depths' (the "
                      "table's, and the arcs' interpolation of it)")


def decomposition(table: dict, perfect: dict) -> dict:
    """The face's and each region's error with the table's depths beside the perfect depths' (`evaluate` metrics
    of both fits): how much of the error is the table's and how much the method's."""
    keys = ("within_2_5mm_pct", "mean_abs_mm", "mean_signed_mm")

    def row(t, p):
        out = {"table": {k: t.get(k) for k in keys}, "perfect_depths": {k: p.get(k) for k in keys}}
        if t.get("mean_abs_mm") is not None and p.get("mean_abs_mm") is not None:
            out["table_share_of_mean_abs_mm"] = round(t["mean_abs_mm"] - p["mean_abs_mm"], 3)
        return out

    regions = {n: row(table["regions"].get(n, {}), r) for n, r in perfect.get("regions", {}).items() if r.get("n")}
    return {"note": DECOMPOSITION_NOTE, "face": row(table, perfect),
            "truth_to_reconstruction": row(table["truth_to_reconstruction"], perfect["truth_to_reconstruction"]),
            "regions": regions}


def _differs(a: Path, b: Path | None) -> bool:
    if b is None:
        return True
    try:
        return a.resolve() != b.resolve()
    except OSError:
        return True


def run_chain(case: Case, *, automatic_landmarks: bool, evaluate_truth: bool = True,
              progress: Progress | None = None, cancel: CancelToken | None = None) -> Case:  # fmt: skip
    """extract → (automatic landmarks) → fit → (evaluate) on one case, each step reusing the last."""
    mon = monitor(progress, cancel)
    extract(case, progress=scaled(mon, 0.0, 0.35))
    if automatic_landmarks:
        detect(case, progress=scaled(mon, 0.35, 0.75))
    fit(case, progress=scaled(mon, 0.75, 0.85))
    if evaluate_truth:
        evaluate(case, progress=scaled(mon, 0.85, 1.0))
    return case


__all__ = ["load", "extract", "detect", "fit", "refit", "evaluate", "run_chain", "versus_true_skin", "StepError",
           "ReconstructionError", "FACE_REGIONS"]
