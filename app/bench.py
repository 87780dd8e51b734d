"""`facerecon bench`: speed and memory figures on the real data, with reference methods timed in the same run."""

from __future__ import annotations

import dataclasses
import os
import statistics
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

from facerecon.session import DEMO_EXCLUDE, FaceReconError
from facerecon.session.provenance import environment, write_json


class BenchError(FaceReconError):
    """The benchmark cannot run (its data is missing)."""

TARGETS = {
    "pipeline_total_s_max": 8.0,
    "isosurface_vs_skimage_min": 5.0,
    "load_peak_memory": "<= 2 x volume + 300 MB",
    "rays_vs_bruteforce_min": 100.0,
    "extra_landmark_insertion_s_max": 0.1,
    "refit_build_s_max": 1.0,
    "refit_one_landmark_s_max": 0.05,
    "distance_vs_vtk_min": 3.0,
    "evaluate_sample_s_max": 10.0,
    "accuracy_within_2_5mm_pct_goal": 65.0,
    "accuracy_mean_abs_mm_goal": 2.5,
    "landmarks_after_extract_s_max": 5.0,
    "landmarks_mean_error_mm_max": 3.0,
    "landmarks_max_error_mm_max": 8.0,
    "perfect_depths_within_2_5mm_pct_goal": 75.0,  # true skin -> reconstruction, both development heads
    "normal_build_within_2_5mm_pct_goal": 55.0,  # automatic, the right table and build, a normal-build head
    "held_out_mean_error_mm_max": 2.0,  # automatic landmarks on a head the reference skull was not built from
    "held_out_max_error_mm_max": 6.0,
    "case_to_report_s_max": 15.0,
    "gui_slice_change_p95_s_max": 0.030,
    "gui_crosshair_all_views_p95_s_max": 0.050,
    "gui_landmark_release_p95_s_max": 0.150,
    "gui_refit_s_max": 0.050,
}


def _vtk_implicit_distance(mesh, points):
    """Signed distances from vtkImplicitPolyDataDistance (the reference the evaluation is compared with)."""
    import numpy as np
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkFiltersCore import vtkImplicitPolyDataDistance

    from facerecon.volume import _vtk

    f = vtkImplicitPolyDataDistance()
    f.SetInput(_vtk.arrays_to_polydata(mesh.vertices, mesh.faces))
    inp = numpy_support.numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True)
    out = numpy_support.numpy_to_vtk(np.zeros(len(points)), deep=True)
    f.FunctionValue(inp, out)
    return numpy_support.vtk_to_numpy(out).copy()


def bench_reconstruction(repeat: int) -> tuple[dict[str, float], dict[str, float], dict]:
    """Fit timings on the bundled sample with its reference landmarks (one session case), the live refit after one
    landmark moves, ray casting against brute force, and the reconstruction's distance to the true skin of the
    same CT."""
    import numpy as np

    from facerecon.fitting.extra import skin_partners
    from facerecon.fitting.geometry import ClosestPoint, RayCaster, brute_force_first_hit
    from facerecon.fitting.hints import load_guides
    from facerecon.fitting.landmarks import read_markups
    from facerecon.fitting.reconstruct import SkullContext, reconstruct
    from facerecon.resources import resource_path
    from facerecon.session import Case, TableChoice, steps

    seconds: dict[str, float] = {}
    ratios: dict[str, float] = {}
    sample = resource_path("samples", "vhf")
    case = Case.open(sample / "vhf_head_1mm.mha")
    steps.extract(case)
    surfaces, volume = case.surfaces, case.volume
    case.set_landmark_set(read_markups(sample / "skull_landmarks.mrk.json"), {"kind": "file"})
    case.set_guides(load_guides(sample / "guides.json"), {"kind": "file", "path": "", "sha256": ""})
    landmarks, guides, template, table = case.landmark_set(), case.guides, case.template, case.table
    seconds["skull_context_build"], ctx = _median_time(
        lambda: SkullContext(surfaces.skull, volume=volume, bone_level=surfaces.thresholds.bone), 1
    )
    options = case.reconstruct_options()
    fits = []

    def fit():
        fits.append(reconstruct(ctx, landmarks, template, table, options, guides))
        return fits[-1]

    seconds["reconstruct_fit"], result = _median_time(fit, max(3, repeat))
    case.set_table_choice(TableChoice(build="slender"))
    seconds["refit_build"], _ = _median_time(lambda: steps.fit(case), repeat)
    case.set_table_choice(TableChoice())
    steps.fit(case)
    # The workstation's live path: one skull landmark dragged 2 mm, its target, the hints and the last warp redone
    # (steps.refit, the case updated).
    name = "pog"
    start = case.landmarks[name].point_lps.copy()
    moves = iter(range(1_000_000))
    seconds["refit_one_landmark"], _ = _median_time(
        lambda: steps.refit(case, name, start + np.array([0.0, -2.0 * (1 + next(moves) % 2), 0.0])), max(7, repeat))

    # Ray casting of the extra-landmark step: Embree against every-ray-every-triangle on the same meshes and rays.
    skull_o, skull_d = result.rays["skull"]
    skin_o, skin_d = result.rays["skin"]
    warped = result.first_warp_skin
    caster = ctx.caster

    def skin_tree():
        c = RayCaster(warped)
        c.first_hit(skin_o[:1], skin_d[:1])  # Embree builds its tree lazily, at the first query
        return c

    seconds["rays_skin_tree_build"], skin_caster = _median_time(skin_tree, max(5, repeat))

    def embree_rays():
        caster.first_hit(skull_o, skull_d)
        skin_caster.first_hit(skin_o, skin_d)

    seconds["rays_embree"], _ = _median_time(embree_rays, max(5, repeat))
    def brute_rays():
        brute_force_first_hit(surfaces.skull, skull_o, skull_d)
        brute_force_first_hit(warped, skin_o, skin_d)

    seconds["rays_bruteforce"], _ = _median_time(brute_rays, 1)
    # The same rays on the same meshes; queries against built trees, and with the skin's tree (rebuilt after every
    # warp) counted too. The skull's tree is built once per skull (skull_context_build).
    ratios["rays_vs_bruteforce"] = seconds["rays_bruteforce"] / seconds["rays_embree"]
    ratios["rays_vs_bruteforce_with_skin_tree"] = seconds["rays_bruteforce"] / (
        seconds["rays_embree"] + seconds["rays_skin_tree_build"]
    )
    n_e = skin_d
    pts = skin_o + 20.0 * n_e
    seconds["extra_landmark_insertion"] = statistics.median(f.timings["extra_landmarks"] for f in fits)
    seconds["skin_partner_rays"], _ = _median_time(
        lambda: skin_partners(warped, result.aligned_template, pts, n_e, pts), max(5, repeat)
    )
    case.place_landmark(name, start)
    truth = steps.versus_true_skin(case, result)
    case.set_table_choice(TableChoice(exclude=DEMO_EXCLUDE))
    truth_demo = steps.versus_true_skin(case, steps.fit(case))

    # The evaluation's distance work, both directions (reconstruction -> true skin, true skin -> reconstruction):
    # exact distances (our float64 bounding-volume hierarchies, builds included) against VTK's implicit distance on the
    # same points.
    recon, skin = result.mesh, surfaces.skin

    def ours_both():
        return ClosestPoint(skin).signed(recon.vertices)[0], ClosestPoint(recon).signed(skin.vertices)[0]

    def vtk_both():
        return _vtk_implicit_distance(skin, recon.vertices), _vtk_implicit_distance(recon, skin.vertices)

    seconds["distance_exact"], ours = _median_time(ours_both, repeat)
    seconds["distance_vtk_implicit"], theirs = _median_time(vtk_both, repeat)  # timed as ours: median of `repeat`
    ratios["distance_vs_vtk"] = seconds["distance_vtk_implicit"] / seconds["distance_exact"]
    agreement = max(float(np.percentile(np.abs(np.abs(a) - np.abs(b)), 99)) for a, b in zip(ours, theirs, strict=True))
    points = np.vstack([recon.vertices, skin.vertices])
    info = {"rays": {"skull": int(len(skull_o)), "skin": int(len(skin_o)),
                     "skull_triangles": surfaces.skull.n_triangles, "skin_triangles": warped.n_triangles},
            "versus_true_skin": truth, "versus_true_skin_demo": {**truth_demo, "exclude": ",".join(DEMO_EXCLUDE)},
            "extra_landmarks": result.extra["count"],
            "distance_points": int(len(points)), "distance_abs_agreement_p99_mm": round(agreement, 4),
            "skin_skull": [{k: st[k] for k in ("stage", "area_inside_bone_mm2", "max_depth_inside_bone_mm")}
                           for st in result.stages]}  # fmt: skip
    return seconds, ratios, info


def bench_expressions(repeat: int) -> tuple[dict[str, float], dict[str, float], dict]:
    """The presets on the sample's fitted head (reference landmarks and guides), as the workstation poses them: a
    slider moving (no bone check) and released (the skin kept out of the bone), per preset the median of `repeat`
    after one pose that builds the guard's trees."""
    from facerecon.fitting.expressions import PRESETS, jacobians
    from facerecon.fitting.hints import load_guides
    from facerecon.fitting.landmarks import read_markups
    from facerecon.fitting.reconstruct import fitted_map
    from facerecon.resources import resource_path
    from facerecon.session import Case, records, steps

    sample = resource_path("samples", "vhf")
    case = Case.open(sample / "vhf_head_1mm.mha")
    steps.extract(case)  # with the registration that finds the condyles and the mandible
    case.set_landmark_set(read_markups(sample / "skull_landmarks.mrk.json"), {"kind": "file"})
    case.set_guides(load_guides(sample / "guides.json"), {"kind": "file", "path": "", "sha256": ""})
    r = steps.fit(case)
    warp, linear = fitted_map(r)
    t = time.perf_counter()
    poser = records.head_poser(case, r.mesh, jacobians(warp, linear, r.aligned_template.vertices, r.mesh.faces),
                               records.case_hinge(case), records.case_globes(case))  # fmt: skip
    seconds = {"expression_poser_build": time.perf_counter() - t}
    poser.pose({})  # the guard's trees, once per fit
    free, guarded, info = {}, {}, {}
    for name in PRESETS:
        weights = poser.ex.shape_weights(name)
        free[name], _ = _median_time(lambda w=weights: poser.pose(w, clear_bone=False), repeat)
        guarded[name], posed = _median_time(lambda w=weights: poser.pose(w), repeat)
        bone = posed.info["bone"]
        info[name] = {"pushed": bone["vertices_pushed"], "held_back": bone["held_back"]["vertices"],
                      "left_inside": bone["vertices_inside_bone"], "turned_by_push": bone["triangles_turned_by_push"]}
    seconds["expression_slider_max"] = max(free.values())
    seconds["expression_release_median"] = statistics.median(guarded.values())
    seconds["expression_release_max"] = max(guarded.values())
    ratios = {"expression_release_vs_slider": seconds["expression_release_median"] / statistics.median(free.values())}
    return seconds, ratios, {"presets": info, "release_s": {k: round(v, 3) for k, v in guarded.items()}}


def turned_copy(volume, rotation):
    """The same CT with the patient turned by `rotation` (LPS) about the grid's centre: its voxels unchanged, its
    direction cosines and origin turned. Returns the copy and the map of LPS points into it."""
    import dataclasses

    import numpy as np

    m = volume.ijk_to_lps
    centre = m[:3, :3] @ ((np.array(volume.shape_ijk) - 1) / 2) + m[:3, 3]
    turned = dataclasses.replace(volume, direction=rotation @ volume.direction,
                                 origin=rotation @ (volume.origin - centre) + centre)  # fmt: skip
    return turned, lambda p: (p - centre) @ rotation.T + centre


def coarser_copy(volume, spacing_mm: float):
    """The same CT on a coarser isotropic grid, as a coarser scanner would give it: box-averaged over the new
    voxel size, then trilinearly resampled; the grid's corner voxels keep their positions."""
    import dataclasses

    import numpy as np
    from scipy import ndimage

    factor = volume.spacing / spacing_mm  # (i, j, k)
    box = np.maximum(1, np.round(1.0 / factor)).astype(int)[::-1]
    hu = ndimage.zoom(ndimage.uniform_filter(volume.hu.astype(np.float32), size=box), factor[::-1], order=1)
    n_old, n_new = np.array(volume.hu.shape[::-1]), np.array(hu.shape[::-1])
    return dataclasses.replace(volume, hu=hu, spacing=volume.spacing * (n_old - 1) / (n_new - 1))


def bench_landmarks(repeat: int) -> tuple[dict[str, float], dict]:
    """Automatic landmarks on the bundled sample: time after extraction (the `landmarks` command on an extract
    folder, picture included), accuracy against the sample's reference, and the same on a turned and a coarser
    copy of the sample (the reference moved with it)."""
    from facerecon import jobs
    from facerecon.fitting.autolandmarks import FieldOfView, detect_landmarks
    from facerecon.fitting.landmarks import read_markups
    from facerecon.fitting.register import rotation_about
    from facerecon.resources import resource_path
    from facerecon.session import Case
    from facerecon.volume.io import load_volume
    from facerecon.volume.surfaces import extract_surfaces

    sample = resource_path("samples", "vhf")
    reference = read_markups(sample / "skull_landmarks.mrk.json")
    seconds: dict[str, float] = {}
    info: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="facerecon-bench-lm-") as tmp:
        jobs.extract(Case.open(sample / "vhf_head_1mm.mha"), Path(tmp) / "extract")

        def after_extract():  # what `facerecon landmarks EXTRACT_DIR` does
            case, source, _ = jobs.open_for_landmarks(Path(tmp) / "extract")
            return jobs.landmarks(case, Path(tmp) / "lm", source=source)

        seconds["landmarks_after_extract"], record = _median_time(after_extract, repeat)
    seconds["landmarks_detect"] = record["timings_s"]["detect"]
    seconds["landmarks_write_and_render"] = record["timings_s"]["write_and_render"]

    def errors(volume, mapping=lambda p: p) -> dict[str, Any]:
        det = detect_landmarks(extract_surfaces(volume).skull, field_of_view=FieldOfView.of(volume))
        return landmark_errors(det, reference, mapping)

    volume = load_volume(sample / "vhf_head_1mm.mha")
    info["sample"] = errors(volume)
    for label, R in (("pitch_20", rotation_about([1, 0, 0], 20.0)),
                     ("yaw_15_roll_-15", rotation_about([0, 0, 1], 15.0) @ rotation_about([0, 1, 0], -15.0))):
        info[label] = errors(*turned_copy(volume, R))
    info["voxels_2mm"] = errors(coarser_copy(volume, 2.0))
    info["reference_note"] = ("the reference skull's landmarks were mapped from this sample's reference, so the "
                              "'sample' row is in-sample for the landmarks no rule refines; the other rows test that "
                              "the landmarks move with the head")  # fmt: skip
    return seconds, info


def _worst(errors: dict[str, Any]) -> str:
    """The worst landmarks of a :func:`landmark_errors` result, as the bench prints them."""
    return ", ".join(f"{n} {v[0]} mm conf {v[1]}" for n, v in errors["worst"].items())


def landmark_errors(det, reference, mapping=lambda p: p) -> dict[str, Any]:
    """Distances of detected landmarks from a reference (landmarks defined in both), the worst three with their
    confidence, and whether confidence tells the bad ones: mean error above and below confidence 0.5."""
    import numpy as np

    e = {n: float(np.linalg.norm(det.landmarks[n] - mapping(reference[n][None])[0]))
         for n in det.landmarks.names if n in det.landmarks and n in reference}  # fmt: skip
    v = np.array(list(e.values()))
    worst = sorted(e, key=e.get)[-3:][::-1]
    sure = [e[n] for n in e if det.confidence[n] >= 0.5]
    unsure = [e[n] for n in e if det.confidence[n] < 0.5]
    return {"compared": len(e), "mean_mm": round(float(v.mean()), 2) if len(v) else None,
            "median_mm": round(float(np.median(v)), 2) if len(v) else None,
            "max_mm": round(float(v.max()), 2) if len(v) else None,
            "within_4mm": int((v <= 4.0).sum()),
            "worst": {n: [round(e[n], 2), det.confidence[n]] for n in worst},
            "mean_mm_confidence_ge_0_5": round(float(np.mean(sure)), 2) if sure else None,
            "mean_mm_confidence_lt_0_5": round(float(np.mean(unsure)), 2) if unsure else None,
            "errors_mm": {n: round(x, 2) for n, x in e.items()},
            "undefined": [n for n in det.landmarks.names if n in reference and n not in det.landmarks]}  # fmt: skip


def bench_landmarks_held_out(planning) -> tuple[dict[str, float], dict]:
    """Leave-one-out accuracy of the automatic landmarks on the two landmarked heads: the bundled sample
    (`docs/samples`) and the planning CT `rt-head-chus082` (`docs/references/rt-head-chus082`), given as its case
    with the automatic landmarks detected. The shipped reference skull carries the sample's landmarks, so on the
    planning CT it is held out as it ships; for the sample, a reference skull is built here from the planning CT's
    landmarks alone (the shipped skull mapped through its registration onto that CT, the one the extraction
    made). Beside them, the in-sample figure of the shipped skull on the sample."""
    from facerecon.fitting.autolandmarks import atlas_from_reference, detect_landmarks
    from facerecon.fitting.landmarks import read_markups
    from facerecon.fitting.skull_atlas import load_atlas
    from facerecon.resources import resource_path
    from facerecon.session import Case, steps

    sample = Case.open(resource_path("samples", "vhf", "vhf_head_1mm.mha"))
    skull = steps.extract(sample).skull
    sample_ref = read_markups(resource_path("samples", "vhf", "skull_landmarks.mrk.json"))
    planning_ref = read_markups(resource_path("references", "rt-head-chus082", "skull_landmarks.mrk.json"))
    seconds, info = {}, {}
    info["rt-head-chus082_held_out"] = landmark_errors(planning.detection, planning_ref)
    t = time.perf_counter()
    from_planning = atlas_from_reference(load_atlas(), planning.surfaces.skull, planning_ref,
                                         registration=planning.registration)
    seconds["landmarks_held_out.build_reference_skull"] = time.perf_counter() - t
    info["sample_held_out"] = landmark_errors(
        detect_landmarks(skull, field_of_view=sample.field_of_view, atlas=from_planning, volume=sample.volume),
        sample_ref)  # fmt: skip
    info["sample_in_sample"] = landmark_errors(
        detect_landmarks(skull, field_of_view=sample.field_of_view, atlas=load_atlas(), volume=sample.volume),
        sample_ref)  # fmt: skip
    info["note"] = ("references placed by the same written rules on both heads (scripts/place_vhf_landmarks.py, "
                    "scripts/place_chus082_landmarks.py); landmarks undefined in a reference are not compared")
    return seconds, info


def bench_evaluate(repeat: int) -> tuple[dict[str, float], dict]:
    """`evaluate` on the bundled sample reconstructed with its reference landmarks and the default table
    (Rhine & Moore, F, normal): the time of the whole command (true skin from the CT, distances both ways, regions,
    landmark depths, error map, report.html and report.pdf) and the accuracy it reports."""
    from facerecon import jobs
    from facerecon.resources import resource_path
    from facerecon.session import Case

    sample = resource_path("samples", "vhf")
    with tempfile.TemporaryDirectory(prefix="facerecon-bench-ev-") as tmp:
        folder = Path(tmp) / "reconstruct"
        jobs.reconstruct(Case.open(sample / "vhf_head_1mm.mha"), folder,
                         landmarks_file=sample / "skull_landmarks.mrk.json", guides_file=sample / "guides.json")

        def evaluate_command():  # what `facerecon evaluate RECON_DIR` does: the CT read and segmented again
            case, record = jobs.open_reconstruction(folder)
            return jobs.evaluate(case, folder, record=record)[0]

        seconds, m = _median_time(evaluate_command, repeat)
    keys = ("within_2_5mm_pct", "within_5mm_pct", "mean_abs_mm", "mean_signed_mm", "rms_mm", "hausdorff_mm")
    info = {k: m[k] for k in keys}
    info["truth_to_reconstruction"] = {k: m["truth_to_reconstruction"][k] for k in keys}
    info["regions"] = {name: {k: r.get(k) for k in ("n", "within_2_5mm_pct", "mean_signed_mm")}
                       for name, r in m["regions"].items()}  # fmt: skip
    info["table"], info["landmarks"] = "rhine1984 F normal", "the sample's reference (skull_landmarks.mrk.json)"
    # evaluate's own timing (CT, true skin, distances, error map and table written) stops before the report.
    return {"evaluate_sample": seconds, "evaluate_before_report": m["timings_s"]["total"]}, info


def bench_case_to_report(dicom: Path, repeat: int) -> tuple[dict[str, float], dict[str, float], dict]:
    """The whole chain on the real DICOM series in one process (one case: CT → surfaces → automatic landmarks →
    reconstruction → evaluation with report.html and report.pdf, the files `reconstruct` and `evaluate` write),
    beside the same through the two commands (`reconstruct`, then `evaluate` on its folder, which reads and
    segments the CT again); and saving and loading that case as a folder."""
    from facerecon import jobs
    from facerecon.session import Case, load_case, save_case

    seconds: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="facerecon-bench-chain-") as tmp:
        runs = iter(range(1000))
        seconds["case_to_report"], (case, metrics) = _median_time(
            lambda: jobs.case_to_report(dicom, Path(tmp) / f"chain{next(runs)}"), repeat)

        def two_commands():
            folder = Path(tmp) / f"two{next(runs)}"
            jobs.reconstruct(Case.open(dicom), folder)
            case2, record = jobs.open_reconstruction(folder)
            return jobs.evaluate(case2, folder, record=record)[0]

        seconds["case_to_report_two_commands"], metrics2 = _median_time(two_commands, 1)
        seconds["case_save"], _ = _median_time(lambda: save_case(case, Path(tmp) / f"case{next(runs)}"), repeat)
        save_case(case, Path(tmp) / "case")
        case.place_landmark("pog", case.landmarks["pog"].point_lps + 0.5)
        seconds["case_autosave_after_edit"], _ = _median_time(lambda: save_case(case, Path(tmp) / "case"), repeat)
        seconds["case_load"], loaded = _median_time(lambda: load_case(Path(tmp) / "case"), repeat)
    ratios = {"case_to_report_vs_two_commands": seconds["case_to_report_two_commands"] / seconds["case_to_report"]}
    info = {"within_2_5mm_pct": metrics["within_2_5mm_pct"], "two_commands_within_2_5mm_pct":
            metrics2["within_2_5mm_pct"], "stages_s": {k: v.get("total") for k, v in case.timings.items()}}  # fmt: skip
    return seconds, ratios, info


def bench_planning_ct(folder: Path) -> tuple[dict[str, float], dict]:
    """The real planning CT (`rt-head-chus082`: mask, holder, couch, bite block, 3 mm slices, down to the chest),
    fully automatic: what the extraction left out, the skull's extent, the landmarks, and for every build the
    folds before and after the fit's unfolding and the distance to the true skin (as extracted: the mask's
    lattice taken off where it lies on the face, `skin.under_mask`)."""
    import numpy as np

    from facerecon.session import Case, TableChoice, steps

    t = time.perf_counter()
    case = Case.open(folder, table=TableChoice(sex="F"))
    steps.extract(case)
    seconds = {"planning_ct.extract": time.perf_counter() - t}
    t = time.perf_counter()
    steps.detect(case)
    seconds["planning_ct.landmarks"] = time.perf_counter() - t
    s = case.surfaces
    body, iso = s.info.get("body", {}), s.info["skull"].get("isolation", {})
    info: dict[str, Any] = {
        "mask_found": body.get("mask", {}).get("found"), "mask_ml": body.get("mask", {}).get("ml"),
        "skin_under_mask": {k: v for k, v in s.info["skin"].get("under_mask", {}).items()
                            if k in ("applied", "lowered_more_than_0.5mm_cm2", "lowered_mm")},
        "couch_and_holder_shells_ml": body.get("other_wide_thin_ml"),
        "neck_cut": body.get("neck", {}), "bone_hu": round(s.thresholds.bone, 1),
        "skull_extent_mm": [round(float(x), 1) for x in np.ptp(s.skull.vertices, axis=0)],
        "other_bone_triangles": iso.get("triangles_other"), "registration_scale": iso.get("registration_scale"),
        "undefined_landmarks": [n for n, lm in case.landmarks.items() if lm.status == "undefined"],
        "builds": {},
    }  # fmt: skip
    for build in ("slender", "normal", "obese"):
        case.set_table_choice(TableChoice(sex="F", build=build))
        t = time.perf_counter()
        r = steps.fit(case)
        fit_s = time.perf_counter() - t
        steps.evaluate(case)
        m = case.comparison.evaluation.metrics
        info["builds"][build] = {"fit_s": round(fit_s, 3), "folds_interpolating": r.folds.get("interpolating"),
                                 "folds_left": r.folds.get("triangles"), "not_honoured": r.folds.get("not_honoured"),
                                 "within_2_5mm_pct": m["within_2_5mm_pct"],
                                 "truth_within_2_5mm_pct": m["truth_to_reconstruction"]["within_2_5mm_pct"],
                                 "face_region_estimated": m["face_region"]["estimated"]}  # fmt: skip
    print("automatic landmarks held out (leave-one-out on the sample and rt-head-chus082) ...")
    held_seconds, info["landmarks_held_out"] = bench_landmarks_held_out(case)
    seconds.update(held_seconds)
    print("the face between the landmarks: tables and perfect depths on rt-head-chus082 ...")
    face_seconds, face = bench_face_between_landmarks([("rt-head-chus082", case, "normal")])
    seconds.update(face_seconds)
    info["face_between_landmarks"] = face
    return seconds, info


def bench_face_between_landmarks(heads: list[tuple[str, Any, str]]) -> tuple[dict[str, float], dict]:
    """The face between the landmarks on the development heads (`heads`: label, a case with its automatic
    landmarks placed, its build): % of the true outer face within 2.5 mm (true skin -> reconstruction, the
    stricter direction) and the median distance, with the tables' depths (Rhine & Moore normal and the head's
    build, the 2023 T-Table) and with perfect depths (measured on the same CT), each with and without the face
    prior, and the folds left."""
    from facerecon.fitting.face_model import FACE_MODELS
    from facerecon.session import TableChoice, steps

    seconds, info = {}, {}
    for label, case, build in heads:
        rows = {}
        variants = [("rhine1984 normal", TableChoice(sex="F", build="normal"), False),
                    (f"rhine1984 {build}", TableChoice(sex="F", build=build), False),
                    ("ttable2023", TableChoice(table="ttable2023", sex="F"), False),
                    ("perfect depths", TableChoice(sex="F", build=build), True)]  # fmt: skip
        fit0 = case.fit_choice
        t = time.perf_counter()
        for name, table, from_ct in variants:
            for face_model in FACE_MODELS:
                row = f"{name}, face model {face_model}"
                if row in rows:
                    continue
                case.set_table_choice(table)
                case.set_fit_choice(dataclasses.replace(fit0, depths_from_ct=from_ct, face_model=face_model))
                r = steps.fit(case)
                m = steps.evaluate(case).evaluation.metrics
                tr = m["truth_to_reconstruction"]
                rows[row] = {"truth_within_2_5mm_pct": tr["within_2_5mm_pct"], "truth_median_mm": tr["median_abs_mm"],
                             "within_2_5mm_pct": m["within_2_5mm_pct"], "folds_left": r.folds.get("triangles"),
                             **({"face_model_sigma_mm": r.face_model["sigma_mm"],
                                 "face_model_leave_one_out_rms_mm": r.face_model["leave_one_out_rms_mm"]}
                                if face_model != "none" else {})}  # fmt: skip
        case.set_fit_choice(fit0)
        seconds[f"face_between_landmarks.{label}"] = time.perf_counter() - t
        info[label] = {"build": build, "sex": "F", "landmarks": "automatic", "rows": rows}
    return seconds, info


def bench_gui(dicom: Path) -> dict:
    """The workstation in a real window (`python -m facerecon.gui.bench`, under xvfb-run when there is no display):
    open to first full render, slice change, crosshair move, landmark release, 3D frame, peak memory."""
    import shutil
    import subprocess
    import sys

    with tempfile.TemporaryDirectory(prefix="facerecon-bench-gui-") as tmp:
        out = Path(tmp) / "gui.json"
        cmd = [sys.executable, "-m", "facerecon.gui.bench", str(dicom), "-", str(out)]
        if not os.environ.get("DISPLAY"):
            if shutil.which("xvfb-run") is None:
                return {"skipped": "no display and no xvfb-run (apt-get install xvfb)"}
            cmd = ["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24", *cmd]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if proc.returncode != 0 or not out.is_file():
            return {"skipped": f"the window failed: {proc.stderr.strip().splitlines()[-1:] or proc.returncode}"}
        import json

        return json.loads(out.read_text())


def find_data_dir(data_dir: str | Path | None) -> Path:
    """The shared data folder: `data_dir`, $FACERECON_DATA, or ../shared/data from here or from the checkout."""
    candidates = [Path(data_dir)] if data_dir else []
    if os.environ.get("FACERECON_DATA"):
        candidates.append(Path(os.environ["FACERECON_DATA"]))
    checkout = Path(__file__).resolve().parents[1]
    candidates += [Path.cwd() / ".." / "shared" / "data", checkout / ".." / "shared" / "data"]
    for c in candidates:
        if (c / "vhf-head" / "dicom").is_dir():
            return c.resolve()
    raise BenchError(
        f"{candidates[0]}: the benchmark needs the shared data (vhf-head/dicom); pass --data DIR or set FACERECON_DATA"
    )


def _median_time(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    times, result = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), result


def run_bench(*, json_path: str | Path | None = None, data_dir: str | Path | None = None, repeat: int = 3) -> dict:
    """Run every benchmark, print a table and optionally write ``{"seconds", "ratios", "memory_mb", ...}``."""
    from skimage import measure

    from facerecon import jobs
    from facerecon.resources import resource_path
    from facerecon.session import Case, steps
    from facerecon.volume import _vtk
    from facerecon.volume.io import load_volume
    from facerecon.volume.surfaces import choose_thresholds

    data = find_data_dir(data_dir)
    dicom = data / "vhf-head" / "dicom"
    seconds: dict[str, float] = {}
    ratios: dict[str, float] = {}
    memory: dict[str, float] = {}

    print(f"facerecon bench on {dicom} (median of {repeat})")
    tracemalloc.start()
    volume = load_volume(dicom)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    vol_mb = volume.hu.nbytes / 2**20
    memory.update({"volume": round(vol_mb, 1), "load_peak": round(peak / 2**20, 1),
                   "load_peak_limit": round(2 * vol_mb + 300, 1)})  # fmt: skip
    seconds["load_dicom"], volume = _median_time(lambda: load_volume(dicom), repeat)

    thresholds = choose_thresholds(volume)
    seconds["isosurface_flying_edges"], (_, faces) = _median_time(
        lambda: _vtk.flying_edges(volume.hu, thresholds.skin), repeat
    )
    seconds["isosurface_skimage"], (_, sk_faces, _, _) = _median_time(
        lambda: measure.marching_cubes(volume.hu, level=thresholds.skin), max(1, repeat - 1)
    )
    ratios["isosurface_vs_skimage"] = seconds["isosurface_skimage"] / seconds["isosurface_flying_edges"]
    counts = {"flying_edges_triangles": int(len(faces)), "skimage_triangles": int(len(sk_faces))}

    records = []
    with tempfile.TemporaryDirectory(prefix="facerecon-bench-") as tmp:
        def pipeline() -> dict:
            record = jobs.extract(Case.open(dicom), Path(tmp) / "out")
            records.append(record)
            return record

        seconds["pipeline_total"], record = _median_time(pipeline, repeat)
    stage_keys = ("thresholds", "skin_isosurface", "skin_pieces", "skin_decimate", "skull_isosurface",
                  "skull_pieces", "skull_decimate", "write_meshes", "preview", "hash")  # fmt: skip
    for key in stage_keys:
        values = [r["timings_s"][key] for r in records if key in r["timings_s"]]
        if values:
            seconds[f"extract.{key}"] = statistics.median(values)

    print("reconstruction on the bundled sample ...")
    rec_seconds, rec_ratios, rec_info = bench_reconstruction(repeat)
    seconds.update(rec_seconds)
    ratios.update(rec_ratios)
    print("expressions on the sample's fitted head ...")
    ex_seconds, ex_ratios, ex_info = bench_expressions(repeat)
    seconds.update(ex_seconds)
    ratios.update(ex_ratios)
    print("automatic landmarks on the bundled sample ...")
    lm_seconds, lm_info = bench_landmarks(repeat)
    seconds.update(lm_seconds)
    print("evaluate on the bundled sample ...")
    ev_seconds, ev_info = bench_evaluate(repeat)
    seconds.update(ev_seconds)
    print("the workstation in a real window ...")
    gui = bench_gui(dicom)
    if "skipped" in gui:
        print(f"  gui: skipped ({gui['skipped']})")
    for k, v in gui.get("seconds", {}).items():
        seconds[f"gui.{k}"] = v
    memory.update({f"gui.{k}": v for k, v in gui.get("memory_mb", {}).items()})
    planning = data / "rt-head-chus082" / "dicom"
    pl_info: dict[str, Any] = {"skipped": f"{planning} not found"}
    if planning.is_dir():
        print("the real planning CT (rt-head-chus082), fully automatic ...")
        pl_seconds, pl_info = bench_planning_ct(planning)
        seconds.update(pl_seconds)
    print("the face between the landmarks: tables and perfect depths on the sample ...")
    sample_case = Case.open(resource_path("samples", "vhf", "vhf_head_1mm.mha"))
    steps.detect(sample_case)
    face_seconds, face = bench_face_between_landmarks([("sample", sample_case, "obese")])
    seconds.update(face_seconds)
    face.update(pl_info.get("face_between_landmarks", {}))
    print("the whole chain on the DICOM series, one case ...")
    ch_seconds, ch_ratios, ch_info = bench_case_to_report(dicom, repeat)
    seconds.update(ch_seconds)
    ratios.update(ch_ratios)
    result = {
        "seconds": {k: round(v, 4) for k, v in seconds.items()},
        "ratios": {k: round(v, 2) for k, v in ratios.items()},
        "memory_mb": memory,
        "counts": counts,
        "reconstruction": rec_info,
        "landmarks": lm_info,
        "accuracy": ev_info,
        "case_to_report": ch_info,
        "expressions": ex_info,
        "planning_ct": pl_info,
        "face_between_landmarks": face,
        "gui": gui,
        "targets": TARGETS,
        "input": str(dicom),
        "shape_kji": list(volume.hu.shape),
        "environment": environment(),
    }
    print(f"{'stage':<34}{'seconds':>10}")
    for k, v in result["seconds"].items():
        print(f"  {k:<32}{v:>10.3f}")
    print("ratios (same run):")
    for k, v in result["ratios"].items():
        print(f"  {k:<32}{v:>10.2f}x")
    print(f"memory: volume {memory['volume']} MB, load peak {memory['load_peak']} MB "
          f"(limit {memory['load_peak_limit']} MB)"
          + (f"; workstation peak RSS {memory['gui.gui_peak_rss']} MB" if "gui.gui_peak_rss" in memory else ""))
    print(f"targets: pipeline_total <= {TARGETS['pipeline_total_s_max']} s -> "
          f"{'met' if seconds['pipeline_total'] <= TARGETS['pipeline_total_s_max'] else 'MISSED'}; "
          f"isosurface_vs_skimage >= {TARGETS['isosurface_vs_skimage_min']} -> "
          f"{'met' if ratios['isosurface_vs_skimage'] >= TARGETS['isosurface_vs_skimage_min'] else 'MISSED'}; "
          f"memory -> {'met' if memory['load_peak'] <= memory['load_peak_limit'] else 'MISSED'}")  # fmt: skip
    checks = [
        ("rays_vs_bruteforce >= 100", ratios["rays_vs_bruteforce"] >= TARGETS["rays_vs_bruteforce_min"]),
        ("extra_landmark_insertion <= 0.1 s",
         seconds["extra_landmark_insertion"] <= TARGETS["extra_landmark_insertion_s_max"]),
        ("refit_build <= 1 s", seconds["refit_build"] <= TARGETS["refit_build_s_max"]),
        ("refit_one_landmark <= 0.05 s", seconds["refit_one_landmark"] <= TARGETS["refit_one_landmark_s_max"]),
        ("distance_vs_vtk >= 3", ratios["distance_vs_vtk"] >= TARGETS["distance_vs_vtk_min"]),
        ("landmarks_after_extract <= 5 s",
         seconds["landmarks_after_extract"] <= TARGETS["landmarks_after_extract_s_max"]),
        ("landmarks mean <= 3 mm, max <= 8 mm", lm_info["sample"]["max_mm"] is not None
         and lm_info["sample"]["mean_mm"] <= TARGETS["landmarks_mean_error_mm_max"]
         and lm_info["sample"]["max_mm"] <= TARGETS["landmarks_max_error_mm_max"]),
        ("evaluate_sample <= 10 s", seconds["evaluate_sample"] <= TARGETS["evaluate_sample_s_max"]),
        ("case_to_report <= 15 s", seconds["case_to_report"] <= TARGETS["case_to_report_s_max"]),
        *([] if "seconds" not in gui else [
            ("gui slice change p95 <= 30 ms",
             seconds["gui.slice_change_p95"] <= TARGETS["gui_slice_change_p95_s_max"]),
            ("gui crosshair -> all slice views p95 <= 50 ms",
             seconds["gui.crosshair_all_views_p95"] <= TARGETS["gui_crosshair_all_views_p95_s_max"]),
            ("gui landmark release -> refit and redraw p95 <= 150 ms",
             seconds["gui.landmark_release_refit_and_redraw_p95"] <= TARGETS["gui_landmark_release_p95_s_max"]),
            ("gui refit <= 50 ms", seconds["gui.refit_p50"] <= TARGETS["gui_refit_s_max"])]),
    ]  # fmt: skip
    print("targets: " + "; ".join(f"{name} -> {'met' if ok else 'MISSED'}" for name, ok in checks))
    goal = (ev_info["within_2_5mm_pct"] >= TARGETS["accuracy_within_2_5mm_pct_goal"]
            and ev_info["mean_abs_mm"] <= TARGETS["accuracy_mean_abs_mm_goal"])  # fmt: skip
    print(f"accuracy (evaluate; {ev_info['landmarks']}, {ev_info['table']}): {ev_info['within_2_5mm_pct']} % of the "
          f"face within 2.5 mm, mean |d| {ev_info['mean_abs_mm']} mm, mean signed {ev_info['mean_signed_mm']} mm "
          f"(goal >= {TARGETS['accuracy_within_2_5mm_pct_goal']:g} % and <= {TARGETS['accuracy_mean_abs_mm_goal']:g} "
          f"mm -> {'met' if goal else 'MISSED'}; the report's 'What limits this result' says why)")  # fmt: skip
    v = rec_info["versus_true_skin"]
    print(f"sample reconstruction vs its true skin (the template's face regions): mean |d| {v['mean_abs_mm']} mm, "
          f"{v['within_2_5mm_pct']} % within 2.5 mm, {v['within_5mm_pct']} % within 5 mm")  # fmt: skip
    v = rec_info["versus_true_skin_demo"]
    print(f"  as in the demo (without {','.join(DEMO_EXCLUDE)}): mean |d| {v['mean_abs_mm']} mm, "
          f"{v['within_2_5mm_pct']} % within 2.5 mm, {v['within_5mm_pct']} % within 5 mm")  # fmt: skip
    for label, e in lm_info.items():
        if isinstance(e, dict):
            print(f"automatic landmarks vs reference, {label}: mean {e['mean_mm']} mm, max {e['max_mm']} mm "
                  f"(worst {_worst(e)})")
    if "skipped" not in pl_info:
        print(f"planning CT: mask found {pl_info['mask_found']} ({pl_info['mask_ml']} ml), couch/holder shells "
              f"{pl_info['couch_and_holder_shells_ml']} ml, bone level {pl_info['bone_hu']} HU, skull "
              f"{' x '.join(str(x) for x in pl_info['skull_extent_mm'])} mm, other bone "
              f"{pl_info['other_bone_triangles']} triangles, undefined {', '.join(pl_info['undefined_landmarks'])}")
        for build, b in pl_info["builds"].items():
            print(f"  {build}: folds {b['folds_interpolating']} -> {b['folds_left']} "
                  f"({len(b['not_honoured'])} pairs let go), {b['within_2_5mm_pct']} % within 2.5 mm "
                  f"(true skin -> reconstruction {b['truth_within_2_5mm_pct']} %)")
        for label, e in pl_info.get("landmarks_held_out", {}).items():
            if isinstance(e, dict):
                met = (e["mean_mm"] <= TARGETS["held_out_mean_error_mm_max"]
                       and e["max_mm"] <= TARGETS["held_out_max_error_mm_max"])  # fmt: skip
                verdict = (f"mean <= {TARGETS['held_out_mean_error_mm_max']:g}, max <= "
                           f"{TARGETS['held_out_max_error_mm_max']:g} -> {'met' if met else 'MISSED'}; "
                           if label.endswith("held_out") else "")  # fmt: skip
                print(f"landmarks {label}: {e['compared']} compared, mean {e['mean_mm']} mm, median "
                      f"{e['median_mm']} mm, max {e['max_mm']} mm ({verdict}worst {_worst(e)})")  # fmt: skip
    for label, f in face.items():
        rows = f["rows"]
        perfect = max(r["truth_within_2_5mm_pct"] for n, r in rows.items() if n.startswith("perfect depths"))
        best = max((r["truth_within_2_5mm_pct"], n) for n, r in rows.items() if not n.startswith("perfect depths"))
        print(f"face between the landmarks, {label} ({f['build']} build, automatic landmarks; true skin -> "
              "reconstruction): " + "; ".join(f"{n} {r['truth_within_2_5mm_pct']} % (median {r['truth_median_mm']} "
                                              f"mm, folds {r['folds_left']})" for n, r in rows.items()))
        print(f"  goals: perfect depths >= {TARGETS['perfect_depths_within_2_5mm_pct_goal']:g} % -> "
              f"{'met' if perfect >= TARGETS['perfect_depths_within_2_5mm_pct_goal'] else 'MISSED'}"
              + (f"; best table ({best[1]}) >= {TARGETS['normal_build_within_2_5mm_pct_goal']:g} % on a normal "
                 f"build -> {'met' if best[0] >= TARGETS['normal_build_within_2_5mm_pct_goal'] else 'MISSED'}"
                 if f["build"] == "normal" else ""))  # fmt: skip
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        write_json(json_path, result)
        print(f"wrote {json_path}")
    return result
