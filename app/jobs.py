"""What each command does, as functions: session steps, then the records and pictures they write.

A job takes a case (or what opens one), runs the steps it needs, and writes its folder; it prints nothing and
returns the record it wrote. The command line (:mod:`facerecon.cli`) parses arguments into a job and prints its
record; ``validate``, ``demo``, ``bench`` and the workstation's Write-report button run the same jobs.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from facerecon.fitting.colour import Colours, texture_uv
from facerecon.fitting.expressions import jacobians
from facerecon.fitting.hints import load_guides
from facerecon.fitting.landmarks import read_markups
from facerecon.report.html import Report, write_report
from facerecon.session import records, steps
from facerecon.session.case import Case
from facerecon.session.folder import case_from_extract_folder, case_from_reconstruction_folder
from facerecon.session.provenance import sha256_file
from facerecon.volume.errors import FaceReconError, OutputError
from facerecon.volume.files import check_writable_folder, result_set
from facerecon.volume.progress import CancelToken, Progress, monitor, scaled

PREVIEW = {"preview.png": "front and left renders: skull inside translucent skin"}
LANDMARKS_PICTURE = {"landmarks.png": "labelled front and side views of the skull in the head's own frame, "
                                      "coloured by confidence"}  # fmt: skip
# Read by evaluate (the texture, the eyes and the mouth for the report's picture of the head in colour).
RECONSTRUCTION_READ = ("reconstruction.ply", "reconstruction.json", "skull_landmarks.mrk.json",
                       "reconstruction_texture.png", "eyes.ply", "mouth.ply")
RECON_PREVIEW = {"preview.png": "front and left: reconstruction over the skull, and over the true skin"}


def extract(case: Case, out: Path, *, preview: bool = True, progress: Progress | None = None,
            cancel: CancelToken | None = None) -> dict[str, Any]:  # fmt: skip
    """`facerecon extract`: the surfaces, ``preview.png`` and ``extract.json``."""
    check_writable_folder(out)  # found now, not after the computation
    mon = monitor(progress, cancel)
    t0 = time.perf_counter()
    steps.extract(case, progress=scaled(mon, 0.0, 0.85))
    t = time.perf_counter()
    case.input_hash()
    timings = {"hash": time.perf_counter() - t}
    mon(0.87, "writing surfaces")
    with result_set(out, replaces=records.replaced_by("extract.json", out)) as staged:
        return _write_extract(case, staged, preview, mon, t0, timings)


def _write_extract(case: Case, out: Path, preview: bool, mon: Progress, t0: float,
                   timings: dict[str, float]) -> dict[str, Any]:  # fmt: skip
    t = time.perf_counter()
    meshes = {**records.write_surfaces(case, out), **records.write_registration(case, out)}
    timings["write_meshes"] = time.perf_counter() - t
    pictures = {}
    if preview:
        mon(0.92, "rendering preview")
        t = time.perf_counter()
        from facerecon.render import render_skull_in_skin

        s = case.surfaces
        comment = records.mesh_comments(case, "extract")
        render_skull_in_skin(s.skin, s.skull, out / "preview.png", title=case.title,
                             provenance={"Software": "facerecon extract", "Source": " ".join(comment),
                                         "Comment": f"skin {s.thresholds.skin:.1f} HU, "
                                                    f"bone {s.thresholds.bone:.1f} HU; frame LPS"})  # fmt: skip
        timings["preview"] = time.perf_counter() - t
        pictures = PREVIEW
    step = case.timings.get("extract", {})
    timings = {"load": step.get("load", 0.0), "surfaces": step.get("surfaces", 0.0), **timings,
               "total": time.perf_counter() - t0}  # fmt: skip
    record = records.extract_record(case, {**meshes, **pictures}, timings)
    records.write_json(out / "extract.json", records.sealed(record, out))
    return record


def open_for_landmarks(input_path: Path, *, series_uid: str | None = None) -> tuple[Case, dict[str, Any], float]:
    """A case for the `landmarks` command: from an extract folder (its surfaces read, the CT not), or a CT.
    Returns the case, the record's input entry and the time spent reading."""
    t0 = time.perf_counter()
    if input_path.is_dir() and (input_path / "extract.json").is_file():
        case, record = case_from_extract_folder(input_path)
        source = {**record["input"], "extract_folder": str(input_path.resolve()),
                  "skull.ply_sha256": sha256_file(input_path / "skull.ply")}  # fmt: skip
        return case, source, time.perf_counter() - t0
    from facerecon.session.case import ExtractChoice

    return Case.open(input_path, extract=ExtractChoice(series_uid=series_uid)), {}, 0.0


def landmarks(case: Case, out: Path, *, source: dict[str, Any] | None = None, render: bool = True,
              progress: Progress | None = None, cancel: CancelToken | None = None) -> dict[str, Any]:  # fmt: skip
    """`facerecon landmarks`: automatic skull landmarks, their markups, guides, picture and ``landmarks.json``."""
    check_writable_folder(out)
    mon = monitor(progress, cancel)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    extracted = not case.is_current("surfaces")
    steps.detect(case, progress=scaled(mon, 0.0, 0.85))
    if extracted:  # from the CT (not an extract folder): the record says what was read and at which level
        step = case.timings.get("extract", {})
        timings.update(load=step.get("load", 0.0), extract=step.get("surfaces", 0.0))
        source = {**records.input_record(case), "bone_hu": case.surfaces.thresholds.bone}
    timings["detect"] = case.timings["detect"]["detect"]
    prov = {"tool": "facerecon landmarks", "input_sha256": (source or {}).get("sha256"),
            "atlas": records.atlas_provenance()}  # fmt: skip
    mon(0.85, "writing")
    t = time.perf_counter()
    with result_set(out, replaces=records.replaced_by("landmarks.json", out)) as staged:
        files = records.write_landmark_files(case, staged, prov)
        if render:
            render_landmark_picture(case, staged / "landmarks.png", "facerecon landmarks", prov)
            files.update(LANDMARKS_PICTURE)
        timings["write_and_render"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
        record = records.landmarks_record(case, source or {}, files, timings)
        records.write_json(staged / "landmarks.json", records.sealed(record, staged))
    return record


def render_landmark_picture(case: Case, path: Path, software: str, provenance: dict[str, Any]) -> None:
    from facerecon.render import render_landmarks

    confidence = {n: lm.confidence for n, lm in case.landmarks.items() if lm.confidence is not None}
    render_landmarks(case.surfaces.skull, case.landmark_set(), path, title=case.title, confidence=confidence,
                     frame=case.detection.frame if case.detection is not None else None,
                     provenance={"Software": software, "Source": json.dumps(provenance)[:2000]})  # fmt: skip


def reconstruct(case: Case, out: Path, *, landmarks_file: Path | None = None, guides_file: Path | None = None,
                preview: bool = True, expressions: dict[str, dict[str, float]] | None = None,
                colours: Colours | None = None, progress: Progress | None = None,
                cancel: CancelToken | None = None) -> dict[str, Any]:  # fmt: skip
    """`facerecon reconstruct`: the case's landmarks from `landmarks_file` or placed automatically, the guides
    from `guides_file` or measured with them; the fit; its files, pictures and ``reconstruction.json``; the head
    with each of `expressions` (name -> shape weights, :meth:`Expressions.shape_weights`) beside it; the texture,
    the OBJ's material and the glb coloured by `colours` (default :data:`DEFAULT_COLOURS`)."""
    check_writable_folder(out)
    mon = monitor(progress, cancel)
    t0 = time.perf_counter()
    if landmarks_file is not None:
        lm = read_markups(landmarks_file)
        case.set_landmark_set(lm, {"kind": "file", "path": str(landmarks_file.resolve()),
                                   "sha256": sha256_file(landmarks_file)})  # fmt: skip
    if guides_file is not None:
        case.set_guides(load_guides(guides_file), {"kind": "file", "path": str(guides_file.resolve()),
                                                   "sha256": sha256_file(guides_file)})  # fmt: skip
    case.table  # noqa: B018 - a bad table or CSV fails before the CT is read
    steps.extract(case, progress=scaled(mon, 0.0, 0.7))
    timings = {"load": case.timings.get("extract", {}).get("load", 0.0),
               "extract": case.timings.get("extract", {}).get("surfaces", 0.0)}  # fmt: skip
    if landmarks_file is None:
        mon(0.7, "placing the skull landmarks automatically")
        steps.detect(case, progress=scaled(mon, 0.7, 0.72))
        timings["landmarks"] = case.timings["detect"]["total"]
    steps.fit(case, progress=scaled(mon, 0.72, 0.9))
    fit_t = case.timings["fit"]
    timings.update(skull_context=fit_t["skull_context"], reconstruct=fit_t["reconstruct"],
                   versus_true_skin=fit_t["versus_true_skin"])
    mon(0.9, "writing")
    with result_set(out, replaces=records.replaced_by("reconstruction.json", out)) as staged:
        return _write_reconstruction(case, staged, landmarks_file is None, preview, t0, timings, expressions,
                                     colours)  # fmt: skip


def _write_reconstruction(case: Case, out: Path, automatic: bool, preview: bool, t0: float,
                          timings: dict[str, Any], expressions: dict[str, dict[str, float]] | None = None,
                          colours: Colours | None = None) -> dict[str, Any]:  # fmt: skip
    pictures: dict[str, str] = {}
    look = records.head_look(case, colours)
    if preview:
        t = time.perf_counter()
        if automatic:
            prov = {**records.reconstruction_provenance(case), "atlas": records.atlas_provenance()}
            render_landmark_picture(case, out / "landmarks.png", "facerecon landmarks", prov)
            pictures.update(LANDMARKS_PICTURE)
        from facerecon.render import render_reconstruction

        s, t_ = case.surfaces, case.table_choice
        render_reconstruction(case.reconstruction.mesh, s.skull, s.skin, out / "preview.png",
                              title=f"{case.title} {t_.sex} {t_.build}",
                              texture=(texture_uv(case.template), case.template.face_uv, look.image),
                              parts=records.head_parts(look, case.reconstruction.mesh.vertices),
                              provenance={"Software": "facerecon reconstruct",
                                          "Source": "; ".join(records.mesh_comments(case, "reconstruct"))})  # fmt: skip
        pictures.update(RECON_PREVIEW)
        timings["preview"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    return records.write_reconstruction(case, out, pictures=pictures, timings=timings, expressions=expressions,
                                        look=look)  # fmt: skip


def pose(folder: Path, expressions: dict[str, dict[str, float]]) -> dict[str, dict[str, Any]]:
    """`facerecon pose`: the head of a `reconstruct` folder with each of `expressions` (name -> shape weights),
    posed by the fit's own map (``warp_state.npz``: its Jacobians, the jaw's hinge) without refitting; the skull
    the skin is kept out of is extracted again from the CT the folder names (at the levels it used) when the CT is
    still there. ``reconstruction_NAME.ply`` and ``expressions.json`` written into the folder. Returns the entries
    written."""
    case, record = case_from_reconstruction_folder(folder)
    warp, linear, aligned, hinge, globes = records.read_warp_state(folder)
    mesh, template = records.posed_head(folder, case.reconstruction.mesh), case.template
    try:
        steps.extract(case)
    except (FaceReconError, OSError):
        pass  # the CT moved or is gone: posed without the bone check, and expressions.json says so
    comments = [f"facerecon pose of {record['input']['path']}", f"input sha256 {record['input']['sha256']}",
                f"reconstruction.ply sha256 {sha256_file(folder / 'reconstruction.ply')}",
                f"template {template.info.get('version')}"]  # fmt: skip
    files = {f"reconstruction_{n}.ply" for n in expressions} | {records.EXPRESSIONS_RECORD}
    poser = records.head_poser(case, mesh, jacobians(warp, linear, aligned, mesh.faces), hinge, globes)
    with result_set(folder, replaces=files, reads=(records.EXPRESSIONS_RECORD,)) as staged:
        return records.write_expressions(poser, expressions, staged, comments, template)


def open_reconstruction(folder: Path, *, truth: Path | None = None) -> tuple[Case, dict[str, Any]]:
    """The case a `reconstruct` folder holds, ready for :func:`evaluate` (with another CT as truth if given)."""
    case, record = case_from_reconstruction_folder(folder)
    if truth is not None:
        case.set_truth(truth)
    return case, record


def evaluate(case: Case, folder: Path, *, record: dict[str, Any] | None = None, progress: Progress | None = None,
             cancel: CancelToken | None = None) -> tuple[dict[str, Any], Report]:  # fmt: skip
    """`facerecon evaluate`: compare with the true skin, write ``metrics.json``, ``error_map.ply``,
    ``distances.csv``, ``report.html`` and ``report.pdf`` into the reconstruction `folder`."""
    check_writable_folder(folder)
    mon = monitor(progress, cancel)
    steps.evaluate(case, progress=scaled(mon, 0.0, 0.85))
    mon(0.85, "writing")
    had_pdf = (folder / "report.pdf").exists()
    with result_set(folder, replaces=records.replaced_by("metrics.json", folder), reads=RECONSTRUCTION_READ) as staged:
        metrics = records.write_evaluation(case, staged)
        report = write_evaluation_report(case, staged, metrics, record=record, progress=scaled(mon, 0.9, 1.0))
    return metrics, _moved(report, folder, had_pdf)


def write_evaluation_report(case: Case, folder: Path, metrics: dict[str, Any], *, record: dict[str, Any] | None = None,
                            progress: Progress | None = None) -> Report:  # fmt: skip
    """``report.html`` and ``report.pdf`` of the case's evaluation (what the workstation's Write report does)."""
    if progress:
        progress(0.0, "report")
    if record is None:
        record = json.loads((folder / "reconstruction.json").read_text(encoding="utf-8"))
    cmp_ = case.comparison
    skull = case.surfaces.skull if case.surfaces is not None else None
    return write_report(folder, evaluation=cmp_.evaluation, recon=case.reconstruction.mesh, truth_skin=cmp_.truth_skin,
                        skull=skull, metrics=metrics, record=record, landmarks=case.landmark_set())


def case_to_report(input_path: Path, out: Path, *, exclude: tuple[str, ...] = (), sex: str = "F",
                   build: str = "normal", preview: bool = True, progress: Progress | None = None,
                   cancel: CancelToken | None = None) -> tuple[Case, dict[str, Any]]:  # fmt: skip
    """The whole chain on one case in one process — CT → surfaces → automatic landmarks → reconstruction →
    evaluation with report — into `out` (the files `reconstruct` and `evaluate` write), each step reusing the last
    (the CT is read and segmented once). Returns the case and the metrics."""
    from facerecon.session.case import TableChoice

    mon = monitor(progress, cancel)
    case = Case.open(input_path, table=TableChoice(sex=sex, build=build, exclude=exclude))
    record = reconstruct(case, out, preview=preview, progress=scaled(mon, 0.0, 0.7))
    metrics, _ = evaluate(case, out, record=record, progress=scaled(mon, 0.7, 1.0))
    return case, metrics


def write_case_report(case: Case, folder: Path, *, progress: Progress | None = None) -> tuple[dict[str, Any], Report]:
    """What the workstation's Write report does: the case's reconstruction files and its evaluation with the
    report, into `folder` (the files `reconstruct` and `evaluate` write; the evaluation is run if outdated)."""
    if (folder / "case.json").is_file():  # its reconstruction.ply, guides.json, ... are the case's own
        raise OutputError(folder, "it is a case folder (it holds case.json); write the report into another folder")
    mon = monitor(progress, None)
    if case.comparison is None or not case.is_current("evaluation"):
        steps.evaluate(case, progress=scaled(mon, 0.0, 0.5))
    had_pdf = (folder / "report.pdf").exists()
    with result_set(folder, replaces=records.replaced_by("reconstruction.json", folder)) as staged:
        record = records.write_reconstruction(case, staged, timings=case.timings.get("fit", {}))
        metrics = records.write_evaluation(case, staged)
        report = write_evaluation_report(case, staged, metrics, record=record, progress=scaled(mon, 0.6, 1.0))
    return metrics, _moved(report, folder, had_pdf)


def _moved(report: Report, folder: Path, had_pdf: bool) -> Report:
    """`report` as it is once its result set is in `folder` (which had a PDF before if `had_pdf`)."""
    problem = report.pdf_problem
    if problem:  # the set replaced the older PDF, which would contradict the new page
        problem = problem.replace(str(report.html.parent), str(folder)) + ("; the older one was removed" if had_pdf
                                                                            else "")  # fmt: skip
    return Report(folder / report.html.name, report.pdf and folder / report.pdf.name, problem)
