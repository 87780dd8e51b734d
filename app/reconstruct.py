"""`facerecon reconstruct`: a CT and its skull landmarks in, a fitted head in the CT's frame out."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from facerecon.extract import scaled
from facerecon.fitting.autolandmarks import FieldOfView
from facerecon.fitting.geometry import ClosestPoint
from facerecon.fitting.hints import Guides, HintOptions, load_guides
from facerecon.fitting.landmarks import LandmarkError, read_markups, write_markups
from facerecon.fitting.reconstruct import (
    NoLandmarksError,
    ReconstructOptions,
    SkullContext,
    check_exclusions,
    reconstruct,
)
from facerecon.fitting.tables import load_table
from facerecon.fitting.template import load_template
from facerecon.landmarks import atlas_provenance, detect_on, write_detection
from facerecon.provenance import environment, hash_input, sha256_file, write_json
from facerecon.volume.io import Progress, load_volume
from facerecon.volume.mesh import Mesh, atomic_write_bytes, write_ply
from facerecon.volume.surfaces import extract_surfaces

#: Template regions compared with the true skin in the quick figure (the evaluate command reports by region).
FACE_REGIONS = ("face", "lips", "nose", "eyebrows")


@dataclass(frozen=True)
class ReconstructJob:
    input: Path
    out: Path
    landmarks: Path | None = None
    guides: Path | None = None
    table: str = "rhine1984"
    table_csv: Path | None = None
    sex: str = "F"
    build: str = "normal"
    exclude: tuple[str, ...] = ()
    allow_fallback: bool = True
    hints: HintOptions | None = HintOptions()
    extra_landmarks: bool = True
    normal_radius_mm: float = 5.0
    direction_overrides: dict | None = None
    series_uid: str | None = None
    preview: bool = True


def versus_true_skin(recon: Mesh, region: np.ndarray, region_names: dict[int, str], truth: ClosestPoint) -> dict:
    """Signed distance (positive = reconstruction outside the true skin) of the face-region vertices."""
    codes = [c for c, n in region_names.items() if n in FACE_REGIONS]
    mask = np.isin(region, codes)
    signed, _, _ = truth.signed(recon.vertices[mask])
    a = np.abs(signed)
    return {
        "regions": [region_names[c] for c in codes],
        "vertices": int(mask.sum()),
        "mean_abs_mm": round(float(a.mean()), 2),
        "median_abs_mm": round(float(np.median(a)), 2),
        "rms_mm": round(float(np.sqrt((signed**2).mean())), 2),
        "mean_signed_mm": round(float(signed.mean()), 2),
        "within_2_5mm_pct": round(float(100 * (a <= 2.5).mean()), 1),
        "within_5mm_pct": round(float(100 * (a <= 5.0).mean()), 1),
        "max_abs_mm": round(float(a.max()), 2),
        "method": "reconstruction vertices -> exact closest point on the true skin (vertex-weighted, one direction)",
        "sign": "positive = reconstruction outside the true skin",
    }


def write_obj(mesh: Mesh, uv: np.ndarray, face_uv: np.ndarray, path: Path, comments: list[str]) -> None:
    """Wavefront OBJ with texture coordinates (positions in LPS mm, stated in the header)."""
    lines = ["# facerecon reconstruction, frame LPS, units mm"] + [f"# {c}" for c in comments]
    lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    f, t = mesh.faces + 1, face_uv + 1
    lines += [f"f {a}/{d} {b}/{e} {c}/{g}" for (a, b, c), (d, e, g) in zip(f, t, strict=True)]
    atomic_write_bytes(path, [("\n".join(lines) + "\n").encode("ascii")])


def _landmark_source(job: ReconstructJob, detection) -> dict[str, Any]:
    """Where the skull landmarks came from: the user's file, or the automatic detector with its confidences."""
    if detection is None:
        return {"path": str(job.landmarks.resolve()), "sha256": sha256_file(job.landmarks), "automatic": False}
    summary = detection.summary()
    return {
        "automatic": True,
        "method": summary["method"],
        "atlas": atlas_provenance(),
        "confidence": detection.confidence,
        "reasons": detection.reasons,
        "undefined": summary["undefined"],
        "low_confidence": summary["low_confidence"],
        "orientation": summary["orientation"],
        "registration": summary["registration"],
        "parameters": detection.info["parameters"],
    }


def run_reconstruct(job: ReconstructJob, *, progress: Progress | None = None, prepared=None) -> dict[str, Any]:
    """Everything `facerecon reconstruct` does; returns the record written to ``reconstruction.json``.

    `prepared` may pass ``(volume, surfaces)`` already computed from the same input with default extraction
    parameters (the demo extracts first), so the CT is not read and segmented twice.
    """
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    check_exclusions(job.exclude)
    landmarks = read_markups(job.landmarks) if job.landmarks is not None else None
    guides = load_guides(job.guides) if job.guides else None
    table = load_table(job.table, csv_path=job.table_csv)
    template = load_template()

    if prepared is None:
        volume = load_volume(job.input, series_uid=job.series_uid, progress=scaled(progress, 0.0, 0.2))
        timings["load"] = time.perf_counter() - t0
        t = time.perf_counter()
        surfaces = extract_surfaces(volume, progress=scaled(progress, 0.2, 0.7))
        timings["extract"] = time.perf_counter() - t
    else:
        volume, surfaces = prepared
    detection = None
    if landmarks is None:
        if progress:
            progress(0.7, "placing the skull landmarks automatically")
        t = time.perf_counter()
        detection = detect_on(surfaces.skull, FieldOfView.of(volume), bool(volume.meta.get("orientation_known", True)))
        landmarks = detection.landmarks
        if guides is None:
            guides = Guides(dict(detection.guides), source="automatic (facerecon landmarks)",
                            info={"notes": detection.guide_notes})  # fmt: skip
        timings["landmarks"] = time.perf_counter() - t
    if progress:
        progress(0.72, "fitting the template")
    t = time.perf_counter()
    ctx = SkullContext(surfaces.skull, volume=volume, bone_level=surfaces.thresholds.bone)
    timings["skull_context"] = time.perf_counter() - t
    options = ReconstructOptions(sex=job.sex, build=job.build, exclude=job.exclude, allow_fallback=job.allow_fallback,
                                 normal_radius_mm=job.normal_radius_mm, extra_landmarks=job.extra_landmarks,
                                 hints=job.hints, direction_overrides=dict(job.direction_overrides or {}))  # fmt: skip
    t = time.perf_counter()
    result = reconstruct(ctx, landmarks, template, table, options, guides)
    timings["reconstruct"] = time.perf_counter() - t
    if progress:
        progress(0.85, "comparing with the true skin")
    t = time.perf_counter()
    truth = versus_true_skin(result.mesh, template.region, template.region_names, ClosestPoint(surfaces.skin))
    timings["versus_true_skin"] = time.perf_counter() - t

    out = job.out
    out.mkdir(parents=True, exist_ok=True)
    ct_hash = hash_input(job.input, volume.meta.get("data_files", ()))
    comments = [f"facerecon reconstruct of {job.input.name}", f"input sha256 {ct_hash['sha256']}",
                f"template {template.info.get('version')}", f"table {table.name} {job.sex} {job.build}"]  # fmt: skip
    if progress:
        progress(0.9, "writing")
    write_ply(result.mesh, out / "reconstruction.ply", comments=comments,
              vertex_scalars={"region": template.region.astype(np.float32)})  # fmt: skip
    write_obj(result.mesh, template.uv, template.face_uv, out / "reconstruction.obj", comments)
    prov = {"tool": "facerecon reconstruct", "input_sha256": ct_hash["sha256"],
            "template_version": template.info.get("version")}  # fmt: skip
    auto_files: dict[str, str] = {}
    if detection is not None:
        # The detector's own files: all 38 landmarks (undefined ones too) with confidences, the guides, the picture.
        auto_files = write_detection(detection, surfaces.skull, out, render=job.preview, title=job.input.name,
                                     provenance={**prov, "atlas": atlas_provenance()})  # fmt: skip
    else:
        write_markups(result.skull_landmarks, out / "skull_landmarks.mrk.json", name="skull landmarks",
                      provenance=prov)  # fmt: skip
    write_markups(result.skin_targets, out / "skin_targets.mrk.json", name="skin targets", provenance=prov)
    if job.preview:
        if progress:
            progress(0.95, "rendering preview")
        t = time.perf_counter()
        from facerecon.render import render_reconstruction

        render_reconstruction(result.mesh, surfaces.skull, surfaces.skin, out / "preview.png",
                              title=f"{job.input.name} {job.sex} {job.build}",
                              provenance={"Software": "facerecon reconstruct",
                                          "Source": "; ".join(comments)})  # fmt: skip
        timings["preview"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    record = {
        "tool": "facerecon reconstruct",
        "input": {**ct_hash, "format": volume.meta.get("format")},
        "landmarks_file": _landmark_source(job, detection),
        "guides_file": ({"path": str(job.guides.resolve()), "sha256": sha256_file(job.guides)} if job.guides
                        else {"automatic": True, "points": sorted(guides.points), "notes": guides.info.get("notes")}
                        if detection is not None else None),  # fmt: skip
        "parameters": {
            "sex": job.sex, "build": job.build, "exclude": list(job.exclude), "allow_fallback": job.allow_fallback,
            "normal_radius_mm": job.normal_radius_mm, "extra_landmarks": job.extra_landmarks,
            "direction_overrides": dict(job.direction_overrides or {}),
            "hints": None if job.hints is None else job.hints.__dict__, "series_uid": job.series_uid,
            "thresholds": surfaces.thresholds.as_dict(), "skull_triangles": surfaces.skull.n_triangles,
        },  # fmt: skip
        "table": table.describe(),
        "template": template.info,
        "skull_landmarks": result.skull_landmarks.as_dict(),
        "depths": result.depths,
        "extra_landmarks": result.extra,
        "hints": result.hints,
        "skin_targets": result.skin_targets.as_dict(),
        "skin_skull": result.stages,
        "versus_true_skin": truth,
        "notes": result.notes,
        "outputs": {
            "reconstruction.ply": "fitted head, template vertex order, LPS mm, per-vertex region code",
            "reconstruction.obj": "the same with the template's texture coordinates",
            "skull_landmarks.mrk.json": "skull landmarks used (3D Slicer markups, LPS)",
            **auto_files,
            "skin_targets.mrk.json": "skin targets (catalogue ids) after depths, extra landmarks and hints",
            **({"preview.png": "front and left: reconstruction over the skull, and over the true skin"}
               if job.preview else {}),  # fmt: skip
        },
        "timings_s": {**{k: round(v, 3) for k, v in timings.items()},
                      **{f"fit.{k}": v for k, v in result.timings.items()}},  # fmt: skip
        "environment": environment(),
    }
    write_json(out / "reconstruction.json", record)
    if progress:
        progress(1.0, "done")
    return record


__all__ = ["ReconstructJob", "run_reconstruct", "NoLandmarksError", "LandmarkError"]
