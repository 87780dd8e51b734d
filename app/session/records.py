"""The files a case's steps are recorded in: the JSON records (from the case's objects) and the meshes, markups
and tables written beside them. The commands write these; a case folder holds the same files.

Every writer computes everything before its first file, writes each file atomically, and its JSON record last
(which lists the other files), so a failed run leaves an earlier result whole.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from facerecon.fitting.autolandmarks import Detection, Registration, registration_arrays, registration_from_arrays
from facerecon.fitting.colour import DEFAULT_COLOURS, Colours, hsv_rgb, texture, texture_uv
from facerecon.fitting.evaluate import REGIONS, SIGN_NOTE, error_colours
from facerecon.fitting.expressions import (
    PRESETS,
    BoneGuard,
    ExpressionError,
    Globe,
    Hinge,
    Poser,
    jacobians,
    shipped_expressions,
)
from facerecon.fitting.eyes import EYE_RADIUS_MM, Eye, lid_edges, place_eyes, with_sockets
from facerecon.fitting.landmarks import LandmarkSet, write_markups
from facerecon.fitting.mouth import cavity, mouth_edge
from facerecon.fitting.reconstruct import depth_uncertainty, fitted_map
from facerecon.fitting.skull_atlas import load_atlas
from facerecon.fitting.skull_parts import condyles, mandible_faces
from facerecon.fitting.tables import VALIDATION_ONLY
from facerecon.fitting.warp import ThinPlateWarp
from facerecon.resources import resource_path
from facerecon.volume.files import atomic_write_bytes
from facerecon.volume.gltf import GltfMesh, write_glb
from facerecon.volume.mesh import Mesh, write_ply

from .case import Case
from .provenance import environment, hash_input, npz_bytes, sha256_file, write_json

EXTRACT_OUTPUTS = {
    "skin.ply": "outer skin, binary PLY, vertices in the CT's LPS mm, outward normals",
    "skull.ply": "cranium and mandible, binary PLY, LPS mm, outward normals",
}
OTHER_BONE = {"other_bone.ply": "the other bone above the neck (cervical spine, hyoid), binary PLY, LPS mm"}
LANDMARK_OUTPUTS = {
    "skull_landmarks.mrk.json": "the 38 catalogue skull landmarks, 3D Slicer markups, LPS mm; undefined where the "
                                "anatomy is not in the scan; description = reason and confidence",
    "guides.json": "hint guides for the reconstruction (LPS mm), with how each was obtained",
    "landmarks.json": "confidences, reasons, orientation (midsagittal plane, Frankfort horizontal, rotation from the "
                      "scanner axes), registration figures, timings and provenance",
}  # fmt: skip
WARP_STATE = "warp_state.npz"
REGISTRATION = "registration.npz"
REGISTRATION_OUTPUT = {REGISTRATION: "the reference skull's registration to this skull (what isolates the skull, tells "
                                     "the mandible apart and carries the landmarks), for the commands that read "
                                     "this folder: made again only if the bone surface differs"}  # fmt: skip
EXPRESSIONS_RECORD = "expressions.json"
CUSTOM_EXPRESSION = "custom"  # the name of an expression given by action units or shapes rather than a preset
EXPRESSION_FILES = tuple(f"reconstruction_{n}.ply" for n in (*PRESETS, CUSTOM_EXPRESSION))
EVALUATE_FILES = ("error_map.ply", "distances.csv", "metrics.json", "report.html", "report.pdf")
# Each command's files, in the order the commands build on each other, with the record that marks a folder as one
# of its results. A run replaces its own files and those of the later commands made in the same folder (they were
# made from what it replaces); the files of the earlier commands stay.
RESULT_SETS = (
    ("extract.json", (*EXTRACT_OUTPUTS, *OTHER_BONE, REGISTRATION, "preview.png", "extract.json")),
    ("landmarks.json", (*LANDMARK_OUTPUTS, "landmarks.png")),
    ("reconstruction.json", (*LANDMARK_OUTPUTS, "landmarks.png", REGISTRATION, "reconstruction.ply",
                             "reconstruction.obj", "skin_targets.mrk.json", "preview.png", WARP_STATE,
                             *EXPRESSION_FILES, EXPRESSIONS_RECORD, "reconstruction.glb", "reconstruction.mtl",
                             "reconstruction_texture.png", "eyes.ply", "mouth.ply", "reconstruction.json")),
    ("metrics.json", EVALUATE_FILES),
)  # fmt: skip


def replaced_by(record_name: str, folder: Path) -> set[str]:
    """The files a run that writes `record_name` (``extract.json``, ...) replaces in `folder` (see RESULT_SETS)."""
    names = [r for r, _ in RESULT_SETS]
    later = RESULT_SETS[names.index(record_name):]
    out = set(later[0][1])
    for record, files in later[1:]:
        if (folder / record).is_file():
            out.update(files)
    return out


def sealed(record: dict[str, Any], folder: Path) -> dict[str, Any]:
    """`record` with the SHA-256 of each of its outputs already written in `folder`, so a reader can tell that
    the files it finds are the ones this record describes (:func:`facerecon.session.folder.check_sealed`)."""
    hashes = {name: sha256_file(folder / name) for name in record.get("outputs", {}) if (folder / name).is_file()}
    return {**record, "outputs_sha256": hashes}


def _rounded(timings: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 3) for k, v in timings.items()}


def meta_for_record(meta: dict[str, Any]) -> dict[str, Any]:
    """Volume metadata fit for JSON (long per-file lists shortened)."""
    out = {}
    for key, value in meta.items():
        if isinstance(value, (list, tuple)) and len(value) > 50:
            value = list(value[:50]) + [f"... {len(value) - 50} more"]
        out[key] = value
    return out


def input_record(case: Case) -> dict[str, Any]:
    return {**case.input_hash(), "format": case.volume.meta.get("format") if case.volume is not None else None}


# --- extract ---------------------------------------------------------------------------------------------------
def left_out(info: dict[str, Any]) -> list[str]:
    """What the extraction found that is not the patient's skin or skull, and what it changed of the skin, in a few
    words each; `info` is ``extract.json`` or the surfaces' own record (the same keys)."""
    body, iso = info.get("body") or {}, (info.get("skull") or {}).get("isolation") or {}
    under, streaks = (info.get("skin") or {}).get("under_mask") or {}, info.get("metal_streaks") or {}
    out = []
    if body.get("mask", {}).get("found"):
        lattice = (f"; its lattice taken off the skin where it lies on it, {under['lowered_more_than_0.5mm_cm2']:.0f} "
                   f"cm2 lowered by > 0.5 mm" if under.get("applied") else "; where it lies on the skin it stays")
        out.append(f"a thermoplastic mask ({body['mask']['ml']:.0f} ml{lattice})")
    if body.get("other_wide_thin_ml", 0) > 20:
        out.append(f"couch and holder shells ({body['other_wide_thin_ml']:.0f} ml)")
    objects = (body.get("entering_objects") or {}).get("objects") or []
    if objects:
        out.append(f"{len(objects)} object{'s' if len(objects) > 1 else ''} entering the body, e.g. a bite block "
                   f"({sum(o['outside_ml'] + o['inside_removed_ml'] for o in objects):.1f} ml; the skin closed "
                   "over where it entered)")
    if body.get("neck", {}).get("cut"):
        out.append(f"the bone below the neck ({body['neck']['cut_mm_below_top']:.0f} mm below the top of the head)")
    if iso.get("triangles_other"):
        out.append(f"bone that is not skull, e.g. the cervical spine ({iso['triangles_other']:,} triangles, "
                   "other_bone.ply)")
    if streaks.get("streaks_found"):
        out.append(f"streaks from metal across the skin ({len(streaks['slices_changed'])} slices calmed)")
    return out


def extract_record(case: Case, outputs: dict[str, str], timings: dict[str, float]) -> dict[str, Any]:
    """``extract.json``: `timings` are the command's own (loading, extraction, hashing, writing, preview)."""
    surfaces, volume = case.surfaces, case.volume
    c = case.extract_choice
    return {
        "tool": "facerecon extract",
        "input": input_record(case),
        "volume": {**volume.describe(), "meta": meta_for_record(volume.meta)},
        "thresholds": surfaces.thresholds.as_dict(),
        "parameters": {"series_uid": c.series_uid, "skin_hu_given": c.skin_hu, "bone_hu_given": c.bone_hu,
                       **surfaces.info["parameters"]},  # fmt: skip
        "skin": surfaces.info["skin"],
        "skull": surfaces.info["skull"],
        "orientation": (surfaces.info["skull"].get("isolation") or {}).get("orientation"),
        "foreign_objects": surfaces.info.get("foreign_objects"),
        "metal_streaks": surfaces.info.get("metal_streaks"),
        "body": surfaces.info.get("body"),
        "outputs": outputs,
        "timings_s": {**_rounded(timings), **surfaces.info["timings_s"]},
        "environment": environment(),
    }


def mesh_comments(case: Case, tool: str) -> list[str]:
    return [f"facerecon {tool} of {case.title}", f"input sha256 {case.input_hash()['sha256']}"]


def write_surfaces(case: Case, out: Path) -> dict[str, str]:
    """``skin.ply`` and ``skull.ply`` as `facerecon extract` writes them."""
    s = case.surfaces
    comment = mesh_comments(case, "extract")
    write_ply(s.skin, out / "skin.ply", comments=comment + [f"skin iso-level {s.thresholds.skin:.1f}"])
    write_ply(s.skull, out / "skull.ply", comments=comment + [f"bone iso-level {s.thresholds.bone:.1f}"])
    if s.other_bone is not None and s.other_bone.n_triangles:
        write_ply(s.other_bone, out / "other_bone.ply", comments=comment + ["bone that is not cranium or mandible"])
        return {**EXTRACT_OUTPUTS, **OTHER_BONE}
    return dict(EXTRACT_OUTPUTS)


def registration_bytes(reg: Registration) -> bytes:
    """``registration.npz`` of `reg` (arrays only: :func:`registration_arrays`; the same bytes for the same
    registration)."""
    return npz_bytes(registration_arrays(reg))


def write_registration(case: Case, out: Path) -> dict[str, str]:
    """``registration.npz`` of the case's registration, if it has one for its skull; the outputs entry."""
    if case.registration is None:
        return {}
    atomic_write_bytes(out / REGISTRATION, [registration_bytes(case.registration)])
    return dict(REGISTRATION_OUTPUT)


def read_registration(path: Path) -> Registration | None:
    """The registration a folder keeps, or None if it has none usable (missing, unreadable, from before the
    registration recorded what it was made on, or made on another reference skull): it is then made again."""
    try:
        with np.load(path, allow_pickle=False) as arrays:
            reg = registration_from_arrays(arrays)
    except (OSError, KeyError, ValueError, EOFError):
        return None
    made = reg.info.get("made_on") or {}
    return reg if made.get("reference_sha256") == load_atlas().mesh.sha256() else None


# --- landmarks -------------------------------------------------------------------------------------------------
def atlas_provenance() -> dict[str, Any]:
    """Version and file hashes of the shipped reference skull."""
    folder = resource_path("skull_atlas")
    info = json.loads((folder / "atlas.json").read_text())
    return {"version": info["version"], "credit": info["source"]["credit"],
            "sha256": {f: sha256_file(folder / f) for f in ("skull_atlas.npz", "skull_landmarks.mrk.json",
                                                             "guides.json")}}  # fmt: skip


def described_landmarks(case: Case) -> LandmarkSet:
    """The case's skull landmarks for a markups file: every catalogue id, each description its reason and, for
    automatic ones, ``[confidence c]``; status defined/undefined as Slicer knows it."""
    lm = case.landmark_set()
    desc = []
    for name, d in zip(lm.names, lm.descriptions, strict=True):
        c = case.landmarks[name].confidence
        desc.append(f"{d} [confidence {c:.2f}]" if c is not None else d)
    return LandmarkSet(lm.names, lm.points_lps, lm.status, desc, dict(lm.info))


def guides_document(case: Case, provenance: dict[str, Any]) -> dict[str, Any]:
    g = case.guides
    return {"frame": "LPS", "units": "mm", "automatic": case.guides_source.get("kind") == "automatic",
            "points": {k: [round(float(c), 4) for c in v] for k, v in (g.points if g else {}).items()},
            "notes": (g.info.get("notes") if g else None) or {}, "facerecon": provenance}  # fmt: skip


def guides_bytes(case: Case, provenance: dict[str, Any]) -> bytes:
    """``guides.json`` as the commands and the case folder write it."""
    return json.dumps(guides_document(case, provenance), indent=1).encode()


def write_landmark_files(case: Case, out: Path, provenance: dict[str, Any]) -> dict[str, str]:
    """``skull_landmarks.mrk.json`` (all 38, with reasons and confidences) and ``guides.json``."""
    out.mkdir(parents=True, exist_ok=True)
    automatic = case.landmarks_source.get("kind") == "automatic"
    confidence = {n: lm.confidence for n, lm in case.landmarks.items() if lm.confidence is not None}
    write_markups(described_landmarks(case), out / "skull_landmarks.mrk.json",
                  name="automatic skull landmarks" if automatic else "skull landmarks",
                  provenance={**provenance, "automatic": automatic, "confidence": confidence})  # fmt: skip
    atomic_write_bytes(out / "guides.json", [guides_bytes(case, provenance)])
    return {k: v for k, v in LANDMARK_OUTPUTS.items() if k != "landmarks.json"}


def detection_summary(case: Case) -> dict[str, Any]:
    """The detector's summary with the case's current landmark states (an examiner's edits show)."""
    det: Detection = case.detection
    out = det.summary()
    out["landmarks"] = {n: {"position_lps": None if lm.point_lps is None else [round(float(c), 4)
                                                                               for c in lm.point_lps],
                            "confidence": lm.confidence,
                            "status": "defined" if lm.defined else "undefined", "reason": lm.reason,
                            "case_status": lm.status}
                        for n, lm in case.landmarks.items()}  # fmt: skip
    out["undefined"] = [n for n, lm in case.landmarks.items() if not lm.defined]
    out["low_confidence"] = case.low_confidence_landmarks()
    return out


def landmarks_record(case: Case, source: dict[str, Any], outputs: dict[str, str],
                     timings: dict[str, float]) -> dict[str, Any]:  # fmt: skip
    """``landmarks.json``: `timings` are the command's own (reading, detection, writing)."""
    det = case.detection
    return {
        "tool": "facerecon landmarks",
        "input": source,
        "atlas": atlas_provenance(),
        "parameters": {**det.info["parameters"], "series_uid": case.extract_choice.series_uid},
        **detection_summary(case),
        "outputs": {**outputs, "landmarks.json": LANDMARK_OUTPUTS["landmarks.json"]},
        "timings_s": {**_rounded(timings), **{f"detect.{k}": v for k, v in det.info["timings_s"].items()}},
        "environment": environment(),
    }


# --- reconstruct -----------------------------------------------------------------------------------------------
def fit_left_out(result) -> str:
    """What a fit did not use and why, in a line for the CLI and the status bar ("" when it used everything):
    the landmarks whose skin targets lay inside the skull (:data:`.reconstruct.HULL_INSIDE_MM`)."""
    deep = result.extra.get("targets_inside_skull_mm") or {}
    if not deep:
        return ""
    return ("not used: " + ", ".join(f"{n} ({v:g} mm)" for n, v in deep.items())
            + ": the skin targets lie that deep inside the skull's hull (the depth rays run into a cavity)")


def write_obj(mesh: Mesh, uv: np.ndarray, face_uv: np.ndarray, path: Path, comments: list[str],
              material: str | None = None) -> None:  # fmt: skip
    """Wavefront OBJ with texture coordinates (positions in LPS mm, stated in the header); with `material`, it
    uses the material of that name from ``<stem>.mtl`` beside it."""
    lines = ["# facerecon reconstruction, frame LPS, units mm"] + [f"# {c}".replace("\n", " ") for c in comments]
    if material is not None:
        lines += [f"mtllib {path.stem}.mtl", f"usemtl {material}"]
    lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    f, t = mesh.faces + 1, face_uv + 1
    lines += [f"f {a}/{d} {b}/{e} {c}/{g}" for (a, b, c), (d, e, g) in zip(f, t, strict=True)]
    atomic_write_bytes(path, [("\n".join(lines) + "\n").encode("utf-8")])  # OBJ readers take UTF-8 comments


def reconstruction_provenance(case: Case) -> dict[str, Any]:
    return {"tool": "facerecon reconstruct", "input_sha256": case.input_hash()["sha256"],
            "template_version": case.template.info.get("version")}  # fmt: skip


def landmark_source(case: Case) -> dict[str, Any]:
    """Where the skull landmarks came from: the user's file, the automatic detector (with its confidences), or
    the examiner in the workstation."""
    src = case.landmarks_source
    if src.get("kind") != "automatic":
        return {**{k: v for k, v in src.items() if k != "kind"}, "automatic": False, "kind": src.get("kind")}
    summary = detection_summary(case)
    det = case.detection
    return {
        "automatic": True,
        "method": summary["method"],
        "atlas": atlas_provenance(),
        "confidence": {n: lm.confidence for n, lm in case.landmarks.items() if lm.confidence is not None},
        "reasons": {n: lm.reason for n, lm in case.landmarks.items()},
        "undefined": summary["undefined"],
        "low_confidence": summary["low_confidence"],
        "orientation": summary["orientation"],
        "registration": summary["registration"],
        "parameters": det.info["parameters"],
        "edited_by_examiner": [n for n, lm in case.landmarks.items() if lm.status == "placed"],
    }


def guides_source(case: Case) -> dict[str, Any] | None:
    src = case.guides_source
    if src.get("kind") == "file":
        return {"path": src["path"], "sha256": src["sha256"], **({"edited": True} if src.get("edited") else {})}
    if src.get("kind") == "automatic" and case.guides is not None:
        return {"automatic": True, "points": sorted(case.guides.points), "notes": case.guides.info.get("notes"),
                **({"edited": True} if src.get("edited") else {})}  # fmt: skip
    return None


def reconstruction_record(case: Case, outputs: dict[str, str], timings: dict[str, float]) -> dict[str, Any]:
    """``reconstruction.json``: `timings` are the command's own (loading, extraction, landmarks, writing)."""
    result, template, table = case.reconstruction, case.template, case.table
    t, f = case.table_choice, case.fit_choice
    return {
        "tool": "facerecon reconstruct",
        **({"validation_only": VALIDATION_ONLY} if f.depths_from_ct else {}),
        "input": input_record(case),
        "landmarks_file": landmark_source(case),
        "guides_file": guides_source(case),
        "parameters": {
            "table": t.table, "table_csv": None if t.csv is None else str(t.csv),
            "sex": t.sex, "build": t.build, "exclude": list(t.exclude), "allow_fallback": t.allow_fallback,
            "normal_radius_mm": f.normal_radius_mm, "extra_landmarks": f.extra_landmarks,
            "direction_overrides": {k: list(v) for k, v in f.direction_overrides},
            "depths_from_ct": f.depths_from_ct, "face_model": f.face_model,
            # The reference skull's depth directions on this skull (a skull normal far from one may give way).
            "reference_directions": {k: list(v) for k, v in case.reference_directions().items()},
            "hints": None if f.hints is None else f.hints.__dict__, "series_uid": case.extract_choice.series_uid,
            "thresholds": case.surfaces.thresholds.as_dict(), "skull_triangles": case.surfaces.skull.n_triangles,
            # Unrounded, so that `evaluate` on this folder extracts the very skin this fit saw (a level 0.005 HU
            # off gives a differently decimated mesh, and figures a few tenths of a point apart).
            "iso_levels_exact": {"skin": float(case.surfaces.thresholds.skin),
                                 "bone": float(case.surfaces.thresholds.bone)},
        },  # fmt: skip
        "table": table.describe(),
        "template": template.info,
        "skull_landmarks": result.skull_landmarks.as_dict(),
        "depths": result.depths,
        "extra_landmarks": result.extra,
        "hints": result.hints,
        "skin_targets": result.skin_targets.as_dict(),
        "skin_skull": result.stages,
        "folds": result.folds,
        "face_model": result.face_model,
        "versus_true_skin": case.versus_true_skin,
        "notes": result.notes,
        "outputs": outputs,
        "timings_s": {**_rounded(timings), **{f"fit.{k}": v for k, v in result.timings.items()}},
        "environment": environment(),
    }


def write_reconstruction(case: Case, out: Path, *, pictures: dict[str, str] | None = None,
                         timings: dict[str, float] | None = None,
                         expressions: dict[str, dict[str, float]] | None = None,
                         look: Look | None = None) -> dict[str, Any]:  # fmt: skip
    """What `facerecon reconstruct` writes: the head as PLY and OBJ, the skull landmarks (all of them, with
    confidences, and the guides when automatic), the skin targets, the fit's map (``warp_state.npz``, for
    `facerecon pose`), the coloured head (`look`, default :func:`head_look`: texture, ``.mtl``, eyes,
    ``reconstruction.glb`` with every preset as a morph target), the head with each of `expressions` (name ->
    shape weights), and ``reconstruction.json`` last."""
    out.mkdir(parents=True, exist_ok=True)
    result, template, table = case.reconstruction, case.template, case.table
    t = case.table_choice
    depths = (f"depths measured on this CT ({VALIDATION_ONLY})" if case.fit_choice.depths_from_ct else
              f"table {table.name} " + ("(one depth per landmark)" if table.single_column else f"{t.sex} {t.build}"))
    comments = mesh_comments(case, "reconstruct") + [f"template {template.info.get('version')}", depths]
    scalars = {"region": template.region.astype(np.float32)}
    if case.fit_choice.depths_from_ct:
        sd, uncertainty = None, {"available": False, "why": "perfect depths: measured on this CT, not a table's"}
    else:
        sd, uncertainty = depth_uncertainty(result, table, case.reconstruct_options(), case.guides)
    if sd is not None:
        scalars["depth_sd_mm"] = sd.astype(np.float32)
    write_ply(result.mesh, out / "reconstruction.ply", comments=comments, vertex_scalars=scalars)
    write_obj(result.mesh, texture_uv(template), template.face_uv, out / "reconstruction.obj", comments, "skin")
    prov = reconstruction_provenance(case)
    files: dict[str, str] = {
        "reconstruction.ply": "fitted head, template vertex order, LPS mm, per-vertex region code"
        + ("; depth_sd_mm: the SD of the surface along its normal from the table's depth SDs" if sd is not None
           else ""),
        "reconstruction.obj": "the same with the template's texture coordinates and its material "
                              "(reconstruction.mtl, reconstruction_texture.png)",
        "skull_landmarks.mrk.json": "skull landmarks (3D Slicer markups, LPS)",
    }
    if case.landmarks_source.get("kind") == "automatic":
        # The detector's own files: all 38 landmarks (undefined ones too) with confidences, and the guides.
        files.update(write_landmark_files(case, out, {**prov, "atlas": atlas_provenance()}))
    else:
        write_markups(result.skull_landmarks, out / "skull_landmarks.mrk.json", name="skull landmarks",
                      provenance=prov)  # fmt: skip
    write_markups(result.skin_targets, out / "skin_targets.mrk.json", name="skin targets", provenance=prov)
    files["skin_targets.mrk.json"] = "skin targets (catalogue ids) after depths, extra landmarks and hints"
    hinge, look = case_hinge(case), look or head_look(case)
    globes = eye_globes(look.eyes)
    warp, linear = write_warp_state(result, out, hinge, globes)
    files[WARP_STATE] = ("the fit's last warp, the similarity's scale and rotation, the jaw's hinge and the eyes "
                         "(what `facerecon pose` needs)")  # fmt: skip
    files.update(write_registration(case, out))
    poser = head_poser(case, result.mesh, jacobians(warp, linear, result.aligned_template.vertices, result.mesh.faces),
                       hinge, globes)  # fmt: skip
    files.update(write_textured(poser, template, look, out, comments))
    if expressions:
        made = write_expressions(poser, expressions, out, comments, template)
        files.update({e["file"]: f"the fitted head with expression {n}, the vertex order of reconstruction.ply"
                      for n, e in made.items()})  # fmt: skip
        files[EXPRESSIONS_RECORD] = "the expressions made: their shapes' weights, what they moved, bone checks"
    files.update(pictures or {})
    record = sealed({**reconstruction_record(case, files, timings or {}), "uncertainty": uncertainty}, out)
    write_json(out / "reconstruction.json", record)
    return record


# --- expressions -----------------------------------------------------------------------------------------------
def case_hinge(case: Case) -> Hinge | None:
    """The jaw's hinge of the case's skull: through the CT's condyles, the reference skull's condyle tops carried
    by the registration that isolated the skull (none when the isolation was skipped: a phantom, a bone surface
    the reference does not fit)."""
    reg, surfaces = case.registration, case.surfaces
    if reg is None:
        return None
    if surfaces.info.get("skull", {}).get("isolation", {}).get("skipped"):
        return None
    return Hinge.through(*condyles(load_atlas(), reg), "the CT's condyles (the reference skull's condyle tops "
                         "through its registration to this skull)")  # fmt: skip


def eye_globes(eyes: list[Eye]) -> list[Globe]:
    """The eyeballs as the lids see them."""
    return [Globe(e.centre, EYE_RADIUS_MM, (e.apex - e.centre) / np.linalg.norm(e.apex - e.centre)) for e in eyes]


def case_globes(case: Case) -> list[Globe]:
    """The eyeballs this case's skull places (:func:`head_look`'s, without making the texture)."""
    frame = {k: np.asarray(v, float) for k, v in case.reconstruction.extra["head_frame"].items()}
    eyes, _ = place_eyes(case.reconstruction.skull_landmarks, frame["left"], frame["anterior"], frame["superior"])
    return eye_globes(eyes)


def head_poser(case: Case, mesh: Mesh, maps: np.ndarray, hinge: Hinge | None,
               globes: list[Globe] | None = None) -> Poser:  # fmt: skip
    """The :class:`Poser` of a fitted head: with the case's skull (and CT, if read) as its :class:`BoneGuard`
    when the case has its registration, the jaw about `hinge`, the lids resting on `globes`."""
    template = case.template
    guard = None
    if hinge is not None and case.skull_registration is not None:
        skull, reg = case.skull_registration
        volume = case.volume
        guard = BoneGuard(skull, mandible_faces(skull, load_atlas(), reg), hinge, volume=volume,
                          bone_level=case.surfaces.thresholds.bone if volume is not None else None)  # fmt: skip
    return Poser(mesh, maps, shipped_expressions(len(mesh.vertices)), template.region, template.region_names,
                 template.mesh.vertices, hinge, guard, globes)  # fmt: skip


def write_warp_state(result, out: Path, hinge: Hinge | None = None,
                     globes: list[Globe] | None = None) -> tuple[ThinPlateWarp, np.ndarray]:  # fmt: skip
    """``warp_state.npz``: the fit's last warp (pairs and smoothing) from the aligned template, the similarity's
    linear part, the jaw's `hinge` (if known), the eyes' `globes` and the fitted head's vertices at full
    precision (``reconstruction.ply`` has them in float32: :func:`posed_head`); returns the warp and the linear
    part."""
    warp, linear = fitted_map(result)
    smoothing = warp.smoothing if warp.smoothing is not None else np.zeros(len(warp.source))
    buf = io.BytesIO()
    extra = ({"hinge_centre": hinge.centre, "hinge_axis": hinge.axis, "hinge_source": np.array(hinge.source)}
             if hinge is not None else {})  # fmt: skip
    if globes:
        extra.update(globe_centres=np.array([g.centre for g in globes]), globe_gazes=np.array([g.gaze for g in globes]),
                     globe_radii=np.array([g.radius for g in globes]))  # fmt: skip
    np.savez_compressed(buf, pair_names=np.array(result.pair_names), pairs_source=warp.source,
                        pairs_target=warp.target, smoothing=smoothing, linear=linear,
                        aligned_template=result.aligned_template.vertices, head_vertices=result.mesh.vertices,
                        **extra)  # fmt: skip
    atomic_write_bytes(out / WARP_STATE, [buf.getvalue()])
    return warp, linear


def posed_head(folder: Path, mesh: Mesh) -> Mesh:
    """The head `facerecon pose` poses: `mesh` (a folder's ``reconstruction.ply``) at the precision the fit
    had, from ``warp_state.npz`` where that agrees with it to the PLY's float32 rounding, so that a head posed
    again is the one ``reconstruct`` posed (the bone check's and the lids' thresholds turn a 1e-4 mm difference
    into a millimetre at the vertex that crosses them); `mesh` itself otherwise."""
    with np.load(folder / WARP_STATE, allow_pickle=False) as st:
        if "head_vertices" in st.files and st["head_vertices"].shape == mesh.vertices.shape:
            full = st["head_vertices"]
            if np.abs(full - mesh.vertices).max() <= 1e-3:
                return Mesh(full, mesh.faces)
    return mesh


def _png_text(text: dict[str, str]):
    from PIL.PngImagePlugin import PngInfo

    info = PngInfo()
    for key, value in text.items():
        info.add_text(key, value)
    return info



@dataclass
class Look:
    """How the fitted head looks: its colours, the texture they make on the template's UVs, the eyes and the
    mouth's inside."""

    colours: Colours
    image: np.ndarray | None  # (H, W, 3) uint8, for texture_uv; None when only the shapes were asked for
    eyes: list[Eye]
    eye_notes: list[str]
    left: np.ndarray  # the head's left (unit, LPS): which way the eyes' inner corners lie
    lid_edges: list[np.ndarray]  # the template's eye openings (:func:`.eyes.lid_edges`), where the sockets start
    anterior: np.ndarray  # the head's forward (unit, LPS): which way the mouth's inside lies behind the lips
    mouth_edge: np.ndarray | None  # the template's mouth opening (:func:`.mouth.mouth_edge`)


def head_look(case: Case, colours: Colours | None = None, *, with_texture: bool = True) -> Look:
    """The texture of `colours` (default DEFAULT_COLOURS; none without `with_texture`: ~0.8 s) and the eyes
    this case's skull places."""
    colours = colours or DEFAULT_COLOURS
    result = case.reconstruction
    frame = {k: np.asarray(v, float) for k, v in result.extra["head_frame"].items()}
    eyes, notes = place_eyes(result.skull_landmarks, frame["left"], frame["anterior"], frame["superior"],
                             colours.iris)  # fmt: skip
    template = case.template
    lids, mouth = template_openings(template)
    return Look(colours, texture(template, colours) if with_texture else None, eyes, notes, frame["left"], lids,
                frame["anterior"], mouth)


_OPENINGS: list[tuple[Any, list[np.ndarray], np.ndarray | None]] = []  # (template, its openings): the last asked


def template_openings(template) -> tuple[list[np.ndarray], np.ndarray | None]:
    """The template's eye openings (:func:`.eyes.lid_edges`) and mouth opening (:func:`.mouth.mouth_edge`),
    found once per template (~0.12 s: the workstation asks again after every refit)."""
    if not _OPENINGS or _OPENINGS[0][0] is not template:
        faces = template.mesh.faces
        _OPENINGS[:] = [(template, lid_edges(faces, template.region_mask("eyelids")),
                         mouth_edge(faces, template.region_mask("lips")))]  # fmt: skip
    return _OPENINGS[0][1], _OPENINGS[0][2]


def eye_sockets(look: Look, vertices: np.ndarray) -> list[Eye]:
    """The eyes of `look` with the sockets behind the lid edges of the head as `vertices` (template order) has it
    (:func:`.eyes.with_sockets`)."""
    return with_sockets(look.eyes, vertices, look.lid_edges, look.left)


def mouth_inside(look: Look, vertices: np.ndarray) -> tuple[Mesh, np.ndarray] | None:
    """The mouth's inside behind the lips of the head as `vertices` (template order) has it, with its colours
    (:func:`.mouth.cavity`, the rim in the look's lip colour); None for a template without a mouth opening."""
    if look.mouth_edge is None:
        return None
    return cavity(vertices[look.mouth_edge], look.anterior, hsv_rgb(look.colours.lips))


def head_parts(look: Look, vertices: np.ndarray) -> list[tuple[Mesh, np.ndarray]]:
    """What the pictures show with the skin of the head as `vertices` has it: the eyes with their sockets and the
    mouth's inside, each (mesh, RGB per vertex)."""
    mouth = mouth_inside(look, vertices)
    return [(e.mesh, e.colours) for e in eye_sockets(look, vertices)] + ([mouth] if mouth else [])


def write_textured(poser: Poser, template, look: Look, out: Path, comments: list[str]) -> dict[str, str]:
    """The head in colour: ``reconstruction_texture.png`` (skin, lips, brows on the template's UVs) with
    ``reconstruction.mtl`` for the OBJ, the eyeballs in the skull's orbits (``eyes.ply``, :mod:`.eyes`), the
    mouth's inside (``mouth.ply``, :mod:`.mouth`), and ``reconstruction.glb`` (the textured head, node "skin",
    every expression preset but neutral as a named morph target, posed by `poser` as :func:`write_expressions`
    does, the mouth's inside its second primitive; nodes "eye_L", "eye_R")."""
    colours, eyes, notes = look.colours, look.eyes, look.eye_notes
    mesh, ex = poser.head, poser.ex
    png = io.BytesIO()
    Image.fromarray(look.image).save(png, format="PNG", pnginfo=_png_text({"Software": "facerecon reconstruct",
                                                                           "Source": "; ".join(comments)}))  # fmt: skip
    atomic_write_bytes(out / "reconstruction_texture.png", [png.getvalue()])
    mtl = ["# facerecon reconstruction material", "newmtl skin", "Ka 0 0 0", "Kd 1 1 1", "Ks 0.05 0.05 0.05",
           "Ns 20", "d 1", "illum 2", "map_Kd reconstruction_texture.png"]  # fmt: skip
    atomic_write_bytes(out / "reconstruction.mtl", [("\n".join(mtl) + "\n").encode()])
    # The viewers' head is the presented one: neutral, posed as the expressions are (the lids on the eyes, the skin
    # out of the bone), the presets' morph targets relative to it.
    shown = poser.pose({}).vertices
    posed = {n: poser.pose(ex.shape_weights(n)).vertices for n in PRESETS if n != "neutral"}
    targets = {n: v - shown for n, v in posed.items()}
    # The sockets follow the lids: the eyes' morph targets move them with each preset's lid edges.
    eyes = eye_sockets(look, shown)
    moved = {n: eye_sockets(look, v) for n, v in posed.items()}
    eye_targets = [{n: m[k].mesh.vertices - e.mesh.vertices for n, m in moved.items()} for k, e in enumerate(eyes)]
    # The mouth's inside opens with the lips: its targets are each preset's cavity behind that preset's lips.
    mouth = mouth_inside(look, shown)
    files: dict[str, str] = {}
    parts = []
    if mouth is not None:
        write_ply(mouth[0], out / "mouth.ply", comments=[*comments, "the mouth's inside behind the lips"],
                  vertex_colors=mouth[1])  # fmt: skip
        files["mouth.ply"] = ("the mouth's inside behind the neutral head's lips (a cavity, no teeth), LPS mm, "
                              "vertex colours")  # fmt: skip
        parts.append(GltfMesh("mouth", mouth[0], colour=(1.0, 1.0, 1.0), vertex_colours=mouth[1],
                              targets={n: mouth_inside(look, v)[0].vertices - mouth[0].vertices
                                       for n, v in posed.items()}))  # fmt: skip
    if eyes:
        both = Mesh.joined([e.mesh for e in eyes])
        write_ply(both, out / "eyes.ply", comments=[*comments, "eyeballs: Stephan et al. 2009 placement, 16 mm "
                                                     "projection"], vertex_colors=np.vstack([e.colours for e in eyes]))
        files["eyes.ply"] = ("the eyeballs in this skull's orbits (" + ", ".join(e.side for e in eyes) + ") with "
                             "the sockets behind the neutral head's lids, LPS mm, vertex colours"
                             + "".join(f"; {n}" for n in notes))  # fmt: skip
    gl_eyes = [GltfMesh(f"eye_{e.side}", e.mesh, colour=(1.0, 1.0, 1.0), vertex_colours=e.colours, targets=t)
               for e, t in zip(eyes, eye_targets, strict=True)]  # fmt: skip
    skin = GltfMesh("skin", Mesh(shown, mesh.faces), texture_uv(template), template.face_uv, png.getvalue(),
                    targets=targets, parts=parts)
    write_glb(out / "reconstruction.glb", [skin, *gl_eyes],
              centre=mesh.vertices.mean(0),
              extras={"comments": comments, "frame": "glTF: +Y = superior, +Z = anterior, metres, about the head's "
                      "centre (LPS mm at the head's centre: " + ", ".join(f"{x:.2f}" for x in mesh.vertices.mean(0))
                      + ")", "colours_hsv": dataclasses.asdict(colours), "expressions_version": ex.version,
                      "skin": "the neutral head as the expressions present it (reconstruction.ply with the lids "
                      "resting on the eyes and the skin out of the bone)",
                      "morph_targets": "the expression presets, posed as reconstruction_NAME.ply is (the fit's "
                      "Jacobian, the jaw about this skull's hinge, the neck still, the lids on the eyes, the skin out "
                      "of the bone), relative to the neutral skin",
                      "mouth": "the skin mesh's second primitive: the mouth's inside behind the lips (no teeth)"
                      if parts else "none (the template has no mouth opening)",
                      "eyes": {e.side: {"centre_lps_mm": e.centre.round(2).tolist(),
                                        "corneal_apex_lps_mm": e.apex.round(2).tolist()} for e in eyes},
                      "eye_notes": notes})  # fmt: skip
    return {**files, "reconstruction.glb": "the textured head for viewers (glTF 2.0 binary: skin with the presets as "
            "morph targets" + (" and the mouth's inside" if parts else "") + ", " + ("eyes" if eyes else "no eyes")
            + ")",
            "reconstruction.mtl": "the OBJ's material", "reconstruction_texture.png": "skin, lip and brow colours "
            "on the template's UVs (HSV " + "; ".join(f"{k} {v}" for k, v in dataclasses.asdict(colours).items())
            + ")"}  # fmt: skip


def read_warp_state(folder: Path) -> tuple[ThinPlateWarp, np.ndarray, np.ndarray, Hinge | None, list[Globe]]:
    """The warp, the similarity's linear part, the aligned template's vertices, the jaw's hinge (None if the fit
    had none) and the eyes a reconstruction folder keeps."""
    path = folder / WARP_STATE
    if not path.is_file():
        raise ExpressionError(f"{folder}: no {WARP_STATE} (made by facerecon reconstruct since expressions "
                              "exist); reconstruct again")  # fmt: skip
    with np.load(path, allow_pickle=False) as st:
        warp = ThinPlateWarp(st["pairs_source"], st["pairs_target"], names=[str(n) for n in st["pair_names"]],
                             smoothing=st["smoothing"])  # fmt: skip
        hinge = (Hinge(st["hinge_centre"], st["hinge_axis"], str(st["hinge_source"])) if "hinge_axis" in st.files
                 else None)  # fmt: skip
        globes = ([Globe(c, float(r), g) for c, g, r in
                   zip(st["globe_centres"], st["globe_gazes"], st["globe_radii"], strict=True)]
                  if "globe_centres" in st.files else [])  # fmt: skip
        return warp, st["linear"], st["aligned_template"], hinge, globes


def write_expressions(poser: Poser, expressions: dict[str, dict[str, float]], out: Path, comments: list[str],
                      template) -> dict[str, dict[str, Any]]:  # fmt: skip
    """``reconstruction_NAME.ply`` for each expression (name -> shape weights, posed by `poser`: carried by the
    fit's Jacobians, the jaw about this skull's hinge, the neck still, the skin kept out of the bone when the
    poser has the skull) and ``expressions.json`` (merged with the one `out` has). Returns the entries written."""
    ex, mesh = poser.ex, poser.head
    path = out / EXPRESSIONS_RECORD
    record = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
    made: dict[str, dict[str, Any]] = {}
    for name, weights in expressions.items():
        posed = poser.pose(weights)
        moved = posed.vertices - mesh.vertices
        file = f"reconstruction_{name}.ply"
        spec = ", ".join(f"{s}={w:g}" for s, w in weights.items()) or "none"
        write_ply(Mesh(posed.vertices, mesh.faces), out / file,
                  comments=[*comments, f"expression {name}: {spec}", f"expressions {ex.version}"],
                  vertex_scalars={"region": template.region.astype(np.float32)})  # fmt: skip
        made[name] = {"file": file, "shape_weights": weights, "expressions_version": ex.version,
                      "carried": "by the fit's Jacobian (deformation transfer), averaged over ~2 cm",
                      "max_moved_mm": round(float(np.linalg.norm(moved, axis=1).max()), 2),
                      **posed.info, "sha256": sha256_file(out / file)}  # fmt: skip
        if "bone" not in posed.info:
            made[name]["bone"] = "not checked: the skull was not at hand (its CT not read)"
    record = {"tool": "facerecon", "frame": "LPS", "units": "mm", "expressions_version": ex.version,
              "expressions_source": ex.info.get("source"), "expressions": {**record.get("expressions", {}), **made}}
    write_json(path, record)
    return made


# --- evaluate --------------------------------------------------------------------------------------------------
DISTANCE_METHOD = ("exact point-to-triangle in float64 (bounding-volume hierarchy over every triangle); sign from "
                   "the closest triangle's normal where the closest point is inside it, from the angle-weighted "
                   "pseudo-normal where it is on an edge or a corner (Baerentzen & Aanaes 2005)")  # fmt: skip


def truth_record(case: Case) -> dict[str, Any]:
    truth = case.comparison.truth
    return case.input_hash() if truth is None else hash_input(truth)


def metrics_record(case: Case, *, inputs: dict[str, Any]) -> dict[str, Any]:
    cmp_ = case.comparison
    return {
        **({"validation_only": VALIDATION_ONLY} if case.fit_choice.depths_from_ct else {}),
        **cmp_.evaluation.metrics,
        "landmarks": cmp_.landmark_depths,
        "units": "mm",
        "frame": "LPS",
        "inputs": inputs,
        "thresholds": cmp_.thresholds,
        "distance_method": DISTANCE_METHOD,
        "timings_s": {"total": case.timings.get("evaluate", {}).get("total")},
        "environment": environment(),
    }


def write_evaluation(case: Case, folder: Path) -> dict[str, Any]:
    """What `facerecon evaluate` writes before its report: ``error_map.ply``, ``distances.csv`` and
    ``metrics.json`` (the reconstruction's own files must already be in `folder`, as their hashes are recorded)."""
    ev, recon = case.comparison.evaluation, case.reconstruction.mesh
    region_names = np.array(["outside"] + list(REGIONS))
    label = region_names[ev.recon_region.astype(int) + 1]
    scalars = {"signed_mm": np.nan_to_num(ev.recon_signed, nan=0.0).astype(np.float32),
               "in_face": (ev.recon_region >= 0).astype(np.float32),
               "region": ev.recon_region.astype(np.float32)}  # fmt: skip
    truth = truth_record(case)
    comments = [f"facerecon evaluate of {folder.name}", f"truth sha256 {truth['sha256']}",
                f"signed_mm: {SIGN_NOTE}; 0 outside the face (in_face = 0)"]  # fmt: skip
    write_ply(recon, folder / "error_map.ply", comments=comments, vertex_scalars=scalars,
              vertex_colors=error_colours(ev.recon_signed))  # fmt: skip
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["x", "y", "z", "signed_mm", "region"])
    for (x, y, z), d, r in zip(recon.vertices, ev.recon_signed, label, strict=True):
        w.writerow([f"{x:.3f}", f"{y:.3f}", f"{z:.3f}", "" if np.isnan(d) else f"{d:.3f}", r])
    atomic_write_bytes(folder / "distances.csv", [buf.getvalue().encode("ascii")])
    inputs = {"reconstruction": sha256_file(folder / "reconstruction.ply"), "truth": truth,
              "reconstruction_record": sha256_file(folder / "reconstruction.json")}  # fmt: skip
    metrics = metrics_record(case, inputs=inputs)
    write_json(folder / "metrics.json", metrics)
    return metrics
