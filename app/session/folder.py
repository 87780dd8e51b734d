"""A case as a folder, and the folders the commands write read back as cases.

A case folder holds ``case.json`` (input path and SHA-256, extraction choices and thresholds, table choice, build,
exclusions, fit options, template and table versions, every skull landmark with status, confidence and reason,
the guides, what is stale, the SHA-256 of every other file) and the files the commands write, so 3D Slicer,
MeshLab or a script can read them too:

- ``skin.ply``, ``skull.ply`` — the surfaces (float64 positions, so they read back exactly); ``registration.npz``
  — the reference skull's registration to that skull (the workstation need not register again on opening);
- ``skull_landmarks.mrk.json`` (3D Slicer markups), ``guides.json``;
- ``reconstruction.ply`` (float64), ``skin_targets.mrk.json``, ``reconstruction.json``, ``fit_state.npz`` (the
  warp's pairs, for a refit after loading);
- ``metrics.json``, ``evaluation.npz`` (the signed distances and regions).

Saving writes each file atomically (a temporary file, then a rename) and ``case.json`` last; files whose content
has not changed are not rewritten (an autosave after a landmark move writes the landmarks and ``case.json``). A
save interrupted at any moment leaves a folder that loads: files newer than ``case.json`` are recognised by their
hash — edited landmarks or guides (the examiner's last edit, or a file edited in Slicer) are taken, outdated
derived files are dropped and their products marked missing — and nothing half-written is ever read.
"""

from __future__ import annotations

import hashlib
import json
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.fitting.autolandmarks import Detection, FieldOfView
from facerecon.fitting.evaluate import Evaluation
from facerecon.fitting.frame import HeadFrame
from facerecon.fitting.hints import Guides, HintOptions, load_guides
from facerecon.fitting.landmarks import LandmarkSet, markups_bytes, read_markups
from facerecon.fitting.reconstruct import HintBase, Reconstruction
from facerecon.volume.errors import FaceReconError
from facerecon.volume.files import atomic_write_bytes, settle
from facerecon.volume.mesh import Mesh, ply_bytes, read_ply
from facerecon.volume.surfaces import Surfaces, Thresholds

from . import records
from .case import DEPENDS, Case, ExtractChoice, FitChoice, Landmark, TableChoice, TrueSkinComparison
from .provenance import environment, json_bytes, npz_bytes, sha256_file

FORMAT = "facerecon case"
VERSION = 1


class CaseFolderError(FaceReconError, ValueError):
    """A folder that is not a readable case (or command output) folder; names the file and the problem."""


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _json_bytes(doc: Any) -> bytes:
    return json_bytes(doc, indent=1)


def _points(lm: LandmarkSet) -> dict[str, Any]:
    return {"names": list(lm.names), "points_lps": lm.points_lps, "status": list(lm.status),
            "descriptions": list(lm.descriptions)}  # fmt: skip


def _landmark_set(doc: dict[str, Any], points: np.ndarray) -> LandmarkSet:
    return LandmarkSet(doc["names"], points, doc["status"], doc["descriptions"])


# --- save ------------------------------------------------------------------------------------------------------
#: The surfaces' PLY bytes and SHA-256, kept while their mesh lives: an autosave after each edit would otherwise
#: serialise and hash ~12 MB of unchanged skin and skull every time (55 of its ~85 ms on the sample). The session
#: never changes a mesh in place (every step makes new ones), so the mesh object identifies its bytes.
_SURFACE_FILES: weakref.WeakKeyDictionary[Mesh, tuple[str, bytes, str]] = weakref.WeakKeyDictionary()


def _surface_file(name: str, mesh: Mesh) -> tuple[bytes, str]:
    cached = _SURFACE_FILES.get(mesh)
    if cached is None or cached[0] != name:
        data = b"".join(ply_bytes(mesh, comments=[f"facerecon case {name}", "positions float64"], double=True))
        cached = _SURFACE_FILES[mesh] = (name, data, _sha(data))
    return cached[1], cached[2]


def case_files(case: Case) -> dict[str, tuple[bytes, str]]:
    """Every file of the case folder but ``case.json``: ``{name: (bytes, sha256)}`` (computed before anything is
    written)."""
    files: dict[str, bytes] = {}
    surfaces: dict[str, tuple[bytes, str]] = {}
    if case.surfaces is not None:
        s = case.surfaces
        surfaces = {name: _surface_file(name, mesh) for name, mesh in (("skin.ply", s.skin), ("skull.ply", s.skull))}
    lm = records.described_landmarks(case)
    confidence = {n: x.confidence for n, x in case.landmarks.items() if x.confidence is not None}
    files["skull_landmarks.mrk.json"] = markups_bytes(lm, name="skull landmarks",
                                                      provenance={"tool": "facerecon case", "confidence": confidence})
    if case.guides is not None:
        files["guides.json"] = records.guides_bytes(case, {"tool": "facerecon case"})
    r = case.reconstruction
    if r is not None:
        template = case.template
        files["reconstruction.ply"] = b"".join(ply_bytes(
            r.mesh, comments=["facerecon case reconstruction", "positions float64"],
            vertex_scalars={"region": template.region.astype(np.float32)}, double=True))
        files["skin_targets.mrk.json"] = markups_bytes(r.skin_targets, name="skin targets",
                                                       provenance={"tool": "facerecon case"})  # fmt: skip
        state = {
            "pair_names": np.array(r.pair_names), "pairs_source": r.pairs_source, "pairs_target": r.pairs_target,
            "aligned_template": r.aligned_template.vertices,
            "skull_landmark_points": r.skull_landmarks.points_lps, "skin_target_points": r.skin_targets.points_lps,
        }
        if r.hint_base is not None:
            hb = r.hint_base
            state.update({"hb_pair_names": np.array(hb.pair_names), "hb_source": hb.source, "hb_target": hb.target,
                          "hb_skin_only": np.array(hb.skin_only), "hb_skin_only_source": hb.skin_only_source,
                          "hb_skull_names": np.array(list(hb.skull_points)),
                          "hb_skull_points": np.array(list(hb.skull_points.values())).reshape(-1, 3),
                          "hb_frame": np.array([hb.frame.origin, hb.frame.left, hb.frame.anterior,
                                                hb.frame.superior])})  # fmt: skip
        files["fit_state.npz"] = npz_bytes(state)
        files["reconstruction.json"] = _json_bytes({
            "skull_landmarks": _points(r.skull_landmarks), "skin_targets": _points(r.skin_targets),
            "depths": r.depths, "extra_landmarks": r.extra, "hints": r.hints, "skin_skull": r.stages,
            "notes": r.notes, "timings_s": r.timings, "versus_true_skin": case.versus_true_skin, "folds": r.folds,
            "face_model": r.face_model,
        })  # fmt: skip
    if case.registration is not None:
        files[records.REGISTRATION] = records.registration_bytes(case.registration)
    c = case.comparison
    if c is not None:
        ev = c.evaluation
        files["evaluation.npz"] = npz_bytes({"recon_signed": ev.recon_signed, "recon_region": ev.recon_region,
                                             "truth_signed": ev.truth_signed, "truth_region": ev.truth_region})
        files["metrics.json"] = _json_bytes({**ev.metrics, "landmarks": c.landmark_depths, "units": "mm",
                                             "frame": "LPS"})  # fmt: skip
    return {**surfaces, **{name: (data, _sha(data)) for name, data in files.items()}}


def case_document(case: Case, hashes: dict[str, str]) -> dict[str, Any]:
    s, t, f = case.surfaces, case.table_choice, case.fit_choice
    table = case.table
    det = case.detection
    return {
        "format": FORMAT,
        "version": VERSION,
        "frame": "LPS",
        "units": "mm",
        "input": case.input_hash() if case.input is not None else None,
        "extract": {**case.extract_choice.__dict__},
        "thresholds": None if s is None else s.thresholds.__dict__,
        "surfaces_info": None if s is None else s.info,
        "field_of_view": None if case.field_of_view is None else {
            "ijk_to_lps": case.field_of_view.ijk_to_lps, "shape_ijk": list(case.field_of_view.shape_ijk)},
        "axes_known": case.axes_known,
        "table": {"table": t.table, "sex": t.sex, "build": t.build, "csv": None if t.csv is None else str(t.csv),
                  "csv_sha256": sha256_file(t.csv) if t.csv is not None and t.csv.is_file() else None,
                  "exclude": list(t.exclude), "allow_fallback": t.allow_fallback,
                  "version": {"name": table.name, "sha256": table.sha256}},  # fmt: skip
        "fit": {"hints": None if f.hints is None else f.hints.__dict__, "extra_landmarks": f.extra_landmarks,
                "normal_radius_mm": f.normal_radius_mm, "direction_overrides": [[k, list(v)] for k, v in
                                                                                f.direction_overrides],
                "depths_from_ct": f.depths_from_ct, "face_model": f.face_model,
                "reference_directions": {k: list(v) for k, v in case.reference_directions().items()}},  # fmt: skip
        "template": {"version": case.template.info.get("version"), "source": case.template.info.get("source")},
        "landmarks": {n: {"status": lm.status, "point_lps": lm.point_lps, "confidence": lm.confidence,
                          "reason": lm.reason} for n, lm in case.landmarks.items()},  # fmt: skip
        "landmarks_source": case.landmarks_source,
        "guides": None if case.guides is None else {"points": case.guides.points, "source": case.guides.source,
                                                    "info": case.guides.info},  # fmt: skip
        "guides_source": case.guides_source,
        "detection": None if det is None else {
            "confidence": det.confidence, "reasons": det.reasons, "orientation": det.orientation,
            "frame": [det.frame.origin, det.frame.left, det.frame.anterior, det.frame.superior],
            "info": det.info, "guide_notes": det.guide_notes, "guides": det.guides,
            "landmarks": _points(det.landmarks)},  # fmt: skip
        "truth": None if case.truth is None else str(case.truth),
        "evaluation": None if case.comparison is None else {
            "truth": None if case.comparison.truth is None else str(case.comparison.truth),
            "thresholds": case.comparison.thresholds},
        "revisions": case._revision,
        "made": case._made,
        "stale": case.stale(),
        "files": hashes,
        "timings_s": case.timings,
        "notes": case.notes,
        "environment": environment(),
    }


def save_case(case: Case, folder: str | Path) -> dict[str, str]:
    """Write the case to `folder` (created if missing); returns ``{file: sha256}`` of what the folder holds.

    Files whose content is unchanged since the last save are left alone; ``case.json`` is written last. Files a
    previous save wrote that the case no longer has (a reconstruction that was dropped) are removed after
    ``case.json`` no longer lists them.
    """
    folder = Path(folder)
    files = case_files(case)  # everything computed before the first write
    hashes = {name: sha for name, (_, sha) in files.items()}
    folder.mkdir(parents=True, exist_ok=True)
    for name in [*files, "case.json"]:  # temporary files of a save that was killed mid-write
        for stale in folder.glob(f".{name}.*.part"):
            stale.unlink(missing_ok=True)
    previous = _previous_hashes(folder)
    for name, (data, _) in files.items():
        if previous.get(name) != hashes[name] or not (folder / name).is_file():
            atomic_write_bytes(folder / name, [data])
    atomic_write_bytes(folder / "case.json", [_json_bytes(case_document(case, hashes))])
    for name in set(previous) - set(hashes):
        (folder / name).unlink(missing_ok=True)
    return hashes


def _previous_hashes(folder: Path) -> dict[str, str]:
    try:
        doc = json.loads((folder / "case.json").read_text(encoding="utf-8"))
        return dict(doc.get("files") or {})
    except (OSError, ValueError, AttributeError):
        return {}


# --- load ------------------------------------------------------------------------------------------------------
def is_case_folder(path: str | Path) -> bool:
    return (Path(path) / "case.json").is_file()


def load_case(folder: str | Path) -> Case:
    """The case saved in `folder`, in the state it was saved (the CT itself is read again only when a step needs
    it). A file that does not match the hash ``case.json`` recorded is newer than it (an interrupted save, or an
    edit in another program): landmarks and guides are taken from it, derived products from it are dropped."""
    folder = Path(folder)
    path = folder / "case.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CaseFolderError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise CaseFolderError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else None
        raise CaseFolderError(f"{path}: not a facerecon case (format {found!r})")
    if doc.get("version", 0) > VERSION:
        raise CaseFolderError(f"{path}: case format version {doc['version']} is newer than this facerecon "
                              f"understands ({VERSION}); update facerecon")  # fmt: skip
    try:
        return _case_from(doc, folder)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        if isinstance(exc, FaceReconError):
            raise
        raise CaseFolderError(f"{path}: damaged case record ({type(exc).__name__}: {exc})") from None


def _case_from(doc: dict[str, Any], folder: Path) -> Case:
    recorded = doc.get("files") or {}
    present = {n: sha256_file(folder / n) for n in recorded if (folder / n).is_file()}
    fresh = {n for n in recorded if present.get(n) == recorded[n]}
    notes: list[str] = []
    inp = doc.get("input")
    t, f = doc["table"], doc["fit"]
    case = Case(
        None if inp is None else inp["path"],
        extract=ExtractChoice(**doc["extract"]),
        table=TableChoice(t["table"], t["sex"], t["build"], t["csv"], tuple(t["exclude"]), t["allow_fallback"]),
        fit=FitChoice(None if f["hints"] is None else HintOptions(**f["hints"]), f["extra_landmarks"],
                      f["normal_radius_mm"], tuple((k, tuple(v)) for k, v in f["direction_overrides"]),
                      bool(f.get("depths_from_ct", False)), f.get("face_model", "none")),
    )
    case.input_record = inp
    case.recorded_reference_directions = _directions(f.get("reference_directions"))
    if doc.get("field_of_view"):
        fov = doc["field_of_view"]
        case.field_of_view = FieldOfView(np.asarray(fov["ijk_to_lps"], float), tuple(fov["shape_ijk"]))
    case.axes_known = bool(doc.get("axes_known", True))
    case.truth = None if doc.get("truth") is None else Path(doc["truth"])
    case.timings = dict(doc.get("timings_s") or {})
    case.notes = list(doc.get("notes") or [])
    if doc.get("thresholds") and {"skin.ply", "skull.ply"} <= fresh:
        case.surfaces = Surfaces(read_ply(folder / "skin.ply"), read_ply(folder / "skull.ply"),
                                 Thresholds(**doc["thresholds"]), doc.get("surfaces_info") or {})  # fmt: skip
    elif doc.get("thresholds"):
        notes.append("skin.ply/skull.ply do not match case.json; the surfaces will be extracted again")
    if case.surfaces is not None and records.REGISTRATION in fresh:
        _take_registration(case, folder / records.REGISTRATION)
    case.landmarks = {n: Landmark(n, None if v["point_lps"] is None else np.asarray(v["point_lps"], float),
                                  v["status"], v["confidence"], v["reason"])
                      for n, v in doc["landmarks"].items()}  # fmt: skip
    case.landmarks_source = dict(doc.get("landmarks_source") or {})
    if doc.get("guides"):
        g = doc["guides"]
        case.guides = Guides({k: np.asarray(v, float) for k, v in g["points"].items()}, g["source"], g["info"])
    case.guides_source = dict(doc.get("guides_source") or {})
    if doc.get("detection"):
        d = doc["detection"]
        frame = HeadFrame(*[np.asarray(v, float) for v in d["frame"]])
        lm = d["landmarks"]
        det_lm = _landmark_set(lm, np.array([[np.nan] * 3 if p is None else p for p in lm["points_lps"]], float))
        det_lm.info["automatic"] = True
        case.detection = Detection(det_lm, d["confidence"], d["reasons"],
                                   {k: np.asarray(v, float) for k, v in d["guides"].items()}, d["guide_notes"],
                                   d["orientation"], frame, d["info"])  # fmt: skip
    if {"reconstruction.ply", "fit_state.npz", "reconstruction.json"} <= fresh:
        case.reconstruction, case.versus_true_skin = _reconstruction(folder)
    elif "reconstruction.ply" in recorded:
        notes.append("the reconstruction's files do not match case.json; it will be fitted again")
    if doc.get("evaluation") and {"evaluation.npz", "metrics.json"} <= fresh and case.reconstruction is not None:
        e = doc["evaluation"]
        arrays = np.load(folder / "evaluation.npz")
        metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
        rows = metrics.pop("landmarks", [])
        for k in ("units", "frame"):
            metrics.pop(k, None)
        ev = Evaluation(arrays["recon_signed"], arrays["recon_region"], arrays["truth_signed"], arrays["truth_region"],
                        metrics)  # fmt: skip
        skin = case.surfaces.skin if case.surfaces is not None else None
        case.comparison = TrueSkinComparison(ev, rows, None if e["truth"] is None else Path(e["truth"]),
                                             e["thresholds"], skin)  # fmt: skip
    case._revision = {k: int(doc.get("revisions", {}).get(k, 0)) for k in case._revision}
    made = doc.get("made") or {}
    have = {"surfaces": case.surfaces, "detection": case.detection, "reconstruction": case.reconstruction,
            "evaluation": case.comparison}  # fmt: skip
    case._made = {p: {k: str(v) for k, v in made[p].items()} for p in DEPENDS if p in made and have[p] is not None}
    # Landmarks or guides newer than case.json (an interrupted autosave, or edited elsewhere): take them.
    if "skull_landmarks.mrk.json" in present and "skull_landmarks.mrk.json" not in fresh:
        _take_markups(case, folder / "skull_landmarks.mrk.json")
        notes.append("skull_landmarks.mrk.json is newer than case.json; its landmarks were taken")
    if "guides.json" in present and "guides.json" not in fresh:
        g = load_guides(folder / "guides.json")
        case.set_guides(g, {**case.guides_source, "edited": True})
        notes.append("guides.json is newer than case.json; its guides were taken")
    case.notes += notes
    return case


def _take_markups(case: Case, path: Path) -> None:
    lm = read_markups(path)
    landmarks = dict(case.landmarks)
    for n, p, s in zip(lm.names, lm.points_lps, lm.status, strict=True):
        if n not in landmarks:
            continue
        old = landmarks[n]
        if s == "undefined":
            if old.defined:
                landmarks[n] = Landmark(n, None, "pending", None, "")
        elif old.point_lps is None or np.linalg.norm(old.point_lps - p) > 1e-4:  # markups round to 1e-5 mm
            landmarks[n] = Landmark(n, p, "placed", None, "placed by the examiner")
    case.set_landmarks(landmarks, case.landmarks_source)


def _reconstruction(folder: Path) -> tuple[Reconstruction, dict | None]:
    rec = json.loads((folder / "reconstruction.json").read_text(encoding="utf-8"))
    st = np.load(folder / "fit_state.npz")
    mesh = read_ply(folder / "reconstruction.ply")
    hb = None
    if "hb_source" in st:
        fr = st["hb_frame"]
        hb = HintBase([str(x) for x in st["hb_pair_names"]], st["hb_source"], st["hb_target"],
                      [str(x) for x in st["hb_skin_only"]], st["hb_skin_only_source"],
                      dict(zip([str(x) for x in st["hb_skull_names"]], st["hb_skull_points"], strict=True)),
                      HeadFrame(fr[0], fr[1], fr[2], fr[3]))  # fmt: skip
    result = Reconstruction(
        mesh, _landmark_set(rec["skull_landmarks"], st["skull_landmark_points"]),
        _landmark_set(rec["skin_targets"], st["skin_target_points"]), rec["depths"], rec["extra_landmarks"],
        rec["hints"], rec["skin_skull"], rec["notes"], rec["timings_s"], [str(x) for x in st["pair_names"]],
        st["pairs_source"], st["pairs_target"], Mesh(st["aligned_template"], mesh.faces), {}, None, hb,
        rec.get("folds", {}), rec.get("face_model", {"model": "none"}),
    )
    return result, rec.get("versus_true_skin")


# --- the folders the commands write ----------------------------------------------------------------------------
def check_sealed(folder: Path, record: dict[str, Any], record_name: str, names: tuple[str, ...]) -> None:
    """Refuse files among `names` in `folder` that are not the ones `record_name` describes (changed since, or
    copied in from another run). Records written before hashes were kept are trusted as they are."""
    hashes = record.get("outputs_sha256", {})
    for name in names:
        if name in hashes and (folder / name).is_file() and sha256_file(folder / name) != hashes[name]:
            raise CaseFolderError(f"{folder / name}: not the file {record_name} describes (changed since, or copied "
                                  "from another run); run the command again")  # fmt: skip


def _directions(recorded: dict[str, Any] | None) -> dict[str, tuple[float, float, float]]:
    """Reference directions as a record keeps them (name -> [x, y, z]); a record from before them has none."""
    return {str(k): (float(v[0]), float(v[1]), float(v[2])) for k, v in (recorded or {}).items()}


def case_from_extract_folder(folder: str | Path) -> tuple[Case, dict[str, Any]]:
    """A case holding the surfaces a `facerecon extract` folder has (its CT is not read); returns it and the
    extract record."""
    folder = Path(folder)
    settle(folder)
    try:
        record = json.loads((folder / "extract.json").read_text(encoding="utf-8"))
        skull = read_ply(folder / "skull.ply")
        skin = read_ply(folder / "skin.ply") if (folder / "skin.ply").is_file() else Mesh(np.zeros((0, 3)), [])
        vol, th = record["volume"], record["thresholds"]
        case = Case(record["input"]["path"], extract=ExtractChoice(
            series_uid=record["parameters"].get("series_uid"), skin_hu=th["skin_hu"], bone_hu=th["bone_hu"]))
        case.field_of_view = FieldOfView(np.asarray(vol["ijk_to_lps"], float), tuple(vol["shape_ijk"]))
        thresholds = Thresholds(th["skin_hu"], th["bone_hu"], th.get("air_mode_hu"), th.get("soft_tissue_mode_hu"),
                                th.get("skin_method", ""), th.get("bone_method", ""))  # fmt: skip
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise CaseFolderError(f"{folder}: not a usable `facerecon extract` folder (needs extract.json and "
                              f"skull.ply): {exc}") from None  # fmt: skip
    check_sealed(folder, record, "extract.json", ("skull.ply", "skin.ply"))
    case.axes_known = bool(vol.get("meta", {}).get("orientation_known", True))
    case.input_record = {k: v for k, v in record["input"].items() if k != "format"}
    case.surfaces = Surfaces(skin, skull, thresholds, {"parameters": record.get("parameters", {})})
    case.mark_made("surfaces")
    if _sealed(folder, record, records.REGISTRATION):
        _take_registration(case, folder / records.REGISTRATION)
    return case, record


def _sealed(folder: Path, record: dict[str, Any], name: str) -> bool:
    """Whether `folder` holds `name` as the `record` that lists it describes (a file that does not match is not
    an error where it only spares work: it is not used)."""
    sha = record.get("outputs_sha256", {}).get(name)
    return sha is not None and (folder / name).is_file() and sha256_file(folder / name) == sha


def _take_registration(case: Case, path: Path) -> None:
    """The registration a folder keeps with the skull it has (written with it), for the case's skull as read
    (it was made on that bone surface before its isolation, as the extraction that wrote both used it)."""
    reg = records.read_registration(path)
    if reg is not None and reg.info["made_on"]["options"].get("axes_known") == case.axes_known:
        case.skull_registration = (case.surfaces.skull, reg)


def case_from_reconstruction_folder(folder: str | Path) -> tuple[Case, dict[str, Any]]:
    """A case holding the reconstruction a `facerecon reconstruct` folder has, its skull landmarks and its
    choices (the CT is read again by the steps that need it, extracted at the levels the reconstruction used);
    returns it and the reconstruction record."""
    folder = Path(folder)
    settle(folder)
    record_path = folder / "reconstruction.json"
    if not record_path.is_file():
        raise CaseFolderError(f"{folder}: not a reconstruction folder (no reconstruction.json); "
                              "run the reconstruction first")  # fmt: skip
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CaseFolderError(f"{record_path}: unreadable reconstruction record ({exc})") from None
    check_sealed(folder, record, "reconstruction.json", ("reconstruction.ply", "skull_landmarks.mrk.json"))
    try:
        p = record["parameters"]
        th = p.get("thresholds", {})
        exact = p.get("iso_levels_exact") or {"skin": th.get("skin_hu"), "bone": th.get("bone_hu")}
        case = Case(record["input"]["path"],
                    extract=ExtractChoice(series_uid=p.get("series_uid"), skin_hu=exact["skin"],
                                          bone_hu=exact["bone"]),
                    table=TableChoice(p.get("table", record["table"]["name"]), p["sex"], p["build"],
                                      p.get("table_csv"), tuple(p["exclude"]), p["allow_fallback"]),
                    fit=FitChoice(None if p.get("hints") is None else HintOptions(**p["hints"]),
                                  p.get("extra_landmarks", True), p.get("normal_radius_mm", 5.0),
                                  tuple((k, tuple(v)) for k, v in p.get("direction_overrides", {}).items()),
                                  bool(p.get("depths_from_ct", False)), p.get("face_model", "none")))  # fmt: skip
        mesh = read_ply(folder / "reconstruction.ply")
        landmarks = read_markups(folder / "skull_landmarks.mrk.json")
        depths = record.get("depths", {})
    except (KeyError, TypeError) as exc:
        raise CaseFolderError(f"{record_path}: not a reconstruction record ({exc})") from None
    case.input_record = {k: v for k, v in record["input"].items() if k != "format"}
    case.recorded_reference_directions = _directions(p.get("reference_directions"))
    if _sealed(folder, record, records.REGISTRATION):  # taken if the CT extracted again gives the same bone
        case.recorded_registration = records.read_registration(folder / records.REGISTRATION)
    case.set_landmark_set(landmarks, {"kind": "file", "path": str(folder / "skull_landmarks.mrk.json")})
    # The guides the fit used (a file named in the record, or the measured ones the folder keeps), for a fit
    # made again with the same choices (the perfect-depth decomposition).
    g = record.get("guides_file") or {}
    guides_path = Path(g["path"]) if g.get("path") else folder / "guides.json"
    if g and guides_path.is_file():
        case.set_guides(load_guides(guides_path), {"kind": "file", "path": str(guides_path),
                                                   "sha256": g.get("sha256")})  # fmt: skip
    empty = LandmarkSet([], np.zeros((0, 3)))
    case.reconstruction = Reconstruction(mesh, landmarks.defined(), empty, depths, record.get("extra_landmarks", {}),
                                         record.get("hints", []), record.get("skin_skull", []),
                                         record.get("notes", []), {})  # fmt: skip
    case.versus_true_skin = record.get("versus_true_skin")
    case.mark_made("reconstruction")
    return case, record
